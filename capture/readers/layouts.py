"""The recording layouts ``capture.open`` detects, one Recording subclass each.

- ``Open3DRecording``: ``color/*.png|jpg`` + ``depth/*.png`` (uint16, 1000 per metre) + the
  intrinsics beside them (``find_intrinsics``: an Open3D JSON, ``intrinsics.txt`` / ``K.txt``
  as a 3x3 or 4x4 text matrix, or a ROS ``camera_info.yaml``); optional ``timestamps.txt``,
  ``meta.json``, ``trajectory.log``, ``gt/``.
- ``TUMRecording``: ``rgb.txt`` + ``depth.txt`` (timestamped lists), 5000 per metre, colour and
  depth associated by nearest timestamp within 20 ms; optional ``groundtruth.txt`` poses.
- ``PointsRecording``: a folder of ``.ply``/``.pcd``/``.npy``/``.npz`` point-cloud frames.
- ``RealSenseRecording``: a ``.bag`` via ``open3d.t.io.RSBagReader``.
- ``KinectRecording``: an Azure Kinect ``.mkv`` via ``open3d.io.AzureKinectMKVReader``.
- ROS 1 ``.bag``, ROS 2 bag folders (``metadata.yaml``), ``.mcap`` and ``.db3`` files are read by
  ``capture.readers.rosbag`` (the RealSense SDK's own ``.bag`` layout stays with Open3D's reader).
- Argoverse 2 logs (``sensors/lidar/*.feather``) are read by ``capture.readers.argoverse``.

Opening validates cheaply (file counts, the first frame's type and size); each frame is
validated again when it is read, so a corrupt file found late still raises a ``FrameError``
that names it.
"""

from __future__ import annotations

import glob
import os
import re
import warnings

import numpy as np

from capture.errors import CaptureError, FrameError, IntrinsicsError, LayoutError
from capture.intrinsics import (
    TUM_DEFAULT,
    Intrinsics,
    describe_intrinsics_value,
    read_intrinsics_file,
    resolve_intrinsics,
)
from capture.recording import (
    DEFAULT_POINTS_FPS,
    DEFAULT_RGBD_FPS,
    Frame,
    Recording,
    check_fps,
    frame_times,
    poses_for,
    read_meta,
)
from capture.timing import TUM_MAX_DT, associate


COLOR_EXT = (".png", ".jpg", ".jpeg")
POINT_EXT = (".ply", ".pcd", ".npy", ".npz")
MAX_COORDINATE_M = 1e5  # 100 km: beyond, float32 keeps less than a centimetre (other units, or a bad file)


