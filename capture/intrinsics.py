"""Pinhole camera intrinsics: ``Intrinsics`` and Open3D's PinholeCameraIntrinsic JSON.

The JSON has ``width``, ``height`` (pixels) and ``intrinsic_matrix``: the 3x3 K as nine numbers
in COLUMN-MAJOR order (Open3D writes Eigen matrices that way), i.e.
``[fx, 0, 0, s, fy, 0, cx, cy, 1]``. K maps camera coordinates (OpenCV axes: x right, y down,
z forward, metres) to pixels: ``u = fx x/z + s y/z + cx`` (u = column), ``v = fy y/z + cy``
(v = row).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass

import numpy as np

from .errors import IntrinsicsError


@dataclass(frozen=True)
class Intrinsics:
    K: np.ndarray  # (3, 3) float64 pinhole matrix, pixels
    width: int  # image width W, pixels (columns)
    height: int  # image height H, pixels (rows)

    def __post_init__(self):
        w, h = self.width, self.height
        if not _is_pos_int(w) or not _is_pos_int(h):
            raise IntrinsicsError(f"intrinsics: width and height must be positive integers, got {w!r} x {h!r}")
        K = validate_K(self.K, "intrinsics", (w, h))
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "width", int(w))
        object.__setattr__(self, "height", int(h))

    # ---- views ---------------------------------------------------------------------------
    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def image_size(self) -> tuple:
        """(H, W) pixels, the order of a NumPy image's shape."""
        return (self.height, self.width)

    def __eq__(self, other):
        return (isinstance(other, Intrinsics) and self.width == other.width and self.height == other.height
                and np.array_equal(self.K, other.K))

    def __hash__(self):
        return hash((self.width, self.height, self.K.tobytes()))

    def __repr__(self):
        return (f"Intrinsics({self.width}x{self.height}, fx={self.fx:g}, fy={self.fy:g}, "
                f"cx={self.cx:g}, cy={self.cy:g})")

    # ---- conversions ---------------------------------------------------------------------
    def to_dict(self) -> dict:
        """Open3D PinholeCameraIntrinsic dict (``intrinsic_matrix`` column-major)."""
        return {"width": self.width, "height": self.height,
                "intrinsic_matrix": [float(v) for v in self.K.T.reshape(-1)]}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    def save(self, path) -> None:
        """Write the Open3D JSON atomically."""
        from .files import atomic_write_text
        atomic_write_text(os.fspath(path), self.to_json() + "\n")

    def to_open3d(self):
        import open3d as o3d
        return o3d.camera.PinholeCameraIntrinsic(self.width, self.height, self.K)

    @classmethod
    def from_open3d(cls, pinhole, what="open3d intrinsics") -> "Intrinsics":
        K = np.asarray(pinhole.intrinsic_matrix, dtype=np.float64)
        return cls(validate_K(K, what), int(pinhole.width), int(pinhole.height))

    def check_size(self, height: int, width: int, image_path, source) -> None:
        """Raise IntrinsicsError when the image (H, W) differs from this camera's size."""
        if (height, width) != (self.height, self.width):
            raise IntrinsicsError(
                f"{source}: intrinsics are for {self.width}x{self.height} images but {image_path} is "
                f"{width}x{height} (width x height)")



def _is_pos_int(v) -> bool:
    if isinstance(v, bool):
        return False
    if isinstance(v, (int, np.integer)):
        return v > 0
    if isinstance(v, (float, np.floating)):
        return float(v).is_integer() and v > 0
    return False


# Plausible cameras: a field of view between 0.5 and 179 degrees across the image (fx between
# 0.0044 W and 115 W) and the principal point within one image size of the image.
_MIN_FOCAL, _MAX_FOCAL = 1.0 / (2.0 * np.tan(np.radians(179.0) / 2)), 1.0 / (2.0 * np.tan(np.radians(0.5) / 2))


