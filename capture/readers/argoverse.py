"""Argoverse 2 LiDAR logs: sweeps, poses, map ground removal, scene-flow labels.

A log folder holds ``sensors/lidar/<t_ns>.feather`` (x, y, z float16 metres in the ego-vehicle
frame: x forward, y left, z up), ``city_SE3_egovehicle.feather`` (one pose per timestamp) and
``map/`` with the ground-height raster ``*_ground_height_surface____*.npy`` and its Sim(2)
``*img_Sim2_city.json``. Optional labels (av2 scene-flow format): ``flow_labels.feather`` (one
row per point of the first sweep) and ``ego_motion.npz``.

Preprocessing is the authors' (docs/objective.md §3.3, BSFE ``argoverse_raw_data.py``): a point is
ground when |z - h| <= 0.4 m or z < h for the map height h at its city xy (points off the raster,
NaN height, are kept); the range crop (-48, -48, -2.5, 48, 48, 2.5) is strict and applied in each
frame's own ego frame. All frames are put into one common frame: the ego frame of the reference
frame (L - 1) // 2 + 1 (§3.4; frame 1 of a pair).

Reading needs pyarrow (``pip install taichi-flow[av2]``).
"""

from __future__ import annotations

import glob
import json
import os
import re

import numpy as np

from capture.errors import CaptureError, LayoutError
from capture.geometry import rigid_transform
from capture.recording import Frame, Recording

AV2_FPS = 10.0
GROUND_THRESHOLD = 0.4  # metres (BSFE GROUND_HEIGHT_THRESHOLD; av2-api's own label generator uses 0.3)
RANGE_CROP = (-48.0, -48.0, -2.5, 48.0, 48.0, 2.5)  # BSFE DEFAULT_POINT_CLOUD_RANGE, metres


def _feather(path: str, columns=None) -> dict:
    """Columns of a feather file as NumPy arrays; CaptureError naming the file when unreadable."""
    try:
        import pyarrow.feather as pf
    except ImportError:  # pragma: no cover - pyarrow is in the [av2] extra
        raise CaptureError(f"{path}: reading Argoverse 2 needs pyarrow (pip install 'taichi-flow[av2]')") from None
    try:
        t = pf.read_table(path, columns=columns)
    except FileNotFoundError:
        raise LayoutError(f"{path}: no such file") from None
    except Exception as e:  # noqa: BLE001 - any unreadable file gets one clear message
        raise CaptureError(f"{path}: not a readable feather table ({e})") from None
    return {name: t[name].to_numpy() for name in t.column_names}


def quat_to_matrix(qw, qx, qy, qz) -> np.ndarray:
    """Unit quaternions (scalar first, as AV2 stores them) -> (..., 3, 3) rotation matrices."""
    q = np.stack(np.broadcast_arrays(qw, qx, qy, qz), -1).astype(np.float64)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def reference_frame(num_frames: int) -> int:
    """The frame whose ego frame is the common frame: (L - 1) // 2 + 1 (clamped for L = 1)."""
    return min((num_frames - 1) // 2 + 1, num_frames - 1)


class GroundRaster:
    """The map's ground-height raster (metres, city z) with its Sim(2) city -> image transform.

    image (col, row) = int(s * (R @ xy_city + t)), as av2's ``Sim2.transform_from`` then
    ``astype(int64)`` (truncation), column from x and row from y.
    """

    def __init__(self, height_npy: str, sim2_json: str):
        self.path = height_npy
        try:
            self.height = np.load(height_npy).astype(np.float64)  # (H, W) metres, NaN off-map
        except Exception as e:  # noqa: BLE001
            raise CaptureError(f"{height_npy}: not a readable ground-height raster ({e})") from None
        try:
            with open(sim2_json) as f:
                s = json.load(f)
            self.R = np.asarray(s["R"], np.float64).reshape(2, 2)
            self.t = np.asarray(s["t"], np.float64).reshape(2)
            self.s = float(s["s"])
        except Exception as e:  # noqa: BLE001
            raise CaptureError(f"{sim2_json}: not a Sim(2) JSON with R, t, s ({e})") from None
        if self.height.ndim != 2:
            raise CaptureError(f"{height_npy}: expected a 2-D raster, got shape {self.height.shape}")

    @classmethod
    def find(cls, log_dir: str) -> "GroundRaster":
        hs = sorted(glob.glob(os.path.join(log_dir, "map", "*_ground_height_surface____*.npy")))
        ss = sorted(glob.glob(os.path.join(log_dir, "map", "*img_Sim2_city.json")))
        if not hs or not ss:
            raise LayoutError(
                f"{os.path.join(log_dir, 'map')}: no ground-height raster (*_ground_height_surface____*.npy "
                f"and *img_Sim2_city.json); pass remove_ground=False to keep the ground"
            )
        return cls(hs[0], ss[0])

    def height_at(self, xy_city: np.ndarray) -> np.ndarray:
        """(N, 2) city metres -> (N,) ground height in metres, NaN off the raster."""
        ij = ((xy_city @ self.R.T + self.t) * self.s).astype(np.int64)  # (N, 2) (col, row)
        H, W = self.height.shape
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < W) & (ij[:, 1] >= 0) & (ij[:, 1] < H)
        h = np.full(len(ij), np.nan)
        h[ok] = self.height[ij[ok, 1], ij[ok, 0]]
        return h

    def is_ground(self, points_city: np.ndarray, threshold: float = GROUND_THRESHOLD) -> np.ndarray:
        """(N, 3) city metres -> (N,) bool: |z - h| <= threshold or z < h (False off the raster)."""
        h = self.height_at(points_city[:, :2])
        z = points_city[:, 2]
        with np.errstate(invalid="ignore"):
            return (np.abs(z - h) <= threshold) | (z < h)


