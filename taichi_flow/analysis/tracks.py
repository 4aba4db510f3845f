"""Long-horizon point tracks: Euler rollouts of a fitted field, query builders, visibility, files.

A track starts at its query frame q and is integrated forward to frame T-1 with the d = +1 field
and backward to frame 0 with the d = -1 field (the field's own backward output, not the negated
forward one). With n sub-steps per frame (docs/objective.md §4, ``render_trajectory_midpoint``):

    forward:  p <- p + f(p, s, +1) / n,   s = q, q + 1/n, ..., T-1 - 1/n   (fractional time)
    backward: p <- p + f(p, s, -1) / n,   s = q, q - 1/n, ..., 1/n

The integration runs in model units in the common frame (``poses`` map frame i to it, as in
``query``); positions are reported per frame in metres. Points sharing a time step are batched
into one field evaluation, whatever their query frame.
"""

from __future__ import annotations

import os

import numpy as np

from capture.files import atomic_savez, atomic_write
from capture.geometry import check_depth_K, inverse_transform, rigid_transform, valid_depth_mask

from taichi_flow.analysis.query import check_poses
from taichi_flow.errors import BadInput
from taichi_flow.units import Units

SUBSTEPS = (1, 2, 4, 8)


# ---- tracking -------------------------------------------------------------------------------
def _query_frames(from_frame, Q: int, T: int) -> np.ndarray:
    q = np.asarray(from_frame)
    if q.ndim == 0:
        q = np.full(Q, q)
    if q.shape != (Q,):
        raise BadInput(f"from_frame must be one frame index or (Q,) = ({Q},) indices, got shape {q.shape}")
    if q.dtype.kind == "f":
        if not np.all(np.isfinite(q)) or np.any(q != np.round(q)):
            raise BadInput("from_frame must hold whole frame indices")
    elif q.dtype.kind not in "iu":
        raise BadInput(f"from_frame must be integers, got dtype {q.dtype}")
    q = q.astype(np.int64)
    if Q and (q.min() < 0 or q.max() > T - 1):
        raise BadInput(f"from_frame holds indices outside the sequence's frames 0..{T - 1}")
    return q