def natural_key(path: str):
    """Sort key that orders frame2 before frame10."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", os.path.basename(path))]


def list_files(folder: str, exts) -> list:
    if not os.path.isdir(folder):
        return []
    names = [n for n in os.listdir(folder) if n.lower().endswith(exts) and not n.startswith(".")]
    return sorted((os.path.join(folder, n) for n in names), key=natural_key)


# ---- image files ---------------------------------------------------------------------------


def _imread(path: str, flags):
    import cv2

    if not os.path.isfile(path):
        raise FrameError(f"{path}: frame file not found")
    # cv2.imread returns None for a corrupt or truncated file; imdecode avoids its path quirks.
    try:
        buf = np.fromfile(path, dtype=np.uint8)
    except OSError as e:
        raise FrameError(f"{path}: cannot read ({e})") from None
    img = cv2.imdecode(buf, flags) if buf.size else None
    if img is None:
        raise FrameError(f"{path}: corrupt, truncated or not an image file")
    return img


def read_depth_png(path: str, scale: float, size=None) -> np.ndarray:
    """A 16-bit depth PNG -> (H, W) float32 metres (raw / scale; 0 stays 0 = no return)."""
    import cv2

    raw = _imread(path, cv2.IMREAD_UNCHANGED)
    if raw.ndim != 2:
        raise FrameError(f"{path}: depth must be a single-channel 16-bit image, got {raw.shape[2]} channels")
    if raw.dtype != np.uint16:
        bits = raw.dtype.itemsize * 8
        raise FrameError(
            f"{path}: depth must be 16-bit (uint16), got {bits}-bit {raw.dtype}; "
            f"an 8-bit depth image has lost its range"
        )
    if size is not None and raw.shape != tuple(size):
        raise FrameError(
            f"{path}: depth is {raw.shape[1]}x{raw.shape[0]}, expected "
            f"{size[1]}x{size[0]} (width x height) like the rest of the recording"
        )
    return raw.astype(np.float32) / np.float32(scale)


def read_color(path: str, size=None) -> np.ndarray:
    """A colour image -> (H, W, 3) uint8 RGB."""
    import cv2

    bgr = _imread(path, cv2.IMREAD_COLOR)
    if size is not None and bgr.shape[:2] != tuple(size):
        raise FrameError(
            f"{path}: colour is {bgr.shape[1]}x{bgr.shape[0]}, expected "
            f"{size[1]}x{size[0]} (width x height) like its depth image"
        )
    return np.ascontiguousarray(bgr[:, :, ::-1])


def _depth_scale(value, default, what) -> float:
    if value is None:
        return float(default)
    try:
        s = float(value)
    except (TypeError, ValueError):
        raise CaptureError(f"{what}: depth_scale must be a number (depth units per metre), got {value!r}") from None
    if not np.isfinite(s) or s <= 0:
        raise CaptureError(f"{what}: depth_scale must be positive (depth units per metre), got {value!r}")
    return s


# Intrinsics files read beside the frames when there is no Open3D JSON, in this order.
INTRINSICS_FILES = ("intrinsics.txt", "intrinsic.txt", "K.txt", "camera_info.yaml", "camera_info.yml")


def find_intrinsics(folder: str) -> str | None:
    """The intrinsics file of a recording folder: an Open3D JSON (``find_intrinsics_json``), else
    the first of ``INTRINSICS_FILES`` (a 3x3/4x4 text matrix, a ROS camera calibration YAML)."""
    p = find_intrinsics_json(folder)
    if p is not None:
        return p
    for name in INTRINSICS_FILES:
        q = os.path.join(folder, name)
        if os.path.isfile(q):
            return q
    return None


def find_intrinsics_json(folder: str) -> str | None:
    """``camera_intrinsic.json``, ``intrinsic.json``, or the one other ``*.json`` (not meta.json)."""
    for name in ("camera_intrinsic.json", "intrinsic.json"):
        p = os.path.join(folder, name)
        if os.path.isfile(p):
            return p
    others = [p for p in sorted(glob.glob(os.path.join(folder, "*.json"))) if os.path.basename(p) != "meta.json"]
    if len(others) == 1:
        return others[0]
    if len(others) > 1:
        raise IntrinsicsError(
            f"{folder}: several JSON files ({', '.join(map(os.path.basename, others))}) "
            f"and no camera_intrinsic.json: pass intrinsics= to say which one"
        )
    return None


# ---- Open3D folder ---------------------------------------------------------------------------


class Open3DRecording(Recording):
    kind = "open3d"

    def __init__(self, path, *, depth_scale=None, intrinsics=None, fps=None):
        path = os.fspath(path)
        ddir = os.path.join(path, "depth")
        self.depth_files = list_files(ddir, (".png",))
        if not self.depth_files:
            raise LayoutError(f"{ddir}: no depth PNG files")
        cdir = next(
            (os.path.join(path, d) for d in ("color", "image", "rgb") if os.path.isdir(os.path.join(path, d))), None
        )
        self.color_files = list_files(cdir, COLOR_EXT) if cdir else None
        n = len(self.depth_files)
        if self.color_files is not None and len(self.color_files) != n:
            raise LayoutError(
                f"{path}: {len(self.color_files)} colour images in {cdir} but {n} depth "
                f"images in {ddir}: every frame needs one of each"
            )
        meta = read_meta(path)
        scale = _depth_scale(depth_scale if depth_scale is not None else meta.get("depth_scale"), 1000.0, path)
        depth0 = read_depth_png(self.depth_files[0], scale)  # validates type before anything else
        H, W = depth0.shape
        K, k_src = _layout_intrinsics(path, intrinsics, H, W, required=True)
        K.check_size(H, W, self.depth_files[0], K_source(path, intrinsics))
        if self.color_files is not None:
            read_color(self.color_files[0], (H, W))
        times, fps_, t0 = frame_times(path, n, fps, DEFAULT_RGBD_FPS)
        super().__init__(
            path,
            num_frames=n,
            times=times,
            fps=fps_,
            intrinsics=K,
            depth_scale=scale,
            poses=poses_for(path, n),
            start_time=t0,
        )
        self.intrinsics_source = k_src
        self.depth_scale_source = (
            "option"
            if depth_scale is not None
            else "meta.json"
            if meta.get("depth_scale") is not None
            else "assumed (16-bit millimetres)"
        )
        self.fps_source = _fps_source(path, fps)

    def frame_source(self, i):
        return self.depth_files[i]

    def _read(self, i):
        size = self.intrinsics.image_size
        depth = read_depth_png(self.depth_files[i], self.depth_scale, size)
        color = read_color(self.color_files[i], size) if self.color_files is not None else None
        return Frame(index=i, time=float(self.times[i]), depth=depth, color=color, source=self.depth_files[i])


def K_source(path, override):
    return os.fspath(override) if isinstance(override, (str, os.PathLike)) else path


def _fps_source(path, fps) -> str:
    if fps is not None:
        return "option"
    if os.path.isfile(os.path.join(path, "timestamps.txt")):
        return "timestamps.txt"
    return "meta.json" if "fps" in read_meta(path) else "assumed"


def _layout_intrinsics(folder, override, H, W, *, required, default=None):
    """(Intrinsics or None, where they came from: a file path, "option: ...", "assumed: ...")."""
    if override is not None:
        return resolve_intrinsics(
            override, H, W, "intrinsics override"
        ), f"option ({describe_intrinsics_value(override)})"
    p = find_intrinsics(folder)
    if p is not None:
        return read_intrinsics_file(p, H, W), f"found: {p}"
    if default is not None:
        return default, "assumed (the TUM RGB-D default)"
    if required:
        raise IntrinsicsError(
            f"{folder}: no intrinsics JSON (camera_intrinsic.json) or intrinsics file "
            f"({', '.join(INTRINSICS_FILES)}) found; pass intrinsics= (a file path, fx,fy,cx,cy "
            f"or a 3x3 K; on the command line --intrinsics)"
        )
    return None, None


# ---- TUM RGB-D ------------------------------------------------------------------------------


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
        scale = _depth_scale(depth_scale, 5000.0, path)
        depth0 = read_depth_png(self.depth_files[0], scale)
        H, W = depth0.shape
        K, k_src = _layout_intrinsics(path, intrinsics, H, W, required=False, default=TUM_DEFAULT)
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


# ---- point-cloud folder ----------------------------------------------------------------------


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
        self.fps_source = _fps_source(path, fps)

    def frame_source(self, i):
        return self.files[i]

    def _read(self, i):
        pts, colors = read_point_file(self.files[i])
        return Frame(index=i, time=float(self.times[i]), points=pts, colors=colors, source=self.files[i])


# ---- video containers (RealSense .bag, Azure Kinect .mkv) -------------------------------------


class _VideoRecording(Recording):
    """Shared logic: scan once at open for the frame count and timestamps, then seek on access."""

    def _seek_read(self, i):
        if i != self._next:
            if not self._reader.seek_timestamp(int(self._t_us[i])):
                raise FrameError(f"{self.path}: cannot seek to frame {i}")
            self._next = i
        rgbd = self._reader.next_frame()
        self._next = i + 1
        return rgbd

    def close(self):
        r = getattr(self, "_reader", None)
        if r is not None and r.is_opened():
            r.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    def _frame_from(self, i, rgbd):
        depth = np.asarray(rgbd.depth).squeeze()
        color = np.asarray(rgbd.color)
        src = f"{self.path}#frame{i}"
        if depth.ndim != 2 or depth.size == 0:
            raise FrameError(f"{src}: the reader returned no depth image")
        if depth.dtype != np.uint16:
            raise FrameError(f"{src}: depth must be 16-bit, got {depth.dtype}")
        if self.intrinsics is not None:
            self.intrinsics.check_size(*depth.shape, src, self.path)
        if color.ndim == 3 and color.shape[:2] == depth.shape:
            color = np.ascontiguousarray(color[:, :, :3]).astype(np.uint8)
        else:
            color = None
        return Frame(
            index=i,
            time=float(self.times[i]),
            depth=depth.astype(np.float32) / np.float32(self.depth_scale),
            color=color,
            source=src,
        )


class RealSenseRecording(_VideoRecording):
    kind = "realsense"

    def __init__(self, path, *, depth_scale=None, intrinsics=None, fps=None):
        import open3d as o3d

        path = os.fspath(path)
        if not hasattr(o3d.t.io, "RSBagReader"):
            raise CaptureError(f"{path}: this Open3D build has no RealSense support (o3d.t.io.RSBagReader)")
        self._reader = o3d.t.io.RSBagReader()
        if not self._reader.open(path):
            raise LayoutError(f"{path}: not a readable RealSense .bag file")
        md = self._reader.metadata
        t_us = []
        while not self._reader.is_eof():
            rgbd = self._reader.next_frame()
            if rgbd.depth.is_empty():
                break
            t_us.append(self._reader.get_timestamp())
        if len(t_us) == 0:
            raise LayoutError(f"{path}: the .bag holds no depth frames")
        self._t_us = np.asarray(t_us, dtype=np.int64)
        self._next = len(t_us)
        scale = _depth_scale(depth_scale, md.depth_scale, path)
        if intrinsics is not None:
            K = resolve_intrinsics(intrinsics, md.height, md.width, "intrinsics override")
        else:
            K = Intrinsics.from_open3d(md.intrinsics, f"{path} metadata")
        n = len(t_us)
        if fps is not None:
            fps_ = check_fps(fps, "fps override")
            times = np.arange(n) / fps_
        else:
            times = (self._t_us - self._t_us[0]) / 1e6
            fps_ = float(md.fps) if md.fps > 0 else DEFAULT_RGBD_FPS
        super().__init__(
            path,
            num_frames=n,
            times=times,
            fps=fps_,
            intrinsics=K,
            depth_scale=scale,
            start_time=float(self._t_us[0]) / 1e6,
        )

    def _read(self, i):
        return self._frame_from(i, self._seek_read(i))


class KinectRecording(_VideoRecording):
    kind = "kinect"

    def __init__(self, path, *, depth_scale=None, intrinsics=None, fps=None):
        import open3d as o3d

        path = os.fspath(path)
        if not hasattr(o3d.io, "AzureKinectMKVReader"):
            raise CaptureError(f"{path}: this Open3D build has no Azure Kinect support")
        self._reader = o3d.io.AzureKinectMKVReader()
        try:
            ok = self._reader.open(path)
        except RuntimeError as e:
            raise CaptureError(
                f"{path}: reading Azure Kinect .mkv needs Microsoft's libk4a and libk4arecord "
                f"(Azure Kinect SDK); Open3D said: {str(e).strip()}"
            ) from None
        if not ok:
            raise LayoutError(f"{path}: not a readable Azure Kinect .mkv file")
        md = self._reader.get_metadata()
        fps_ = check_fps(fps, "fps override") if fps is not None else DEFAULT_RGBD_FPS
        n = 0
        while not self._reader.is_eof():
            if self._reader.next_frame() is None:
                break
            n += 1
        if n == 0:
            raise LayoutError(f"{path}: the .mkv holds no frames")
        # The Python binding exposes no per-frame timestamps or calibration: frames are evenly spaced.
        self._t_us = (np.arange(n) * 1e6 / fps_).astype(np.int64)
        self._next = n
        K = (
            resolve_intrinsics(intrinsics, md.height, md.width, "intrinsics override")
            if intrinsics is not None
            else None
        )
        if K is None:
            warnings.warn(
                f"{path}: Open3D does not expose the Kinect calibration; pass intrinsics= to back-project", stacklevel=3
            )
        super().__init__(
            path,
            num_frames=n,
            times=self._t_us / 1e6,
            fps=fps_,
            intrinsics=K,
            depth_scale=_depth_scale(depth_scale, 1000.0, path),
        )

    def _read(self, i):
        rgbd = self._seek_read(i)
        if rgbd is None:
            raise FrameError(f"{self.path}#frame{i}: the reader returned no frame")
        return self._frame_from(i, rgbd)


# ---- detection ---------------------------------------------------------------------------------


def detect(path) -> str:
    """The layout of ``path``: "open3d", "tum", "realsense", "rosbag", "kinect", "points" or "av2".

    Raises LayoutError for a missing path, an empty folder, or an unknown layout.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise LayoutError(f"{path}: no such file or folder")
    if os.path.isfile(path):
        ext = os.path.splitext(path)[1].lower()
        if ext == ".bag":
            from capture.readers.rosbag import is_realsense_sdk_bag, is_ros1_bag

            # A ROS 1 bag goes through rosbags, unless it is the RealSense SDK's own layout.
            return "rosbag" if is_ros1_bag(path) and not is_realsense_sdk_bag(path) else "realsense"
        if ext in (".mcap", ".db3"):
            return "rosbag"
        if ext == ".mkv":
            return "kinect"
        raise LayoutError(
            f"{path}: unknown recording file type {ext or '(none)'!r}; expected a folder, a "
            f"ROS or RealSense .bag, an .mcap or .db3 file, or an Azure Kinect .mkv"
        )
    entries = [e for e in os.listdir(path) if not e.startswith(".")]
    if not entries:
        raise LayoutError(f"{path}: the folder is empty")
    if os.path.isfile(os.path.join(path, "metadata.yaml")):
        return "rosbag"  # a ROS 2 bag folder
    if _is_av2_log(path) or _single_av2_log(path, entries):
        return "av2"
    tum = [n for n in ("rgb.txt", "depth.txt") if os.path.isfile(os.path.join(path, n))]
    if len(tum) == 2:
        return "tum"
    if tum:
        missing = "depth.txt" if tum == ["rgb.txt"] else "rgb.txt"
        raise LayoutError(
            f"{os.path.join(path, missing)}: missing; a TUM RGB-D folder needs both rgb.txt and "
            f"depth.txt (found only {tum[0]})"
        )
    if os.path.isdir(os.path.join(path, "depth")):
        return "open3d"
    if list_files(path, POINT_EXT):
        return "points"
    raise LayoutError(
        f"{path}: unknown recording layout; expected depth/ (+ color/) with an intrinsics JSON (Open3D), "
        f"rgb.txt + depth.txt (TUM RGB-D), .ply/.pcd/.npy/.npz frames, or sensors/lidar/*.feather "
        f"(Argoverse 2); found {', '.join(sorted(entries)[:8])}"
    )


