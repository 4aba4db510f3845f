"""Scoring helpers for tests, from the synthetic renderer's exact ground truth, and the files of
a rendered recording read back independently of capture (cv2, NumPy, its JSON)."""

import json
import os

import numpy as np


def dynamic_epe(field, units, seq, rec_path):
    """Mean EPE (m) of one forward step at the fitted points, on points moving >= 2 mm/frame
    (GT flow read at each point's source pixel: the renderer's exact ground truth)."""
    from taichi_flow.units import time_feature

    errs = []
    T = len(seq)
    for i in range(T - 1):
        g = np.load(os.path.join(rec_path, "gt", f"flow_{i:06d}.npy"))[seq.pixels[i][:, 0], seq.pixels[i][:, 1]]
        pred = field.evaluate(units.to_model(seq.points[i]), time_feature(i, T), +1.0) / units.scale
        ok = np.isfinite(g).all(1) & (np.linalg.norm(g, axis=1) >= 0.002)
        errs.append(np.linalg.norm(pred[ok] - g[ok], axis=1))
    return float(np.concatenate(errs).mean())


def intrinsics_K(path):
    """The recording's camera_intrinsic.json as a 3x3 K."""
    js = json.load(open(os.path.join(path, "camera_intrinsic.json")))
    return np.array(js["intrinsic_matrix"], float).reshape(3, 3).T  # stored column-major


def depth_m(path, i):
    """Frame i's depth PNG (uint16 mm) in metres, float64."""
    import cv2

    d = cv2.imread(os.path.join(path, "depth", f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
    assert d.dtype == np.uint16
    return d.astype(np.float64) / 1000.0


def backproject(z, K):
    """Local pinhole back-projection of the pixels with depth -> points (N, 3) m, rows (N,), cols (N,)."""
    r, c = np.nonzero(z > 0)
    zz = z[r, c]
    pts = np.stack([(c - K[0, 2]) * zz / K[0, 0], (r - K[1, 2]) * zz / K[1, 1], zz], 1)
    return pts, r, c


def gt_array(path, kind, i):
    """gt/KIND_%06d.npy of frame i (flow, label, sensor)."""
    return np.load(os.path.join(path, "gt", f"{kind}_{i:06d}.npy"))
