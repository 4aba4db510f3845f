"""The per-frame point cap, sampled on one 3-D lattice for the whole sequence (no Taichi).

Why not a random subset per frame: two independent random samples of the same static surface
are not the same points, and the Chamfer terms pull every point of one towards its nearest
point of the other, a different point a sample spacing away. The fit then learns flow on static
surfaces that grows as it goes on (docs/objective.md §12; the figures: docs/history.md §11).
A voxel down-sampling at one
voxel size for every frame (``capture.preprocess.voxel_downsample_indices``: the real point
nearest each voxel's centroid) samples a static surface at the same places in every frame, up
to depth noise; moving surfaces are sampled on the same lattice, so no direction is favoured
(a fixed PIXEL subset would be: it puts the next frame's samples on the same camera rays and
biases flow along them).
"""

from __future__ import annotations

import numpy as np


def lattice_cap_indices(points: list, max_points: int, seed: int = 0) -> tuple:
    """Indices per frame (list of (M_t,) int64, ascending) of at most ``max_points`` points,
    and the voxel size (m) used: the smallest voxel (within 2 %) whose down-sampling leaves
    every frame at most ``max_points`` points; a frame already under the cap is down-sampled
    all the same (one lattice for all). points: T arrays (N_t, 3) metres. A frame that the
    voxel search cannot bring under the cap (a degenerate cloud) falls back to a seeded random
    subset (``np.random.default_rng([seed, t])``)."""
    from capture.preprocess import voxel_downsample_indices

    pts = [np.asarray(p, dtype=np.float64) for p in points]
    if all(len(q) <= max_points for q in pts):
        return [np.arange(len(q)) for q in pts], 0.0
    big = pts[int(np.argmax([len(q) for q in pts]))]

    def count(v, clouds):
        return max(len(voxel_downsample_indices(q, v)) for q in clouds)

    # bracket on the largest frame, from a guess (a surface: count ~ area / v^2)
    ext = np.sort(np.ptp(big, axis=0))
    hi = max(float(np.sqrt(max(ext[1] * ext[2], 1e-12) / max_points)), 1e-6)
    lo = None
    for _ in range(60):
        if count(hi, [big]) <= max_points:
            break
        lo, hi = hi, hi * 1.5
    if lo is None:
        lo = hi / 1.5
        for _ in range(60):
            if count(lo, [big]) > max_points:
                break
            hi, lo = lo, lo / 1.5
    while hi / lo > 1.02:  # geometric bisection: hi feasible, lo not
        mid = float(np.sqrt(lo * hi))
        lo, hi = (lo, mid) if count(mid, [big]) <= max_points else (mid, hi)
    for _ in range(60):  # every frame under the cap (the largest frame set the size)
        if count(hi, pts) <= max_points:
            break
        hi *= 1.02
    out = []
    for t, q in enumerate(pts):
        idx = voxel_downsample_indices(q, hi)
        if len(idx) > max_points:
            idx = np.sort(np.random.default_rng([seed, t]).choice(idx, size=max_points, replace=False))
        out.append(idx.astype(np.int64))
    return out, float(hi)
