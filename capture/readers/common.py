"""What several readers of ``capture.readers`` share: frame files in natural order, 16-bit depth
and colour images, the depth scale, the intrinsics and fps found beside a folder's frames, and the
base of the video containers (RealSense ``.bag``, Azure Kinect ``.mkv``).

Opening validates cheaply (file counts, the first frame's type and size); each frame is
validated again when it is read, so a corrupt file found late still raises a ``FrameError``
that names it.
"""

from __future__ import annotations

import glob
import os
import re

import numpy as np

from capture.errors import CaptureError, FrameError, IntrinsicsError
from capture.intrinsics import describe_intrinsics_value, read_intrinsics_file, resolve_intrinsics
from capture.recording import Frame, Recording, read_meta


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


def resolve_depth_scale(value, default, what) -> float:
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


def K_source(path, override):
    return os.fspath(override) if isinstance(override, (str, os.PathLike)) else path


def fps_source(path, fps) -> str:
    if fps is not None:
        return "option"
    if os.path.isfile(os.path.join(path, "timestamps.txt")):
        return "timestamps.txt"
    return "meta.json" if "fps" in read_meta(path) else "assumed"


def folder_intrinsics(folder, override, H, W, *, required, default=None):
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


# ---- video containers (RealSense .bag, Azure Kinect .mkv) -------------------------------------


class VideoRecording(Recording):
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
