"""The TUM RGB-D folder: ``rgb.txt`` + ``depth.txt`` (timestamped lists), 5000 per metre, colour
and depth associated by nearest timestamp within 20 ms; optional ``groundtruth.txt`` poses.
"""

from __future__ import annotations

import os
import warnings

import numpy as np

from capture.errors import LayoutError
from capture.intrinsics import TUM_DEFAULT
from capture.readers.common import K_source, folder_intrinsics, read_color, read_depth_png, resolve_depth_scale
from capture.recording import DEFAULT_RGBD_FPS, Frame, Recording, check_fps, poses_for
from capture.timing import TUM_MAX_DT, associate


def read_tum_list(path: str):
    """``rgb.txt``/``depth.txt``: lines ``timestamp filename`` -> (times (n,) float64, files)."""
    folder = os.path.dirname(path)
    ts, files = [], []
    try:
        with open(path) as f:
            for k, ln in enumerate(f, 1):
                s = ln.strip()
                if not s or s.startswith("#"):
                    continue
                parts = s.split()
                try:
                    t = float(parts[0])
                except ValueError:
                    t = None
                if len(parts) < 2 or t is None or not np.isfinite(t):
                    raise LayoutError(f"{path}:{k}: expected 'timestamp filename', got {s!r}")
                ts.append(t)
                files.append(os.path.join(folder, parts[1]))
    except (OSError, UnicodeDecodeError) as e:
        raise LayoutError(f"{path}: cannot read ({e})") from None
    if not ts:
        raise LayoutError(f"{path}: lists no frames")
    order = np.argsort(ts, kind="stable")
    return np.asarray(ts)[order], [files[i] for i in order]


def read_tum_groundtruth(path: str, times_abs: np.ndarray, max_gap: float = TUM_MAX_DT):
    """TUM ``groundtruth.txt`` (t tx ty tz qx qy qz qw, camera-to-world) at the given absolute times.

    Interpolates (linear translation, slerp rotation) between the two nearest samples. Returns
    (T, 4, 4) float64, or None (with a warning) when a frame lies outside the ground truth or
    farther than ``max_gap`` from a sample.
    """
    try:
        with open(path) as f:
            rows = [ln.split() for ln in f if ln.strip() and not ln.lstrip().startswith("#")]
        g = np.array(rows, dtype=np.float64)
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise LayoutError(f"{path}: expected lines 'timestamp tx ty tz qx qy qz qw' ({e})") from None
    if g.ndim != 2 or g.shape[1] != 8 or not np.all(np.isfinite(g)):
        raise LayoutError(f"{path}: expected lines of 8 numbers 'timestamp tx ty tz qx qy qz qw'")
    g = g[np.argsort(g[:, 0], kind="stable")]
    tg = g[:, 0]
    j = np.searchsorted(tg, times_abs, side="right")
    if np.any(j == 0) or np.any(j == len(tg)):
        warnings.warn(f"{path}: some frames lie outside the ground-truth time span: no poses", stacklevel=3)
        return None
    t0, t1 = tg[j - 1], tg[j]
    if np.any(np.minimum(times_abs - t0, t1 - times_abs) > max_gap):
        warnings.warn(
            f"{path}: some frames are more than {max_gap * 1000:.0f} ms from a ground-truth sample: no poses",
            stacklevel=3,
        )
        return None
    w = np.where(t1 > t0, (times_abs - t0) / np.maximum(t1 - t0, 1e-12), 0.0)
    poses = np.tile(np.eye(4), (len(times_abs), 1, 1))
    poses[:, :3, 3] = (1 - w)[:, None] * g[j - 1, 1:4] + w[:, None] * g[j, 1:4]
    q = _slerp(g[j - 1, 4:8], g[j, 4:8], w)
    poses[:, :3, :3] = _quat_xyzw_to_matrix(q)
    return poses


