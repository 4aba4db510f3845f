"""Per-frame scene flow from a fitted field: at given points, for a whole Sequence, per pixel.

A fitted field lives in model units (``units.to_model``) and in the common frame the Sequence
was fitted in. ``poses`` (T, 4, 4), when given, map frame i's coordinates to that common frame:
a frame-i point p goes to c = R_i p + t_i, the field gives the common-frame flow f_c there, and
the flow reported in frame i's own axes is R_i^T f_c (docs/objective.md §4: ego(p + f) - ego(p)).
With a static common frame this is camera-motion-compensated flow. ``poses=None`` means the
frames already share one frame. Every output is float32 metres per frame interval.

Per-frame flow is ONE field evaluation (no sub-steps, docs/objective.md §4): the forward flow of
frame i is f(P_i, t_i, +1) and the backward flow is f(P_i, t_i, -1), the field's own backward
output (it is not the negated forward one).
"""

from __future__ import annotations

import numbers

import numpy as np

from capture.files import atomic_savez
from capture.geometry import backproject_depth, check_depth_K, inverse_rotate, rigid_transform, valid_depth_mask
from taichi_flow.errors import BadInput
from taichi_flow.units import Units


# ---- checks ----------------------------------------------------------------------------
def _check_points(points_m, name="points_m") -> np.ndarray:
    p = np.asarray(points_m)
    if p.ndim != 2 or p.shape[1] != 3:
        raise BadInput(f"{name} must be (N, 3) metres, got shape {p.shape}")
    if p.dtype.kind not in "fiu":
        raise BadInput(f"{name} must be numeric, got dtype {p.dtype}")
    p = p.astype(np.float64)
    if not np.all(np.isfinite(p)):
        raise BadInput(f"{name} contains NaN or infinite coordinates")
    return p


def _check_frame(frame, num_frames: int, poses) -> float:
    if not isinstance(num_frames, numbers.Integral) or num_frames < 1:
        raise BadInput(f"num_frames must be a positive integer, got {num_frames!r}")
    f = float(frame)
    if not (0.0 <= f <= num_frames - 1):
        raise BadInput(f"frame {frame} is outside the sequence's frames 0..{num_frames - 1}")
    if poses is not None and f != int(f):
        raise BadInput(f"frame {frame} is fractional, but poses are only known at whole frames")
    return f


def check_poses(poses, num_frames: int):
    """(T, 4, 4) float64 or None; raises ValueError naming the problem."""
    if poses is None:
        return None
    P = np.asarray(poses, dtype=np.float64)
    if P.shape != (num_frames, 4, 4):
        raise BadInput(f"poses must be ({num_frames}, 4, 4) (one per frame), got {P.shape}")
    if not np.all(np.isfinite(P)):
        raise BadInput("poses contain NaN or infinite values")
    return P


def _check_direction(direction) -> float:
    if direction not in (1, -1):
        raise BadInput(f"direction must be +1 (forward) or -1 (backward), got {direction!r}")
    return float(direction)


# ---- flow at points ----------------------------------------------------------------------
def flow_at(field, units: Units, num_frames: int, frame, points_m, *, direction=+1, poses=None) -> np.ndarray:
    """Flow of frame ``frame``'s points over one frame interval.

    points_m: (N, 3) metres in frame ``frame``'s coordinates. frame: index 0..T-1 (fractional
    allowed without poses: the time feature is ``units.time(frame, num_frames)``).
    direction: +1 (frame -> frame+1) or -1 (frame -> frame-1, the field's backward output).
    Returns (N, 3) float32 metres per frame interval, in frame ``frame``'s axes.
    """
    P = check_poses(poses, num_frames)
    f = _check_frame(frame, num_frames, P)
    d = _check_direction(direction)
    p = _check_points(points_m)
    pose = None if P is None else P[int(f)]
    if len(p) == 0:
        return np.zeros((0, 3), np.float32)
    x = units.to_model(rigid_transform(pose, p))  # (N, 3) model units, common frame
    f_model = field.evaluate(x, units.time(f, num_frames), d)
    f_c = units.flow_to_metres(f_model)  # (N, 3) metres, common frame axes
    return inverse_rotate(pose, f_c).astype(np.float32)


def _sequence_poses(sequence, poses):
    """poses=None -> the Sequence's own poses (the fit works in that common frame); False -> none."""
    if poses is False:
        return None
    if poses is None:
        return sequence.poses
    return check_poses(poses, len(sequence))