def track(
    field, units: Units, num_frames: int, points_m, from_frame, *, substeps: int = 1, poses=None, coords: str = "frame"
) -> np.ndarray:
    """Track Q points through all T frames.

    points_m: (Q, 3) metres, each in its query frame's coordinates. from_frame: one int or
    (Q,) ints. substeps: n in (1, 2, 4, 8) Euler sub-steps per frame. poses: optional (T, 4, 4)
    frame -> common frame. coords: "frame" reports frame i's positions in frame i's own
    coordinates (like flow.npz), "common" in the common frame.
    Returns (T, Q, 3) float32 metres; row q_j of track j is exactly its input point.
    """
    T = int(num_frames)
    if T < 1 or T != num_frames:
        raise BadInput(f"num_frames must be a positive integer, got {num_frames!r}")
    if substeps not in SUBSTEPS:
        raise BadInput(f"substeps must be one of {SUBSTEPS}, got {substeps!r}")
    if coords not in ("frame", "common"):
        raise BadInput(f"coords must be 'frame' or 'common', got {coords!r}")
    p = np.asarray(points_m)
    if p.ndim != 2 or p.shape[1] != 3:
        raise BadInput(f"points_m must be (Q, 3) metres, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise BadInput("points_m contains NaN or infinite coordinates")
    p = p.astype(np.float64)
    Q = len(p)
    q = _query_frames(from_frame, Q, T)
    P = check_poses(poses, T)

    x0 = np.empty((Q, 3))  # (Q, 3) model units, common frame, at each point's query frame
    for f in np.unique(q):
        sel = q == f
        x0[sel] = units.to_model(rigid_transform(None if P is None else P[f], p[sel]))
    out = np.full((T, Q, 3), np.nan)  # model units, common frame
    out[q, np.arange(Q)] = x0
    n = substeps
    # Forward: at frame s every track whose query frame is <= s is being integrated.
    x = x0.copy()
    for s in range(int(q.min()) if Q else T, T - 1):
        act = q <= s
        for k in range(n):
            x[act] += field.evaluate(x[act], units.time(s + k / n, T), +1.0) / n
        out[s + 1, act] = x[act]
    # Backward: at frame s every track whose query frame is >= s is being integrated.
    x = x0.copy()
    for s in range(int(q.max()) if Q else 0, 0, -1):
        act = q >= s
        for k in range(n):
            x[act] += field.evaluate(x[act], units.time(s - k / n, T), -1.0) / n
        out[s - 1, act] = x[act]

    res = units.to_metres(out.reshape(-1, 3)).reshape(T, Q, 3)
    if coords == "frame" and P is not None:
        for i in range(T):
            res[i] = inverse_transform(P[i], res[i])
    res = res.astype(np.float32)
    if coords == "frame" or P is None:
        res[q, np.arange(Q)] = p  # exactly the input, not a round trip through model units
    return res


# ---- query builders -------------------------------------------------------------------------
def _pixels_to_points(rows, cols, z, K):
    from capture.geometry import pixels_to_points

    return pixels_to_points(rows, cols, z, K)


def points_from_pixels(depth_m, K, pixels):
    """3-D points under given pixels of a depth image.

    pixels: (Q, 2) integer (row, col) inside the image. Pixels without a valid depth (0, NaN,
    inf) are dropped. Returns (points (Q', 3) float32 m camera frame, pixels (Q', 2) int32) in
    the input order; raises ValueError when a pixel is outside the image or none is valid.
    """
    depth, Km = check_depth_K(depth_m, K)
    pix = np.asarray(pixels)
    if pix.ndim != 2 or pix.shape[1] != 2 or pix.dtype.kind not in "iu":
        raise BadInput(f"pixels must be (Q, 2) integer (row, col), got shape {pix.shape} dtype {pix.dtype}")
    H, W = depth.shape
    outside = (pix[:, 0] < 0) | (pix[:, 0] >= H) | (pix[:, 1] < 0) | (pix[:, 1] >= W)
    if outside.any():
        raise BadInput(
            f"{int(outside.sum())} pixel(s) lie outside the {H}x{W} image, "
            f"e.g. (row, col) = {tuple(int(v) for v in pix[outside][0])}"
        )
    ok = valid_depth_mask(depth)[pix[:, 0], pix[:, 1]]
    if not ok.any():
        raise BadInput(f"none of the {len(pix)} query pixels has a valid depth (> 0 and finite)")
    pix = pix[ok].astype(np.int32)
    return _pixels_to_points(pix[:, 0], pix[:, 1], depth[pix[:, 0], pix[:, 1]], Km), pix


def points_from_mask(depth_m, K, mask, max_points=None, seed=0):
    """Points of a masked region ("track this cloth"): (points (Q, 3), pixels (Q, 2)).

    mask: (H, W) bool. Pixels with a valid depth inside the mask are used, row-major; with
    ``max_points`` a seeded random subset of that many is kept (still row-major).
    """
    depth, Km = check_depth_K(depth_m, K)
    m = np.asarray(mask)
    if m.shape != depth.shape:
        raise BadInput(f"mask has shape {m.shape}, the depth image {depth.shape}")
    rows, cols = np.nonzero(valid_depth_mask(depth) & m.astype(bool))
    if len(rows) == 0:
        raise BadInput(f"the mask ({int(m.astype(bool).sum())} pixels) has no pixel with a valid depth")
    if max_points is not None:
        if int(max_points) < 1:
            raise BadInput(f"max_points must be >= 1, got {max_points}")
        if len(rows) > max_points:
            keep = np.sort(np.random.default_rng(seed).choice(len(rows), int(max_points), replace=False))
            rows, cols = rows[keep], cols[keep]
    pix = np.stack([rows, cols], 1).astype(np.int32)
    return _pixels_to_points(rows, cols, depth[rows, cols], Km), pix


def grid_points(depth_m, K, step=16):
    """Points on a regular pixel grid (every ``step`` pixels, offset step // 2), valid depth only."""
    depth, Km = check_depth_K(depth_m, K)
    if int(step) < 1:
        raise BadInput(f"step must be >= 1, got {step}")
    step = int(step)
    H, W = depth.shape
    rr, cc = np.meshgrid(np.arange(step // 2, H, step), np.arange(step // 2, W, step), indexing="ij")
    ok = valid_depth_mask(depth)[rr, cc]
    if not ok.any():
        raise BadInput(f"no grid pixel (step {step}) of the {H}x{W} depth image has a valid depth")
    rows, cols = rr[ok], cc[ok]
    pix = np.stack([rows, cols], 1).astype(np.int32)
    return _pixels_to_points(rows, cols, depth[rows, cols], Km), pix


# ---- visibility -----------------------------------------------------------------------------
def visibility(tracks, depths, K, *, tol: float = 0.02, poses=None) -> np.ndarray:
    """(T, Q) bool: is track point j visible in frame i?

    Visible = in front of the camera (z > 0), projecting inside the image, onto a pixel whose
    depth is valid and agrees with the point's z within ``tol`` metres. False when out of view,
    behind a nearer surface (observed depth < z - tol), or where there is no return.
    tracks: (T, Q, 3) metres, in each frame's camera coordinates, or in the common frame when
    ``poses`` (T, 4, 4) camera -> common are given. depths: T x (H, W) metres or a callable
    i -> (H, W). K: (3, 3).
    """
    from capture.geometry import project_points

    tr = np.asarray(tracks, np.float64)
    if tr.ndim != 3 or tr.shape[2] != 3:
        raise BadInput(f"tracks must be (T, Q, 3) metres, got shape {tr.shape}")
    T, Q, _ = tr.shape
    P = check_poses(poses, T)
    if not callable(depths) and len(depths) != T:
        raise BadInput(f"depths has {len(depths)} frames, tracks have {T}")
    vis = np.zeros((T, Q), bool)
    for i in range(T):
        depth, Km = check_depth_K(depths(i) if callable(depths) else depths[i], K)
        cam = inverse_transform(None if P is None else P[i], tr[i])
        H, W = depth.shape
        with np.errstate(invalid="ignore"):
            rc = np.floor(project_points(cam, Km) + 0.5)  # nearest pixel centre; NaN behind camera
            inside = np.all(np.isfinite(rc), 1) & (rc[:, 0] >= 0) & (rc[:, 0] < H) & (rc[:, 1] >= 0) & (rc[:, 1] < W)
        r, c = rc[inside, 0].astype(np.int64), rc[inside, 1].astype(np.int64)
        d = depth[r, c].astype(np.float64)
        ok = np.isfinite(d) & (d > 0) & (np.abs(d - cam[inside, 2]) <= tol)
        vis[i, np.nonzero(inside)[0]] = ok
    return vis


# ---- files ----------------------------------------------------------------------------------
def save_tracks(path, points, visible, query_frame, label=None, confidence=None, occluded=None) -> None:
    """tracks.npz (the keys of gt/tracks.npz), atomically: ``points`` (T, Q, 3) float32 m,
    ``visible`` (T, Q) bool, ``query_frame`` (Q,) int32, ``label`` (Q,) int32, ``confidence``
    (T, Q) float32 in [0, 1] (``confidence.track_confidence``) and ``occluded`` (T, Q) bool
    (behind the depth surface, ``confidence.track_occlusion``) when given."""
    pts = np.asarray(points)
    if pts.ndim != 3 or pts.shape[2] != 3:
        raise BadInput(f"{path}: points must be (T, Q, 3), got shape {pts.shape}")
    T, Q, _ = pts.shape
    vis = np.asarray(visible)
    if vis.shape != (T, Q):
        raise BadInput(f"{path}: visible must be (T, Q) = ({T}, {Q}), got shape {vis.shape}")
    qf = np.asarray(query_frame)
    if qf.shape != (Q,):
        raise BadInput(f"{path}: query_frame must be (Q,) = ({Q},), got shape {qf.shape}")
    arrays = {"points": pts.astype(np.float32), "visible": vis.astype(bool), "query_frame": qf.astype(np.int32)}
    if label is not None:
        lab = np.asarray(label)
        if lab.shape != (Q,):
            raise BadInput(f"{path}: label must be (Q,) = ({Q},), got shape {lab.shape}")
        arrays["label"] = lab.astype(np.int32)
    if confidence is not None:
        conf = np.asarray(confidence)
        if conf.shape != (T, Q):
            raise BadInput(f"{path}: confidence must be (T, Q) = ({T}, {Q}), got shape {conf.shape}")
        arrays["confidence"] = conf.astype(np.float32)
    if occluded is not None:
        occ = np.asarray(occluded)
        if occ.shape != (T, Q):
            raise BadInput(f"{path}: occluded must be (T, Q) = ({T}, {Q}), got shape {occ.shape}")
        arrays["occluded"] = occ.astype(bool)
    atomic_savez(path, arrays)


def track_colors(Q: int, seed: int = 0) -> np.ndarray:
    """(Q, 3) uint8: a fixed bright colour per track (the same in every frame and in Rerun)."""
    hue = (np.arange(Q) * 0.61803398875 + 0.1 * seed) % 1.0  # golden-ratio hues spread evenly
    h6 = hue * 6
    k = np.stack([(5 + h6) % 6, (3 + h6) % 6, (1 + h6) % 6], 1)
    rgb = 1 - 0.85 * np.clip(np.minimum(k, 4 - k), 0, 1)  # HSV with s = 0.85, v = 1
    return (rgb * 255).astype(np.uint8)


def write_ply_frames(folder, points, visible, *, prefix: str = "tracks_") -> list:
    """One ``{prefix}%06d.ply`` per frame with every track's point (row j = track j).

    Each track keeps one colour across frames; an invisible point is written grey (0.5), so
    identity stays in the row order and visibility in the colour. Non-finite points are
    rejected (ValueError). Each file is written to a temp name and renamed. Returns the paths.
    """
    import open3d as o3d

    pts = np.asarray(points, np.float64)
    if pts.ndim != 3 or pts.shape[2] != 3:
        raise BadInput(f"{folder}: points must be (T, Q, 3), got shape {pts.shape}")
    T, Q, _ = pts.shape
    vis = np.asarray(visible, bool)
    if vis.shape != (T, Q):
        raise BadInput(f"{folder}: visible must be (T, Q) = ({T}, {Q}), got shape {vis.shape}")
    if not np.all(np.isfinite(pts)):
        raise BadInput(f"{folder}: track points contain NaN or infinite coordinates")
    os.makedirs(folder, exist_ok=True)
    base = track_colors(Q).astype(np.float64) / 255.0
    paths = []
    for i in range(T):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts[i]))
        col = np.where(vis[i][:, None], base, 0.5)
        pc.colors = o3d.utility.Vector3dVector(col)
        path = os.path.join(folder, f"{prefix}{i:06d}.ply")

        def write(tmp, pc=pc, path=path):
            if not o3d.io.write_point_cloud(tmp, pc, write_ascii=False):
                raise OSError(f"{path}: Open3D could not write the point cloud")

        atomic_write(path, write, ".ply")  # .ply: Open3D picks the format by the extension
        paths.append(path)
    return paths
