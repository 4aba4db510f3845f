"""The rigid guide's shortcuts give the same guide as the long way: the displacement histogram's
neighbourhood sums over a dense box and over the sorted occupied bins (``_box_votes``), and the
relay pass's reuse of the first pass's ICP runs and refinements (``hist_cache``) against running
them again."""

import numpy as np

from taichi_flow.fitting.guides import rigid as rg
from tests.test_rigid_guide import _coin_scene, _options


def _votes_by_brute_force(k):
    u, cnt = np.unique(k, axis=0, return_counts=True)
    cheb = np.abs(u[:, None, :] - u[None, :, :]).max(2) <= 1
    return u, cheb @ cnt


def test_box_votes_dense_and_sparse_agree(monkeypatch):
    rng = np.random.default_rng(3)
    k = np.concatenate([rng.integers(-6, 7, (400, 3)), rng.integers(20, 23, (200, 3))])
    u, votes = _votes_by_brute_force(k)
    out = []
    for dense in (rg.DENSE_BINS, 0):
        monkeypatch.setattr(rg, "DENSE_BINS", dense)
        lin, occ, ku, v = rg._box_votes(k)
        np.testing.assert_array_equal(ku, u)  # lexicographic order, as np.unique's
        np.testing.assert_array_equal(v, votes)
        # each row's bin is the occupied bin of its coordinates
        np.testing.assert_array_equal(ku[np.searchsorted(occ, lin)], k)
        out.append((ku, v))
    np.testing.assert_array_equal(out[0][0], out[1][0])


def test_histogram_starts_dense_and_sparse_agree(monkeypatch):
    rng = np.random.default_rng(1)
    P = rng.normal(size=(300, 3)) * 0.2
    Q = np.concatenate([P + [0.5, 0.1, 0.0], rng.normal(size=(500, 3))])
    o = _options(hist_bin=0.04)
    runs = []
    for dense in (rg.DENSE_BINS, 0):
        monkeypatch.setattr(rg, "DENSE_BINS", dense)
        runs.append(rg.histogram_starts(P, Q, o, np.random.default_rng(0)))
    assert len(runs[0]) == 3
    for a, b in zip(*runs):
        np.testing.assert_array_equal(a, b)
    assert np.linalg.norm(runs[0][0] - [0.5, 0.1, 0.0]) < 2 * 0.04 * np.sqrt(3)  # within its bin's neighbours


def test_relay_reuses_runs_with_the_same_guide(monkeypatch):
    """With the relay's reuse, fewer ICP runs and the same guesses, weights, keep factors and
    reports as with every run made again."""
    import open3d as o3d

    frames, _, _, _ = _coin_scene()
    o = _options(max_motion=0.6, keep=100.0)
    assert o.relay
    runs = []
    icp = o3d.pipelines.registration.registration_icp

    def counted(*a, **kw):
        runs.append(1)
        return icp(*a, **kw)

    monkeypatch.setattr(o3d.pipelines.registration, "registration_icp", counted)
    g = rg.rigid_guide(frames, o)
    reused = len(runs)
    runs.clear()
    monkeypatch.setattr(rg._PairRegistration, "_key", lambda self, *a: None)
    h = rg.rigid_guide(frames, o)
    assert len(runs) > reused  # the relay ran its runs again
    for name in ("forward", "backward", "wf", "wb", "kf", "kb"):
        a, b = getattr(g, name), getattr(h, name)
        assert len(a) == len(b) == len(frames)
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)
    assert g.clusters == h.clusters


def test_near_is_the_box_mask():
    """_PairRegistration._near: the other frame's points in a box, bounds included, in index
    order, as the mask over all of them gives."""
    rng = np.random.default_rng(5)
    dst = np.round(rng.uniform(-5, 5, (3000, 3)), 1)  # ties on the bounds
    pair = rg._PairRegistration(
        dst[:10], dst, np.zeros(len(dst), int), None, _options(), 0, 1, np.random.default_rng(0), (), None
    )
    for lo, hi in (([-1.0, -2.0, -0.5], [1.0, 0.5, 3.0]), ([4.9, -5, -5], [5.0, 5, 5]), ([6, 6, 6], [7, 7, 7])):
        lo, hi = np.array(lo), np.array(hi)
        want = np.flatnonzero(np.all((dst >= lo) & (dst <= hi), axis=1))
        np.testing.assert_array_equal(pair._near(lo, hi), want)


def _inconsistent_by_group(src, F, grp, dst, B, wB, tree_d, o):
    """_inconsistent's rule one group at a time (the reference)."""
    bad = []
    for g in np.unique(grp[grp >= 0]):
        idx = np.flatnonzero(grp == g)
        moved = src[idx] + F[idx]
        d, j = tree_d.query(moved, distance_upper_bound=o.corr)
        ok = np.isfinite(d)
        ok[ok] = wB[j[ok]] > 0
        if ok.sum() < max(o.min_points, o.min_cluster):
            continue
        err = np.linalg.norm(moved[ok] + B[j[ok]] - src[idx][ok], axis=1)
        if (err <= np.maximum(2 * o.corr, 0.5 * np.linalg.norm(F[idx][ok], axis=1))).mean() < o.min_fitness:
            bad.append(int(g))
    return bad


def test_inconsistent_all_groups_at_once_is_group_by_group():
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(9)
    src = rng.uniform(0, 4, (3000, 3))
    grp = rng.integers(-1, 40, len(src))
    shift = rng.normal(0, 0.3, (41, 3))
    F = shift[grp] + rng.normal(0, 0.02, src.shape)
    dst = src + F
    B = -F + np.where(rng.random((len(src), 1)) < 0.3, rng.normal(0, 0.5, src.shape), 0.0)
    B[grp % 7 == 0] += 0.8  # some groups the other direction does not undo
    wB = (rng.random(len(dst)) < 0.9).astype(np.float32)
    o = _options(corr=0.05)
    want = _inconsistent_by_group(src, F, grp, dst, B, wB, cKDTree(dst), o)
    got = rg._inconsistent(src, F, grp, dst, B, wB, cKDTree(dst), o)
    assert 0 < len(want) < 40
    assert got.tolist() == want
