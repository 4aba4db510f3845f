"""Back-projection of depth images to 3-D points that remember their source pixel.

Camera frame: OpenCV axes (x right, y down, z forward), metres. Pixel (row v, col u) has its
centre at integer coordinates (the convention of OpenCV and Open3D), so a pixel's ray is
``K^-1 [u, v, 1]``.
"""
from __future__ import annotations

import numpy as np

from .errors import CaptureError


def valid_depth_mask(depth_m: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """(H, W) bool: depth > 0 and finite (0 means no return), and ``mask`` where given."""
    valid = np.isfinite(depth_m) & (depth_m > 0)
    if mask is not None:
        valid &= mask
    return valid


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