def _is_av2_log(path) -> bool:
    return bool(glob.glob(os.path.join(path, "sensors", "lidar", "*.feather")))


def _single_av2_log(path, entries) -> str | None:
    """A folder holding exactly one Argoverse 2 log folder (as the AV2 downloads are laid out)."""
    if len(entries) == 1 and _is_av2_log(os.path.join(path, entries[0])):
        return os.path.join(path, entries[0])
    return None


READERS = {
    "open3d": Open3DRecording,
    "tum": TUMRecording,
    "points": PointsRecording,
    "realsense": RealSenseRecording,
    "kinect": KinectRecording,
}


def open_recording(path, *, depth_scale=None, intrinsics=None, fps=None, **options) -> Recording:
    """Detect the layout of ``path`` and open it lazily (see ``capture.open``).

    options: those of ROS bags and MCAP files only (``capture.readers.rosbag.OPTION_NAMES``: depth_topic,
    color_topic, info_topic, start, end, every); None values are ignored.
    """
    kind = detect(path)
    options = {k: v for k, v in options.items() if v is not None}
    if kind == "rosbag":
        from capture.readers.rosbag import RosbagRecording

        return RosbagRecording(path, depth_scale=depth_scale, intrinsics=intrinsics, fps=fps, **options)
    if options:
        raise CaptureError(
            f"{path}: the option(s) {', '.join(sorted(options))} apply to ROS bags and MCAP "
            f"files only, not to a {kind} recording"
        )
    if kind == "av2":
        try:
            import pyarrow  # noqa: F401
        except ImportError:
            raise CaptureError(f"{path}: an Argoverse 2 log needs pyarrow (pip install 'taichi-flow[av2]')") from None
        try:
            from capture.readers.argoverse import AV2Recording
        except ImportError as e:
            raise CaptureError(
                f"{path}: an Argoverse 2 log needs capture.readers.argoverse, which could not be imported ({e})"
            ) from None
        path = os.fspath(path)
        if not _is_av2_log(path):
            path = _single_av2_log(path, [e for e in os.listdir(path) if not e.startswith(".")])
        return AV2Recording(path)
    return READERS[kind](path, depth_scale=depth_scale, intrinsics=intrinsics, fps=fps)