def in_range(points: np.ndarray, crop=RANGE_CROP) -> np.ndarray:
    """(N, 3) -> (N,) bool, strictly inside the (xmin, ymin, zmin, xmax, ymax, zmax) box."""
    lo, hi = np.asarray(crop[:3]), np.asarray(crop[3:])
    return np.all((points > lo) & (points < hi), axis=1)


def read_sweep(path: str) -> np.ndarray:
    """One lidar sweep -> (N, 3) float32 metres, ego frame; CaptureError naming the file."""
    c = _feather(path)
    if not all(k in c for k in "xyz"):
        raise CaptureError(f"{path}: a lidar sweep needs columns x, y, z; found {sorted(c)}")
    p = np.stack([c["x"], c["y"], c["z"]], 1).astype(np.float32)
    if not np.all(np.isfinite(p)):
        raise CaptureError(f"{path}: sweep contains NaN or infinite coordinates")
    return p


def read_time_offsets(path: str) -> np.ndarray | None:
    """One sweep's per-point capture times -> (N,) float32 seconds after the sweep's timestamp
    (the ``offset_ns`` column: each of the two spinning LiDARs sweeps its points over the frame
    interval, at its own phase), or None when the sweep has no such column."""
    c = _feather(path)
    if "offset_ns" not in c:
        return None
    t = np.asarray(c["offset_ns"], np.float64) * 1e-9
    if not np.all(np.isfinite(t)):
        raise CaptureError(f"{path}: offset_ns contains non-finite values")
    return t.astype(np.float32)


def read_poses(log_dir: str, timestamps_ns: np.ndarray) -> np.ndarray:
    """city_SE3_egovehicle at each timestamp -> (T, 4, 4) float64 ego -> city."""
    path = os.path.join(log_dir, "city_SE3_egovehicle.feather")
    c = _feather(path)
    need = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
    missing = [k for k in need if k not in c]
    if missing:
        raise CaptureError(f"{path}: missing columns {missing}")
    index = {int(t): k for k, t in enumerate(c["timestamp_ns"])}
    rows = []
    for t in timestamps_ns:
        if int(t) not in index:
            raise CaptureError(f"{path}: no pose at sweep timestamp {int(t)}")
        rows.append(index[int(t)])
    rows = np.asarray(rows)
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :3] = quat_to_matrix(c["qw"][rows], c["qx"][rows], c["qy"][rows], c["qz"][rows])
    T[:, :3, 3] = np.stack([c["tx_m"][rows], c["ty_m"][rows], c["tz_m"][rows]], 1)
    return T


def lidar_files(log_dir: str) -> list:
    """Sorted (timestamp_ns, path) of ``sensors/lidar/<t_ns>.feather``."""
    d = os.path.join(log_dir, "sensors", "lidar")
    out = []
    for p in glob.glob(os.path.join(d, "*.feather")):
        m = re.fullmatch(r"(\d+)\.feather", os.path.basename(p))
        if m:
            out.append((int(m.group(1)), p))
    if not out:
        raise LayoutError(f"{d}: no lidar sweeps (<timestamp_ns>.feather)")
    return sorted(out)


