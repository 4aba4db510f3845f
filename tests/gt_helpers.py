"""Scoring helpers for tests, from the synthetic renderer's exact ground truth."""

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
