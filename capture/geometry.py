"""Camera geometry, written once: back-projection, projection, depth masks, rigid transforms.

Camera frame: OpenCV axes (x right, y down, z forward), metres. Pixel (row v, col u) has its
centre at integer coordinates (the convention of OpenCV and Open3D), so a pixel's ray is
``K^-1 [u, v, 1]``.
"""

from __future__ import annotations

import numpy as np

from capture.errors import CaptureError


def valid_depth_mask(depth_m: np.ndarray, mask: np.ndarray | None = None, depth_range=None) -> np.ndarray:
    """(H, W) bool: depth finite and > 0 (0 means no return), inside [near, far] metres when
    ``depth_range`` is given, and ``mask`` where given."""
    depth_m = np.asarray(depth_m)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(depth_m) & (depth_m > 0)
        if depth_range is not None:
            near, far = depth_range
            valid &= (depth_m >= near) & (depth_m <= far)
    if mask is not None:
        valid &= mask
    return valid


# ---- rigid transforms ----------------------------------------------------------------------
# T is a (4, 4) rigid transform (e.g. camera-to-world); None means the identity and returns the
# input unchanged. Points and vectors are (N, 3); results are float64.


def rigid_transform(T, p) -> np.ndarray:
    """Points through T: R p + t."""
    if T is None:
        return p
    T = np.asarray(T, np.float64)
    return np.asarray(p, np.float64) @ T[:3, :3].T + T[:3, 3]


def rotate(T, v) -> np.ndarray:
    """Vectors (displacements) through T's rotation: R v."""
    return v if T is None else np.asarray(v, np.float64) @ np.asarray(T, np.float64)[:3, :3].T


def inverse_transform(T, p) -> np.ndarray:
    """Points through T's inverse: R^T (p - t)."""
    if T is None:
        return p
    T = np.asarray(T, np.float64)
    return (np.asarray(p, np.float64) - T[:3, 3]) @ T[:3, :3]


def inverse_rotate(T, v) -> np.ndarray:
    """Vectors through the inverse rotation: R^T v."""
    return v if T is None else np.asarray(v, np.float64) @ np.asarray(T, np.float64)[:3, :3]


def check_depth_K(depth_m, K):
    """Validate an (H, W) depth image in metres and a pinhole K -> (depth float32, K float64)."""
    depth = np.asarray(depth_m)
    if depth.ndim != 2:
        raise CaptureError(f"depth must be an (H, W) image in metres, got shape {depth.shape}")
    Km = np.asarray(K, np.float64)
    if Km.shape != (3, 3) or not np.all(np.isfinite(Km)) or Km[0, 0] <= 0 or Km[1, 1] <= 0:
        raise CaptureError(f"K must be a finite (3, 3) pinhole matrix with positive focal lengths, got {Km.shape}")
    return depth.astype(np.float32, copy=False), Km


def backproject_depth(depth_m, K, mask=None):
    """Valid pixels of a depth image -> 3-D points and their pixels.

    depth_m: (H, W) float metres along z (0 = no return); K: (3, 3) pinhole matrix;
    mask: optional (H, W) bool, False drops a pixel.
    Returns ``points`` (N, 3) float32 metres in the camera frame and ``pixels`` (N, 2) int32
    (row, col), in row-major pixel order. The arithmetic is float64 then rounded once to
    float32, so the same pixel always gives the bit-identical point.
    """
    depth_m = np.asarray(depth_m)
    if depth_m.ndim != 2:
        raise CaptureError(f"backproject_depth: depth must be (H, W), got shape {depth_m.shape}")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CaptureError(f"backproject_depth: K must be a finite (3, 3) pinhole matrix, got {K.tolist()}")
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != depth_m.shape:
            raise CaptureError(f"backproject_depth: mask shape {mask.shape} differs from depth {depth_m.shape}")
    rows, cols = np.nonzero(valid_depth_mask(depth_m, mask))
    z = depth_m[rows, cols].astype(np.float64)
    points = pixels_to_points(rows, cols, z, K)
    pixels = np.stack([rows, cols], axis=1).astype(np.int32)
    return points, pixels


def pixels_to_points(rows, cols, z, K) -> np.ndarray:
    """(N,) rows, cols, depths (metres) -> (N, 3) float32 camera points; general pinhole K (skew allowed)."""
    K = np.asarray(K, dtype=np.float64)
    fx, s, cx = K[0]
    fy, cy = K[1, 1], K[1, 2]
    z = np.asarray(z, dtype=np.float64)
    yn = (np.asarray(rows, dtype=np.float64) - cy) / fy
    xn = (np.asarray(cols, dtype=np.float64) - cx - s * yn) / fx
    return np.stack([xn * z, yn * z, z], axis=1).astype(np.float32)


def project_points(points, K):
    """(N, 3) camera points (metres) -> (N, 2) float64 (row, col) sub-pixel coordinates.

    Points with z <= 0 project to NaN (they are behind the camera).
    """
    p = np.asarray(points, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (K[0, 0] * p[:, 0] + K[0, 1] * p[:, 1]) / z + K[0, 2]
        v = K[1, 1] * p[:, 1] / z + K[1, 2]
    bad = ~(z > 0)
    u[bad] = np.nan
    v[bad] = np.nan
    return np.stack([v, u], axis=1)