class AV2Recording(Recording):
    """An Argoverse 2 log as a Recording of point-cloud frames (lazy: sweeps read on access).

    ``rec[i].points`` (N, 3) float32 metres in frame i's ego frame; ``.poses`` (T, 4, 4)
    city_SE3_ego; ``.times`` seconds from the log's first sweep; ``.timestamps_ns`` (T,) int64;
    ``.has_gt``: ``flow_labels.feather`` present. frames: None (all), an int (the first n), a
    slice, or a list of sweep indices.
    """

    kind = "av2"
    is_rgbd = False

    def __init__(self, log_dir, *, frames=None):
        log_dir = os.fspath(log_dir)
        if not os.path.isdir(log_dir):
            raise LayoutError(f"{log_dir}: no such folder")
        files = lidar_files(log_dir)
        if frames is not None:
            if isinstance(frames, int):
                frames = slice(0, frames)
            idx = range(len(files))[frames] if isinstance(frames, slice) else list(frames)
            try:
                files = [files[int(i)] for i in idx]
            except IndexError:
                raise LayoutError(
                    f"{log_dir}: frames {frames} outside the log's {len(lidar_files(log_dir))} sweeps"
                ) from None
            if not files:
                raise LayoutError(f"{log_dir}: frames {frames} select no sweep")
        self._files = [p for _, p in files]
        self.timestamps_ns = np.asarray([t for t, _ in files], np.int64)
        if np.any(np.diff(self.timestamps_ns) <= 0):
            raise LayoutError(f"{log_dir}: frames must be distinct sweeps in time order")
        t0 = lidar_files(log_dir)[0][0]
        times = (self.timestamps_ns - t0) * 1e-9
        super().__init__(
            log_dir,
            num_frames=len(files),
            times=times,
            fps=AV2_FPS,
            intrinsics=None,
            depth_scale=None,
            poses=read_poses(log_dir, self.timestamps_ns),
            start_time=t0 * 1e-9,
        )
        self.log_id = os.path.basename(os.path.normpath(log_dir))
        self._ground = None

    def frame_source(self, i: int) -> str:
        return self._files[i]

    def _read(self, i: int) -> Frame:
        return Frame(index=i, time=float(self.times[i]), points=read_sweep(self._files[i]), source=self._files[i])

    @property
    def has_gt(self) -> bool:
        return os.path.exists(os.path.join(self.path, "flow_labels.feather"))

    @property
    def ground(self) -> GroundRaster:
        if self._ground is None:
            self._ground = GroundRaster.find(self.path)
        return self._ground

    def keep_mask(
        self, i: int, points=None, *, remove_ground=True, ground_threshold=GROUND_THRESHOLD, range_crop=RANGE_CROP
    ) -> np.ndarray:
        """(N,) bool: the points of sweep i that the authors feed to the model."""
        p = self[i].points if points is None else points
        keep = np.ones(len(p), bool) if range_crop is None else in_range(p, range_crop)
        if remove_ground:
            keep &= ~self.ground.is_ground(rigid_transform(self.poses[i], p), ground_threshold)
        return keep

    def to_sequence(
        self,
        *,
        remove_ground=True,
        ground_threshold=GROUND_THRESHOLD,
        range_crop=RANGE_CROP,
        max_points=None,
        seed=0,
        common_frame=True,
    ):
        """The preprocessed sweeps as a ``capture.Sequence``.

        common_frame=True (default): every frame's points are in ONE frame, the ego frame of the
        reference frame r = (L-1)//2 + 1, so a fit needs no poses; ``poses`` is then None and
        ``meta["ego_to_common"]`` holds the (T, 4, 4) ego_i -> common transforms (to map flow
        back). common_frame=False: points stay in each frame's own ego frame and ``poses`` =
        ego_i -> common (fit with ``use_poses``), as the Sequence contract has it.
        ``point_data["keep_index"]``: int64 indices of the kept points into the raw sweep;
        ``point_data["time_offset"]`` (when every sweep has ``offset_ns``): each kept point's
        capture time, float32 seconds after its sweep's timestamp.
        max_points: an optional seeded random cap per frame (the authors do not subsample AV2).
        """
        from capture.sequence import Sequence

        T = len(self)
        r = reference_frame(T)
        to_common = np.linalg.inv(self.poses[r]) @ self.poses  # (T, 4, 4) ego_i -> ego_r
        points, keep_idx, offsets = [], [], []
        for i in range(T):
            p = self[i].points
            k = np.nonzero(
                self.keep_mask(
                    i, p, remove_ground=remove_ground, ground_threshold=ground_threshold, range_crop=range_crop
                )
            )[0]
            if max_points is not None and len(k) > max_points:
                k = np.sort(np.random.default_rng([seed, i]).choice(k, size=int(max_points), replace=False))
            if len(k) == 0:
                raise CaptureError(f"{self._files[i]}: no point left after ground removal and range crop")
            q = p[k]
            points.append(rigid_transform(to_common[i], q).astype(np.float32) if common_frame else q)
            keep_idx.append(k.astype(np.int64))
            if offsets is not None:
                t = read_time_offsets(self._files[i])
                offsets = None if t is None or len(t) != len(p) else offsets + [t[k]]
        meta = {
            "fps": AV2_FPS,
            "kind": "av2",
            "reference_frame": int(r),
            "preset": "lidar",
            "log_id": self.log_id,
            "common_frame": bool(common_frame),
            "timestamps_ns": [int(t) for t in self.timestamps_ns],
            "ego_to_common": to_common.tolist(),
            "preprocessing": {
                "remove_ground": bool(remove_ground),
                "ground_threshold": float(ground_threshold),
                "range_crop": None if range_crop is None else list(map(float, range_crop)),
                "max_points": max_points,
                "seed": seed,
            },
        }
        return Sequence(
            points=points,
            times=self.times.copy(),
            poses=None if common_frame else to_common,
            source=self.path,
            point_data={"keep_index": keep_idx, **({"time_offset": offsets} if offsets is not None else {})},
            meta=meta,
        )

    def __repr__(self):
        return f"AV2Recording({self.path!r}, {len(self)} sweeps, has_gt={self.has_gt})"


