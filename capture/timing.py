"""Pairing two streams of timestamps (colour with depth), as TUM's associate.py does."""

from __future__ import annotations

import numpy as np

TUM_MAX_DT = 0.02  # seconds: TUM's associate.py default for pairing colour with depth


def associate(t_a: np.ndarray, t_b: np.ndarray, max_dt: float = TUM_MAX_DT):
    """Pair timestamps like TUM's associate.py: closest pairs first, each used once, |dt| <= max_dt.

    t_a, t_b: sorted (n,), (m,) seconds. Returns (k, 2) int64 index pairs sorted by t_a.
    """
    cand = []
    for i, t in enumerate(t_a):
        lo = np.searchsorted(t_b, t - max_dt, side="left")
        hi = np.searchsorted(t_b, t + max_dt, side="right")
        for j in range(lo, hi):
            dt = abs(t_b[j] - t)
            if dt <= max_dt:
                cand.append((dt, i, j))
    cand.sort()
    used_a, used_b, pairs = set(), set(), []
    for _, i, j in cand:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    pairs.sort()
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)
