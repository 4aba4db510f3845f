"""The rigid guide's faster paths against the plain ones: the displacement histogram's peaks against
a greedy search over brute-force neighbourhood votes, and the box queries (``_near``,
``_Near.box``, ``_bounds``) against masks over all the points."""

import numpy as np
import pytest

from taichi_flow.fitting.guides import rigid as rg
from tests.test_rigid_guide import _options


def _peaks_by_brute_force(d, o):
    """The histogram's modes the long way: every bin's votes over its 3x3x3 neighbourhood by
    comparing all occupied bins, then the strongest bins (ties: lexicographic order) none within
    3 bins of one taken before."""
    k = np.floor(d / (o.hist_bin or o.corr)).astype(np.int64)
    u, inv, cnt = np.unique(k, axis=0, return_inverse=True, return_counts=True)
    votes = (np.abs(u[:, None, :] - u[None, :, :]).max(2) <= 1) @ cnt
    out, taken = [], []
    for i in np.argsort(-votes, kind="stable"):
        if any(np.abs(u[i] - t).max() <= 3 for t in taken):
            continue
        taken.append(u[i])
        out.append(d[inv.ravel() == i].mean(0))
        if len(out) == o.hist_peaks:
            break
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_histogram_peaks_are_the_greedy_search(seed):
    rng = np.random.default_rng(seed)
    P = rng.uniform(-0.3, 0.3, (20, 3))
    Q = np.concatenate([P + [0.4, 0.1, 0.0], P[:15] + [-0.2, 0.3, 0.05], rng.uniform(-1, 1, (100, 3))])
    o = _options(hist_peaks=4, max_motion=0.9, hist_points=20, hist_targets=200)
    got = rg.histogram_starts(P, Q, o, np.random.default_rng(7))
    d = (Q[None, :, :] - P[:, None, :]).reshape(-1, 3)
    want = _peaks_by_brute_force(d[np.einsum("ij,ij->i", d, d) <= o.max_motion**2], o)
    assert len(got) == len(want) == 4
    for a, b in zip(got, want):
        np.testing.assert_array_equal(a, b)
    assert min(np.abs(g - [0.4, 0.1, 0.0]).max() for g in got) < 2 * o.corr  # a bin beside the true one


def test_box_votes_at_the_box_edges():
    """Occupied bins on every face of the bounding box (the dense reads of each bin's neighbours
    must not wrap into the next row)."""
    k = np.array([[0, 0, 0], [0, 0, 5], [0, 5, 0], [5, 0, 0], [5, 5, 5], [0, 5, 5], [1, 0, 5], [5, 1, 0]])
    k = np.concatenate([k, k[:3], [[4, 4, 4]]])
    u, cnt = np.unique(k, axis=0, return_counts=True)
    want = (np.abs(u[:, None, :] - u[None, :, :]).max(2) <= 1) @ cnt
    lin, occ, ku, votes = rg._box_votes(k)
    np.testing.assert_array_equal(ku, u)
    np.testing.assert_array_equal(votes, want)


@pytest.mark.parametrize("max_motion", [1.5, 1e-9])  # slabs of max_motion; at most SLABS of them
def test_near_and_box_are_the_masks(max_motion):
    rng = np.random.default_rng(5)
    dst = np.round(rng.uniform(-5, 5, (4000, 3)), 1)  # ties on the bounds and on the slab edges
    o = _options(max_motion=max_motion)
    pair = rg._PairRegistration(
        dst[:10], dst, np.zeros(len(dst), int), None, o, 0, 1, np.random.default_rng(0), (), None
    )
    assert len(pair.starts) - 1 <= rg.SLABS + 1
    boxes = [
        ([-1.0, -2.0, -0.5], [1.0, 0.5, 3.0]),
        ([-6, -6, -6], [6, 6, 6]),
        ([-5.0, -5, -5], [-3.5, 5, 5]),
        ([4.9, -5, -5], [5.0, 5, 5]),
        ([6, 6, 6], [7, 7, 7]),
        ([-9, -1, -1], [-7, 1, 1]),
    ]
    for lo, hi in boxes:
        lo, hi = np.array(lo, float), np.array(hi, float)
        want = np.flatnonzero(np.all((dst >= lo) & (dst <= hi), axis=1))
        got = pair._near(lo, hi)
        np.testing.assert_array_equal(got, want)
        Q = dst[got]
        near = rg._Near(Q, np.argsort(Q[:, 0], kind="stable"))
        for lo2, hi2 in ((lo + 0.3, hi - 0.3), (lo - 1, lo + 1.5), (hi, hi + 2)):
            m = np.flatnonzero(np.all((Q >= lo2) & (Q <= hi2), axis=1))
            np.testing.assert_array_equal(near.box(lo2, hi2), m)
            np.testing.assert_array_equal(np.sort(near.box(lo2, hi2, ordered=False)), m)


def test_bounds_are_min_and_max():
    p = np.random.default_rng(2).normal(size=(57, 3))
    lo, hi = rg._bounds(p)
    np.testing.assert_array_equal(lo, p.min(0))
    np.testing.assert_array_equal(hi, p.max(0))
    k = np.floor(p * 10).astype(np.int64)
    lo, hi = rg._bounds(k)
    assert lo.dtype == np.int64
    np.testing.assert_array_equal(hi, k.max(0))