def _slerp(q0, q1, w):
    q0 = q0 / np.linalg.norm(q0, axis=1, keepdims=True)
    q1 = q1 / np.linalg.norm(q1, axis=1, keepdims=True)
    d = np.sum(q0 * q1, axis=1)
    q1 = np.where(d[:, None] < 0, -q1, q1)  # take the short way round
    d = np.abs(d)
    th = np.arccos(np.clip(d, -1.0, 1.0))
    s = np.sin(th)
    near = s < 1e-9
    a = np.where(near, 1 - w, np.sin((1 - w) * th) / np.where(near, 1, s))
    b = np.where(near, w, np.sin(w * th) / np.where(near, 1, s))
    q = a[:, None] * q0 + b[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _quat_xyzw_to_matrix(q):
    x, y, z, w = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        1,
    )


class TUMRecording(Recording):
    kind = "tum"

    def __init__(self, path, *, depth_scale=None, intrinsics=None, fps=None):
        path = os.fspath(path)
        t_d, d_files = read_tum_list(os.path.join(path, "depth.txt"))
        t_c, c_files = read_tum_list(os.path.join(path, "rgb.txt"))
        pairs = associate(t_d, t_c)
        if len(pairs) == 0:
            raise LayoutError(
                f"{path}: no colour frame in rgb.txt lies within {TUM_MAX_DT * 1000:.0f} ms "
                f"of a depth frame in depth.txt"
            )
        self.depth_files = [d_files[i] for i in pairs[:, 0]]
        self.color_files = [c_files[j] for j in pairs[:, 1]]
        self.depth_times_abs = t_d[pairs[:, 0]]
        tie = np.nonzero(np.diff(self.depth_times_abs) <= 0)[0]
        if len(tie):
            k = int(tie[0])
            raise LayoutError(
                f"{os.path.join(path, 'depth.txt')}: {os.path.basename(self.depth_files[k])} and "
                f"{os.path.basename(self.depth_files[k + 1])} share the timestamp "
                f"{self.depth_times_abs[k]:.6f}; every depth frame needs its own time"
            )
        self.color_times_abs = t_c[pairs[:, 1]]
        n = len(pairs)
        scale = resolve_depth_scale(depth_scale, 5000.0, path)
        depth0 = read_depth_png(self.depth_files[0], scale)
        H, W = depth0.shape
        K, k_src = folder_intrinsics(path, intrinsics, H, W, required=False, default=TUM_DEFAULT)
        K.check_size(H, W, self.depth_files[0], K_source(path, intrinsics))
        read_color(self.color_files[0], (H, W))
        if fps is not None:
            fps_ = check_fps(fps, "fps override")
            times = np.arange(n) / fps_
        else:
            times = self.depth_times_abs - self.depth_times_abs[0]
            fps_ = float(1.0 / np.median(np.diff(times))) if n > 1 else DEFAULT_RGBD_FPS
        poses = poses_for(path, n)
        gt = os.path.join(path, "groundtruth.txt")
        if poses is None and os.path.isfile(gt):
            poses = read_tum_groundtruth(gt, self.depth_times_abs)
        super().__init__(
            path,
            num_frames=n,
            times=times,
            fps=fps_,
            intrinsics=K,
            depth_scale=scale,
            poses=poses,
            start_time=float(self.depth_times_abs[0]),
        )
        self.intrinsics_source = k_src
        self.depth_scale_source = "option" if depth_scale is not None else "assumed (TUM RGB-D, 5000 per metre)"
        self.fps_source = "option" if fps is not None else "depth.txt timestamps"

    def frame_source(self, i):
        return self.depth_files[i]

    def _read(self, i):
        size = self.intrinsics.image_size
        return Frame(
            index=i,
            time=float(self.times[i]),
            depth=read_depth_png(self.depth_files[i], self.depth_scale, size),
            color=read_color(self.color_files[i], size),
            source=self.depth_files[i],
        )