def validate_K(K, what, size=None) -> np.ndarray:
    """K as a (3, 3) float64 array; IntrinsicsError naming ``what`` when it is not a pinhole K.

    size: (width, height) in pixels, when known: then the focal lengths must give a field of view
    between 0.5 and 179 degrees and the principal point must lie within one image size of the
    image (a K in other units, or a typo such as fx = 1e300, is named here rather than found later
    as points at absurd distances)."""
    try:
        K = np.array(K, dtype=np.float64)
    except (TypeError, ValueError):
        raise IntrinsicsError(f"{what}: the intrinsic matrix is not numeric") from None
    if K.shape != (3, 3):
        raise IntrinsicsError(f"{what}: the intrinsic matrix must be 3x3, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise IntrinsicsError(f"{what}: the intrinsic matrix has NaN or infinite entries")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise IntrinsicsError(f"{what}: focal lengths must be positive, got fx={K[0, 0]:g}, fy={K[1, 1]:g}")
    if not (K[1, 0] == 0 and K[2, 0] == 0 and K[2, 1] == 0 and K[2, 2] == 1):
        raise IntrinsicsError(
            f"{what}: not a pinhole matrix (expected a last row 0 0 1 and K[1,0] = 0); "
            f"if it came from a JSON, note that Open3D's intrinsic_matrix is column-major: {K.tolist()}")
    if size is not None:
        w, h = float(size[0]), float(size[1])
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        if not (_MIN_FOCAL * w <= fx <= _MAX_FOCAL * w and _MIN_FOCAL * h <= fy <= _MAX_FOCAL * h):
            raise IntrinsicsError(f"{what}: focal lengths fx={fx:g}, fy={fy:g} pixels are implausible for a "
                                  f"{w:g}x{h:g} image (field of view outside 0.5-179 degrees); are they in pixels?")
        if not (-w <= cx <= 2 * w and -h <= cy <= 2 * h):
            raise IntrinsicsError(f"{what}: principal point cx={cx:g}, cy={cy:g} lies far outside the "
                                  f"{w:g}x{h:g} image")
    K.setflags(write=False)
    return K


def load_intrinsics(path) -> Intrinsics:
    """Read an Open3D PinholeCameraIntrinsic JSON (``intrinsic_matrix`` column-major)."""
    path = os.fspath(path)
    try:
        with open(path) as f:
            d = json.load(f)
    except FileNotFoundError:
        raise IntrinsicsError(f"{path}: intrinsics file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise IntrinsicsError(f"{path}: not a readable JSON file ({e})") from None
    if not isinstance(d, dict):
        raise IntrinsicsError(f"{path}: expected a JSON object with width, height and intrinsic_matrix")
    missing = [k for k in ("width", "height", "intrinsic_matrix") if k not in d]
    if missing:
        raise IntrinsicsError(f"{path}: intrinsics JSON is missing key(s) {', '.join(missing)} "
                              f"(Open3D PinholeCameraIntrinsic format: width, height, intrinsic_matrix)")
    m = d["intrinsic_matrix"]
    if not isinstance(m, list) or len(m) != 9 or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in m):
        raise IntrinsicsError(f"{path}: intrinsic_matrix must be a list of 9 numbers (column-major 3x3)")
    if not _is_pos_int(d["width"]) or not _is_pos_int(d["height"]):
        raise IntrinsicsError(f"{path}: width and height must be positive integers, got "
                              f"{d['width']!r} x {d['height']!r}")
    # Column-major: the nine numbers are K's columns one after another.
    K = np.array(m, dtype=np.float64).reshape(3, 3).T
    return Intrinsics(validate_K(K, path, (d["width"], d["height"])), int(d["width"]), int(d["height"]))


def resolve_intrinsics(value, height: int, width: int, what) -> Intrinsics:
    """An ``intrinsics=`` override: an Intrinsics, a JSON path, or a (3, 3) K (size from the frames)."""
    if isinstance(value, Intrinsics):
        return value
    if isinstance(value, (str, os.PathLike)):
        return load_intrinsics(value)
    return Intrinsics(validate_K(value, what, (width, height)), width, height)


TUM_DEFAULT = Intrinsics(np.array([[525.0, 0.0, 319.5], [0.0, 525.0, 239.5], [0.0, 0.0, 1.0]]), 640, 480)
"""The TUM RGB-D benchmark's default (ROS) intrinsics: fx = fy = 525, cx 319.5, cy 239.5, 640x480."""
