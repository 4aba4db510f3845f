"""Pinhole camera intrinsics: ``Intrinsics`` and Open3D's PinholeCameraIntrinsic JSON.

The JSON has ``width``, ``height`` (pixels) and ``intrinsic_matrix``: the 3x3 K as nine numbers
in COLUMN-MAJOR order (Open3D writes Eigen matrices that way), i.e.
``[fx, 0, 0, s, fy, 0, cx, cy, 1]``. K maps camera coordinates (OpenCV axes: x right, y down,
z forward, metres) to pixels: ``u = fx x/z + s y/z + cx`` (u = column), ``v = fy y/z + cy``
(v = row).

Other files read as intrinsics (``read_intrinsics_file``, and beside the frames by
``capture.readers.common``): a 3x3 or 4x4 matrix as text (``intrinsics.txt``, ``K.txt``: nine or sixteen
numbers, row-major, whitespace or commas; of a 4x4 the top-left 3x3 is K, as DeepDeform and many
RGB-D datasets write it), a ROS camera calibration YAML (``camera_info.yaml``: ``image_width``,
``image_height``, ``camera_matrix: {rows, cols, data}`` row-major; a CameraInfo message dump with
``width``, ``height`` and ``K``/``k`` is read too), and the four numbers ``fx,fy,cx,cy`` as a string.
A text matrix carries no image size: it comes from the frames.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

import numpy as np

from capture.errors import IntrinsicsError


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
        return (
            isinstance(other, Intrinsics)
            and self.width == other.width
            and self.height == other.height
            and np.array_equal(self.K, other.K)
        )

    def __hash__(self):
        return hash((self.width, self.height, self.K.tobytes()))

    def __repr__(self):
        return f"Intrinsics({self.width}x{self.height}, fx={self.fx:g}, fy={self.fy:g}, cx={self.cx:g}, cy={self.cy:g})"

    # ---- conversions ---------------------------------------------------------------------
    def to_dict(self) -> dict:
        """Open3D PinholeCameraIntrinsic dict (``intrinsic_matrix`` column-major)."""
        return {
            "width": self.width,
            "height": self.height,
            "intrinsic_matrix": [float(v) for v in self.K.T.reshape(-1)],
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    def save(self, path) -> None:
        """Write the Open3D JSON atomically."""
        from capture.files import atomic_write_text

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
                f"{width}x{height} (width x height)"
            )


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
            f"if it came from a JSON, note that Open3D's intrinsic_matrix is column-major: {K.tolist()}"
        )
    if size is not None:
        w, h = float(size[0]), float(size[1])
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        if not (_MIN_FOCAL * w <= fx <= _MAX_FOCAL * w and _MIN_FOCAL * h <= fy <= _MAX_FOCAL * h):
            raise IntrinsicsError(
                f"{what}: focal lengths fx={fx:g}, fy={fy:g} pixels are implausible for a "
                f"{w:g}x{h:g} image (field of view outside 0.5-179 degrees); are they in pixels?"
            )
        if not (-w <= cx <= 2 * w and -h <= cy <= 2 * h):
            raise IntrinsicsError(
                f"{what}: principal point cx={cx:g}, cy={cy:g} lies far outside the {w:g}x{h:g} image"
            )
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
        raise IntrinsicsError(
            f"{path}: intrinsics JSON is missing key(s) {', '.join(missing)} "
            f"(Open3D PinholeCameraIntrinsic format: width, height, intrinsic_matrix)"
        )
    m = d["intrinsic_matrix"]
    if (
        not isinstance(m, list)
        or len(m) != 9
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in m)
    ):
        raise IntrinsicsError(f"{path}: intrinsic_matrix must be a list of 9 numbers (column-major 3x3)")
    if not _is_pos_int(d["width"]) or not _is_pos_int(d["height"]):
        raise IntrinsicsError(
            f"{path}: width and height must be positive integers, got {d['width']!r} x {d['height']!r}"
        )
    # Column-major: the nine numbers are K's columns one after another.
    K = np.array(m, dtype=np.float64).reshape(3, 3).T
    return Intrinsics(validate_K(K, path, (d["width"], d["height"])), int(d["width"]), int(d["height"]))


def parse_fx_fy_cx_cy(text) -> np.ndarray | None:
    """``"fx,fy,cx,cy"`` (pixels) -> (3, 3) K, or None when ``text`` is not four numbers."""
    parts = [t for t in str(text).replace(",", " ").split() if t]
    if len(parts) != 4 or "," not in str(text):
        return None
    try:
        fx, fy, cx, cy = (float(t) for t in parts)
    except ValueError:
        return None
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _read_text(path: str) -> str:
    """The text of an intrinsics file; IntrinsicsError naming it when it is missing or unreadable."""
    try:
        with open(path) as f:
            return f.read()
    except FileNotFoundError:
        raise IntrinsicsError(f"{path}: intrinsics file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise IntrinsicsError(f"{path}: not a readable text file ({e})") from None


def read_matrix_text(path) -> np.ndarray:
    """A 3x3 or 4x4 matrix as text (row-major; whitespace or commas; ``#`` comments) -> (3, 3) K:
    the matrix itself, or the top-left 3x3 of a 4x4. IntrinsicsError naming the file otherwise."""
    path = os.fspath(path)
    text = _read_text(path)
    rows = [ln.split("#", 1)[0].replace(",", " ").split() for ln in text.splitlines()]
    rows = [r for r in rows if r]
    try:
        vals = np.array([float(v) for r in rows for v in r], dtype=np.float64)
    except ValueError:
        raise IntrinsicsError(f"{path}: expected a 3x3 or 4x4 matrix of numbers as text") from None
    if len(vals) not in (9, 16) or len({len(r) for r in rows}) != 1:
        raise IntrinsicsError(
            f"{path}: expected a 3x3 or 4x4 matrix of numbers as text (rows of 3 or 4), "
            f"got {len(vals)} number(s) in {len(rows)} row(s)"
        )
    n = 3 if len(vals) == 9 else 4
    M = vals.reshape(n, n)
    if n == 4 and not (np.allclose(M[3], [0, 0, 0, 1]) and np.allclose(M[:3, 3], 0)):
        raise IntrinsicsError(
            f"{path}: a 4x4 intrinsic matrix must be [[K, 0], [0, 1]] (K top-left, last row and "
            f"column 0 0 0 1), got {M.tolist()}"
        )
    return validate_K(M[:3, :3], path)


def _yaml_load(path: str):
    """The YAML file as Python objects: PyYAML when installed, else a reader of the flat
    ``key: value`` / ``key: {rows: 3, cols: 3, data: [...]}`` / block-mapping subset that
    camera calibration files use."""
    text = _read_text(path)
    try:
        import yaml
    except ImportError:
        yaml = None
    if yaml is not None:
        try:
            return yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise IntrinsicsError(f"{path}: not a readable YAML file ({str(e).splitlines()[0]})") from None
    return _mini_yaml(text, path)


def _mini_yaml(text: str, path: str) -> dict:
    """A small YAML subset: nested block mappings by indentation, flow lists ``[1, 2]`` (over
    several lines too), flow mappings ``{a: 1}`` of scalars, numbers and strings."""

    def scalar(v):
        v = v.strip().strip("'\"")
        for conv in (int, float):
            try:
                return conv(v)
            except ValueError:
                pass
        return v

    def flow(v):
        v = v.strip()
        if v.startswith("[") and v.endswith("]"):
            return [flow(x) for x in _split_top(v[1:-1])]
        if v.startswith("{") and v.endswith("}"):
            out = {}
            for item in _split_top(v[1:-1]):
                k, _, x = item.partition(":")
                out[k.strip()] = flow(x)
            return out
        return scalar(v)

    lines = [ln.split(" #", 1)[0].rstrip() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln.strip() and not ln.lstrip().startswith(("#", "%", "---"))]
    # join flow collections spread over several lines
    joined, buf = [], ""
    for ln in lines:
        buf = f"{buf} {ln.strip()}" if buf else ln
        if buf.count("[") == buf.count("]") and buf.count("{") == buf.count("}"):
            joined.append(buf)
            buf = ""
    root: dict = {}
    stack = [(-1, root)]
    for ln in joined:
        ind = len(ln) - len(ln.lstrip())
        key, sep, val = ln.strip().partition(":")
        if not sep:
            raise IntrinsicsError(f"{path}: cannot read the line {ln.strip()!r} (install PyYAML for full YAML)")
        while stack[-1][0] >= ind:
            stack.pop()
        parent = stack[-1][1]
        if val.strip():
            parent[key.strip()] = flow(val)
        else:
            parent[key.strip()] = {}
            stack.append((ind, parent[key.strip()]))
    return root


def _split_top(s: str) -> list:
    """Split on commas not inside brackets."""
    out, depth, cur = [], 0, ""
    for ch in s:
        if ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        if ch == "," and depth == 0:
            out.append(cur)
            cur = ""
        else:
            cur += ch
    if cur.strip():
        out.append(cur)
    return out


def load_camera_info_yaml(path) -> Intrinsics:
    """A ROS camera calibration YAML (camera_calibration's ``camera_info.yaml``: image_width,
    image_height, camera_matrix {rows, cols, data} row-major) or a dumped CameraInfo message
    (width, height, K or k: nine numbers row-major) -> Intrinsics."""
    path = os.fspath(path)
    d = _yaml_load(path)
    if not isinstance(d, dict):
        raise IntrinsicsError(f"{path}: expected a YAML mapping with image_width, image_height and camera_matrix")
    w = d.get("image_width", d.get("width"))
    h = d.get("image_height", d.get("height"))
    m = d.get("camera_matrix")
    if isinstance(m, dict):
        data = m.get("data")
        if m.get("rows", 3) != 3 or m.get("cols", 3) != 3:
            raise IntrinsicsError(
                f"{path}: camera_matrix must have rows: 3 and cols: 3, got {m.get('rows')} x {m.get('cols')}"
            )
    else:
        data = m if m is not None else d.get("K", d.get("k"))
    if data is None or w is None or h is None:
        missing = [k for k, v in (("image_width", w), ("image_height", h), ("camera_matrix", data)) if v is None]
        raise IntrinsicsError(
            f"{path}: camera calibration YAML is missing {', '.join(missing)} (ROS camera_info "
            f"format: image_width, image_height, camera_matrix: {{rows: 3, cols: 3, data: [...]}})"
        )
    if (
        not isinstance(data, list)
        or len(data) != 9
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in data)
    ):
        raise IntrinsicsError(f"{path}: camera_matrix data must be a list of 9 numbers (row-major 3x3)")
    if not _is_pos_int(w) or not _is_pos_int(h):
        raise IntrinsicsError(f"{path}: image_width and image_height must be positive integers, got {w!r} x {h!r}")
    K = np.array(data, dtype=np.float64).reshape(3, 3)  # ROS: row-major
    return Intrinsics(validate_K(K, path, (w, h)), int(w), int(h))


def read_intrinsics_file(path, height: int, width: int) -> Intrinsics:
    """Any intrinsics file by its name: ``.json`` (Open3D), ``.yaml``/``.yml`` (ROS camera
    calibration), else a 3x3/4x4 text matrix, whose image size is (height, width) of the frames."""
    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext == ".json":
        return load_intrinsics(path)
    if ext in (".yaml", ".yml"):
        return load_camera_info_yaml(path)
    K = read_matrix_text(path)
    return Intrinsics(validate_K(K, path, (width, height)), width, height)


def resolve_intrinsics(value, height: int, width: int, what) -> Intrinsics:
    """An ``intrinsics=`` override: an Intrinsics, a file path (an Open3D JSON, a 3x3/4x4 text
    matrix, a ROS camera_info YAML), the string ``"fx,fy,cx,cy"``, or a (3, 3) K (size from the frames)."""
    if isinstance(value, Intrinsics):
        return value
    if isinstance(value, (str, os.PathLike)):
        if isinstance(value, str) and not os.path.exists(value):
            K = parse_fx_fy_cx_cy(value)
            if K is not None:
                return Intrinsics(validate_K(K, f"{what} {value!r}", (width, height)), width, height)
            raise IntrinsicsError(
                f"{value}: intrinsics file not found (expected an Open3D JSON, a 3x3 or 4x4 "
                f"text matrix, a ROS camera_info YAML, or fx,fy,cx,cy)"
            )
        return read_intrinsics_file(value, height, width)
    return Intrinsics(validate_K(value, what, (width, height)), width, height)


def describe_intrinsics_value(value) -> str:
    """What an ``intrinsics=`` override was, for messages and ``taichi-flow info``."""
    if isinstance(value, (str, os.PathLike)):
        v = os.fspath(value)
        return v if os.path.exists(v) else f"fx,fy,cx,cy {v}"
    if isinstance(value, Intrinsics):
        return "an Intrinsics object"
    return "a K matrix"


TUM_DEFAULT = Intrinsics(np.array([[525.0, 0.0, 319.5], [0.0, 525.0, 239.5], [0.0, 0.0, 1.0]]), 640, 480)
"""The TUM RGB-D benchmark's default (ROS) intrinsics: fx = fy = 525, cx 319.5, cy 239.5, 640x480."""