def load_av2_labels(log_dir: str) -> dict:
    """The scene-flow labels of a log's first sweep (av2 ``flow_labels.feather`` format).

    Returns flow (N, 3) float32 metres (p + flow = the point at t1 in the t1 ego frame, ego
    motion included), classes (N,) uint8 AV2 category index (0 = background), dynamic (N,) bool,
    is_ground (N,) bool, valid (N,) bool (all True when the file has no validity column;
    ``has_valid`` says which), ego_motion (4, 4) float64 ego1_SE3_ego0 (from ego_motion.npz, else
    from the poses of the first two sweeps), points0 (N, 3) float32 raw first sweep (ego0), and
    timestamps_ns (2,).
    """
    log_dir = os.fspath(log_dir)
    path = os.path.join(log_dir, "flow_labels.feather")
    c = _feather(path)
    need = ("flow_tx_m", "flow_ty_m", "flow_tz_m", "classes", "dynamic")
    missing = [k for k in need if k not in c]
    if missing:
        raise CaptureError(f"{path}: missing columns {missing}")
    files = lidar_files(log_dir)
    if len(files) < 2:
        raise LayoutError(f"{os.path.join(log_dir, 'sensors', 'lidar')}: labels need two sweeps, found {len(files)}")
    points0 = read_sweep(files[0][1])
    n = len(c["classes"])
    if len(points0) != n:
        raise CaptureError(f"{path}: {n} label rows but the first sweep {files[0][1]} has {len(points0)} points")
    ground_key = "is_ground_0" if "is_ground_0" in c else ("is_ground" if "is_ground" in c else None)
    valid_key = next((k for k in ("is_valid", "valid") if k in c), None)
    out = {
        "flow": np.stack([c["flow_tx_m"], c["flow_ty_m"], c["flow_tz_m"]], 1).astype(np.float32),
        "classes": c["classes"].astype(np.uint8),
        "dynamic": c["dynamic"].astype(bool),
        "is_ground": c[ground_key].astype(bool) if ground_key else np.zeros(n, bool),
        "valid": c[valid_key].astype(bool) if valid_key else np.ones(n, bool),
        "has_valid": valid_key is not None,
        "points0": points0,
        "timestamps_ns": np.asarray([files[0][0], files[1][0]], np.int64),
    }
    em = os.path.join(log_dir, "ego_motion.npz")
    if os.path.exists(em):
        try:
            E = np.load(em)["ego_motion"].astype(np.float64).reshape(-1, 4, 4)[0]
        except Exception as e:  # noqa: BLE001
            raise CaptureError(f"{em}: expected an 'ego_motion' (1, 4, 4) array ({e})") from None
        out["ego_motion_source"] = "ego_motion.npz"
    else:
        P = read_poses(log_dir, out["timestamps_ns"])
        E = np.linalg.inv(P[1]) @ P[0]
        out["ego_motion_source"] = "city_SE3_egovehicle.feather"
    out["ego_motion"] = E
    return out
