"""A folder of point-cloud frames: ``.ply``/``.pcd``/``.npy``/``.npz``, one file a frame, in
natural order (frame2 before frame10), float metres.
"""

from __future__ import annotations

import os

import numpy as np

from capture.errors import FrameError, LayoutError
from capture.readers.common import fps_source, list_files
from capture.recording import DEFAULT_POINTS_FPS, Frame, Recording, frame_times, poses_for

POINT_EXT = (".ply", ".pcd", ".npy", ".npz")
MAX_COORDINATE_M = 1e5  # 100 km: beyond, float32 keeps less than a centimetre (other units, or a bad file)


def read_point_file(path: str):
    """A point-cloud frame -> (points (N, 3) float32 metres, colors (N, 3) uint8 or None)."""
    ext = os.path.splitext(path)[1].lower()
    colors = None
    if ext in (".npy", ".npz"):
        try:
            z = np.load(path, allow_pickle=False)
        except Exception as e:  # noqa: BLE001 - any unreadable file gets one clear message
            raise FrameError(f"{path}: not a readable NumPy file ({e})") from None
        if ext == ".npz":
            keys = list(z.keys())
            key = next((k for k in ("points", "xyz", "positions") if k in keys), keys[0] if len(keys) == 1 else None)
            if key is None:
                raise FrameError(f"{path}: no 'points' array (keys: {', '.join(keys) or 'none'})")
            pts = z[key]
            if "colors" in keys:
                colors = z["colors"]
        else:
            pts = z
    elif ext in (".ply", ".pcd"):
        import open3d as o3d

        if not os.path.isfile(path):
            raise FrameError(f"{path}: frame file not found")
        pc = o3d.io.read_point_cloud(path, remove_nan_points=False, remove_infinite_points=False)
        pts = np.asarray(pc.points)
        if len(pts) == 0:
            raise FrameError(f"{path}: unreadable, corrupt, or has no points")
        if pc.has_colors():
            colors = np.asarray(pc.colors)
    else:
        raise FrameError(f"{path}: not a point-cloud file ({', '.join(POINT_EXT)})")
    pts = np.asarray(pts)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.issubdtype(pts.dtype, np.number):
        raise FrameError(f"{path}: points must be a numeric (N, 3) array, got {pts.dtype} {pts.shape}")
    if not np.issubdtype(pts.dtype, np.floating):
        raise FrameError(
            f"{path}: points are {pts.dtype} integers; point-cloud frames are float metres "
            f"(integer millimetres? divide by 1000 and save as float32)"
        )
    if not np.all(np.isfinite(pts)):
        bad = int(np.sum(~np.all(np.isfinite(pts), axis=1)))
        raise FrameError(f"{path}: {bad} point(s) have NaN or infinite coordinates")
    far = float(np.abs(pts).max()) if len(pts) else 0.0
    if far > MAX_COORDINATE_M:
        raise FrameError(
            f"{path}: coordinates reach {far:.3g} m (more than {MAX_COORDINATE_M:g} m); point-cloud "
            f"frames are metres (millimetres? divide by 1000)"
        )
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != pts.shape:
            raise FrameError(f"{path}: colors have shape {colors.shape}, points {pts.shape}")
        if colors.dtype != np.uint8:  # Open3D stores colours as floats in [0, 1]
            colors = np.clip(np.round(colors.astype(np.float64) * 255), 0, 255).astype(np.uint8)
    return pts.astype(np.float32), colors


class PointsRecording(Recording):
    kind = "points"
    is_rgbd = False

    def __init__(self, path, *, depth_scale=None, intrinsics=None, fps=None):
        path = os.fspath(path)
        self.files = list_files(path, POINT_EXT)
        if not self.files:
            raise LayoutError(f"{path}: no point-cloud files ({', '.join(POINT_EXT)})")
        read_point_file(self.files[0])
        n = len(self.files)
        times, fps_, t0 = frame_times(path, n, fps, DEFAULT_POINTS_FPS)
        super().__init__(
            path,
            num_frames=n,
            times=times,
            fps=fps_,
            intrinsics=None,
            depth_scale=None,
            poses=poses_for(path, n),
            start_time=t0,
        )
        self.fps_source = fps_source(path, fps)

    def frame_source(self, i):
        return self.files[i]

    def _read(self, i):
        pts, colors = read_point_file(self.files[i])
        return Frame(index=i, time=float(self.times[i]), points=pts, colors=colors, source=self.files[i])