def sequence_flow(field, units: Units, sequence, *, poses=None, depths=None, depth_range=None) -> dict:
    """flow.npz arrays (docs/formats.md) for every frame of ``sequence``.

    Keys for frame i: ``points_%06d`` (N_i, 3) float32 m, ``pixels_%06d`` (N_i, 2) int32
    (row, col) when the Sequence has pixels, ``flow_%06d`` forward i -> i+1 (not for the last
    frame), ``flow_back_%06d`` backward i -> i-1 (not for frame 0). poses: None uses
    ``sequence.poses`` (the common frame the fit works in), False ignores them, or a (T, 4, 4)
    array. depths: optional T x (H, W) metres (a list or a callable i -> depth) to add
    ``flow_image_%06d`` (H, W, 3) full-resolution forward flow (needs ``sequence.intrinsics``).
    """
    return dict(iter_sequence_flow(field, units, sequence, poses=poses, depths=depths, depth_range=depth_range))


def iter_sequence_flow(field, units: Units, sequence, *, poses=None, depths=None, depth_range=None):
    """``sequence_flow``'s (key, array) pairs, one frame at a time (frame i's arrays, then frame
    i + 1's): with ``write_flow_stream`` a long recording's flow.npz, flow images included, is
    written without holding more than one frame's arrays."""
    T = len(sequence)
    P = _sequence_poses(sequence, poses)
    if depths is not None and sequence.intrinsics is None:
        raise BadInput("sequence_flow: flow images need the Sequence's intrinsics, and it has none")
    for i in range(T):
        pts = sequence.points[i]
        yield f"points_{i:06d}", np.asarray(pts, np.float32)
        if sequence.pixels is not None:
            yield f"pixels_{i:06d}", np.asarray(sequence.pixels[i], np.int32)
        if i < T - 1:
            yield f"flow_{i:06d}", flow_at(field, units, T, i, pts, direction=+1, poses=P)
            if depths is not None:
                depth = depths(i) if callable(depths) else depths[i]
                yield (
                    f"flow_image_{i:06d}",
                    flow_image(field, units, T, i, depth, sequence.intrinsics, poses=P, depth_range=depth_range),
                )
        if i > 0:
            yield f"flow_back_{i:06d}", flow_at(field, units, T, i, pts, direction=-1, poses=P)


# ---- flow images -------------------------------------------------------------------------
def flow_image(
    field, units: Units, num_frames: int, frame: int, depth_m, K, *, poses=None, depth_range=None
) -> np.ndarray:
    """Forward flow at EVERY valid pixel of a depth image: (H, W, 3) float32 metres, NaN elsewhere.

    depth_m: (H, W) metres (0 or non-finite = no return); K: (3, 3) pinhole; depth_range:
    optional (near, far) metres, inclusive. The pixel's 3-D point is its back-projection in
    frame ``frame``'s camera (OpenCV axes); the flow is reported in the same axes.
    """
    depth, Km = check_depth_K(depth_m, K)
    ok = valid_depth_mask(depth, depth_range=depth_range)
    img = np.full(depth.shape + (3,), np.nan, np.float32)
    if not ok.any():
        return img
    pts, pix = backproject_depth(depth, Km, mask=ok)
    img[pix[:, 0], pix[:, 1]] = flow_at(field, units, num_frames, frame, pts, direction=+1, poses=poses)
    return img


# ---- files -------------------------------------------------------------------------------
_FLOAT_KEYS = ("points_", "flow_", "flow_back_", "flow_image_", "confidence_")


def _flow_dtype(k: str, v) -> np.ndarray:
    v = np.asarray(v)
    if k.startswith("pixels_"):
        return v.astype(np.int32, copy=False)
    if k.startswith(_FLOAT_KEYS):
        return v.astype(np.float32, copy=False)
    return v


def write_flow(path, flow_dict: dict) -> None:
    """Write flow.npz atomically (temp file + rename); points/flows as float32, pixels as int32."""
    if not flow_dict:
        raise BadInput(f"{path}: refusing to write an empty flow dict")
    atomic_savez(path, {k: _flow_dtype(k, v) for k, v in flow_dict.items()})


def write_flow_stream(path, items) -> int:
    """Write flow.npz atomically from an iterable of (key, array) (``iter_sequence_flow``),
    member by member: the file is np.savez's (an uncompressed zip of .npy members) and reads back
    with np.load, but only the member being written is in memory. Returns the members written."""
    import zipfile
    from capture.files import atomic_write

    count = [0]

    def write(tmp):
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
            for k, v in items:
                with zf.open(k + ".npy", "w", force_zip64=True) as f:
                    np.lib.format.write_array(f, np.ascontiguousarray(_flow_dtype(k, v)), allow_pickle=False)
                count[0] += 1
            if not count[0]:
                raise BadInput(f"{path}: refusing to write an empty flow file")

    atomic_write(path, write, ".npz")
    return count[0]