# ---- what a recording was read as (``taichi-flow info``) ---------------------------------------


def recording_table(rec) -> list:
    """Rows (what, value, source) describing how ``rec`` is read: frames, image size, intrinsics,
    depth scale, the depth range a plain fit uses, fps, duration, poses, ground truth. ``source``
    says where a value came from: a file found beside the frames, an option, the data, or
    "assumed" (a default nobody stated)."""
    from capture.preprocess import Preprocessing, describe_depth_range

    rows = [("layout", rec.kind, ""), ("frames", str(len(rec)), "")]
    K = rec.intrinsics
    if rec.is_rgbd:
        rows.append(
            ("image size", "-" if K is None else f"{K.width} x {K.height} (width x height)", "the depth images")
        )
        ksrc = getattr(rec, "intrinsics_source", None) or (
            f"CameraInfo {rec.info_topic}" if getattr(rec, "info_topic", None) else "the recording's metadata"
        )
        rows.append(
            (
                "intrinsics",
                "none" if K is None else f"fx {K.fx:g}, fy {K.fy:g}, cx {K.cx:g}, cy {K.cy:g}",
                "missing" if K is None else ksrc,
            )
        )
        rows.append(
            (
                "depth scale",
                f"{rec.depth_scale:g} units per metre",
                getattr(rec, "depth_scale_source", None) or "the recording's metadata or reader",
            )
        )
        pre = Preprocessing(rec.path, True)
        n = len(rec)
        sample = np.unique(np.linspace(0, n - 1, min(5, n)).round().astype(int)) if n else []
        pre.choose_depth_range([rec[int(k)].depth for k in sample])
        d = pre.depth_range_data or {}
        rows.append(
            (
                "depth range",
                f"{pre.depth_range[0]:.2f}-{pre.depth_range[1]:.2f} m",
                describe_depth_range(pre.to_dict()).split(" (", 1)[-1].rstrip(")"),
            )
        )
        if "valid_m" in d:
            rows.append(
                ("valid depth", f"{d['valid_m'][0]:.3f}-{d['valid_m'][1]:.3f} m", f"{d['frames']} sampled frame(s)")
            )
    else:
        rows.append(("depth range", "off", "point clouds: only depth_range= (--depth-range) sets one"))
    rows.append(("fps", f"{rec.fps:g}", getattr(rec, "fps_source", None) or "the recording's timestamps"))
    rows.append(("duration", f"{float(rec.times[-1]) if len(rec) else 0.0:.3f} s", ""))
    rows.append(("poses", "yes" if rec.poses is not None else "no", ""))
    rows.append(("ground truth", "yes" if getattr(rec, "has_gt", False) else "no", ""))
    return rows


def format_table(rows) -> str:
    """``recording_table``'s rows as aligned text, one row a line."""
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    return "\n".join(f"  {a:<{w0}}  {b:<{w1}}  {c}".rstrip() for a, b, c in rows)
