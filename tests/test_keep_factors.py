"""The rigid guide's keep factors (taichi_flow/fitting/guides/rigid.py, ``keep_factors``): a small
object moving farther than its own size per frame gets ``keep`` on the fit's pull towards its
guesses and what it passes ``keep_near``; a slow, large or untrusted cluster keeps 1. Oracles:
hand-made groups of known motion and extent, a NumPy statement of the guide term with its
weights (value and central differences in float64), and a field regressed onto the guesses,
which holds a small fast cube's guess only with its keep factor."""

import numpy as np
import pytest

from taichi_flow.fitting.guides import rigid as rg


def _cube(n, side, centre, rng):
    return rng.uniform(-side / 2, side / 2, size=(n, 3)) + np.asarray(centre, float)


def _options(**kw):
    # keep_share 0.2: these scenes have a few hundred points, a camera frame thousands
    o = dict(eps=0.12, min_points=5, max_motion=1.0, corr=0.06, snap=0.01, keep=100.0, keep_near=10.0, keep_share=0.2)
    o.update(kw)
    return rg.GuideOptions(**o)


def _two_groups(rng, move_small, small_side=0.05):
    """A big slab (group 0, 0.6 wide, moving 0.02 along y) and a small cube (group 1) beside it
    moving ``move_small`` along x; a far static blob (group 2); a fragment of 10 points beside
    the cube (group 3); two unguessed points."""
    big = _cube(300, 0.6, [0, 0, 0], rng)
    small = _cube(30, small_side, [0.36, 0, 0], rng)
    far = _cube(40, 0.1, [3, 3, 0], rng)
    frag = _cube(10, 0.03, [0.36, 0.1, 0], rng)
    src = np.concatenate([big, small, far, frag, [[9, 9, 9], [0.4, 0.05, 0]]])
    grp = np.repeat([0, 1, 2, 3, -1], [300, 30, 40, 10, 2])
    F = np.zeros_like(src)
    F[grp == 0] = [0, 0.02, 0]
    F[grp == 1] = [move_small, 0, 0]
    W = (grp >= 0).astype(np.float32)
    report = [{"split": 0, "fitness": 0.95}] * 4
    return src, F, W, grp, report, [(F + [0.01, 0, 0], W.copy())]  # a neighbouring pair's guess, alike


def test_small_fast_cluster_is_kept_and_what_it_passes_held():
    """The cube moves 0.15 (> corr 0.06, > half its extent ~0.087): keep at its points,
    keep_near at the slab's points within 2 x 0.15 of it (a bigger trusted registration), 1 at
    the rest of the slab, the far blob, the fragment beside it (smaller than the cube: its guess
    is not trusted to hold the boundary) and the unguessed points."""
    rng = np.random.default_rng(0)
    src, F, W, grp, report, pri = _two_groups(rng, 0.15)
    k = rg.keep_factors(src, F, W, grp, report, _options(), pri)
    assert np.all(k[grp == 1] == 100.0)
    from scipy.spatial import cKDTree

    d = cKDTree(src[grp == 1]).query(src)[0]
    near = (d <= 2 * 0.15) & (grp == 0)
    assert near.any() and np.all(k[near] == 10.0)
    assert np.all(k[(grp == 0) & ~near] == 1.0) and np.all(k[grp == 2] == 1.0)
    assert np.all(d[grp == 3] < 0.3) and np.all(k[grp == 3] == 1.0)
    assert np.all(k[grp == -1] == 1.0)


@pytest.mark.parametrize(
    "case",
    ["slow", "large", "many", "untrusted", "dropped", "unconfirmed", "two-frames", "off"],
)
def test_clusters_that_the_data_holds_keep_one(case):
    """No factor above 1 for: a cube moving under corr; one moving less than half its extent (a
    0.4 cube moving 0.15); one with over keep_share of the points (30 of 382 at 0.05: its data
    outweigh the field's smoothness); a cluster scored under relay_trust; one whose guess the
    forward-backward check dropped (weight 0); one whose neighbouring pair guesses another motion
    (0.1 across) or none (two frames); and keep <= 1."""
    rng = np.random.default_rng(1)
    move, side, o = 0.15, 0.05, _options()
    if case == "slow":
        move = 0.05
    if case == "large":
        side = 0.4
    if case == "off":
        o = _options(keep=1.0)
    if case == "many":
        o = _options(keep_share=0.05)
    src, F, W, grp, report, pri = _two_groups(rng, move, side)
    if case == "untrusted":
        report = [report[0], {"split": 0, "fitness": 0.6}, *report[2:]]
    if case == "dropped":
        W[grp == 1] = 0
    if case == "unconfirmed":
        pri = [(F + [0, 0.1, 0], W.copy())]
    if case == "two-frames":
        pri = []
    k = rg.keep_factors(src, F, W, grp, report, o, pri)
    assert np.all(k == 1.0)


def test_rigid_guide_keeps_the_thrown_cube():
    """rigid_guide end to end: a 0.06 cube thrown 0.2 a frame past a big static slab over three
    frames gets keep in both directions of both pairs (its pairs confirm each other); over two
    frames (no neighbouring pair) it is not kept; with keep 0 the guide has no keep factors;
    options_for turns keep on for the tabletop preset only."""
    rng = np.random.default_rng(2)
    slab = _cube(600, 0.8, [0, 0, 0], rng)
    cube = _cube(60, 0.06, [0.6, 0, 0], rng)
    frames = [np.concatenate([slab, cube + [0.2 * t, 0, 0]]) for t in range(3)]
    ids = np.repeat([0, 1], [600, 60])
    g = rg.rigid_guide(frames, _options(max_motion=0.6))
    assert np.abs(g.forward[0][ids == 1] - [0.2, 0, 0]).max() < 0.01
    for t in (0, 1):
        assert np.all(g.kf[t][ids == 1] == 100.0) and np.all(g.kb[t + 1][ids == 1] == 100.0)
        assert np.all(g.kf[t][ids == 0] <= 10.0) and np.mean(g.kf[t][ids == 0] == 1.0) > 0.5
    assert np.all(g.kf[2] == 1.0) and np.all(g.kb[0] == 1.0)  # the directions that do not exist
    assert np.all(rg.rigid_guide(frames[:2], _options(max_motion=0.6)).kf[0] == 1.0)
    assert rg.rigid_guide(frames, _options(max_motion=0.6, keep=0.0)).kf is None
    f0, f1 = frames[:2]
    frames = [f0 * 35, f1 * 35]
    assert rg.options_for(frames, "tabletop", 35.0).keep == rg.KEEP["tabletop"] > 1
    assert rg.options_for(frames, "lidar", 1.0).keep == 0.0
    with pytest.raises(ValueError, match="keep"):
        _options(keep=-1.0)


def test_merge_keeps_the_factor_of_the_guess_taken():
    """merge_guides: a point's keep factor is that of the guide whose guess it takes (1 where
    that guide has none)."""
    from taichi_flow.fitting.loop import merge_guides

    n = 4
    z = lambda: [np.zeros((n, 3)), np.zeros((n, 3))]  # noqa: E731
    first = rg.Guide(
        forward=[np.ones((n, 3)), np.zeros((n, 3))],
        backward=z(),
        wf=[np.array([1.0, 1.0, 0.0, 0.0]), np.zeros(n)],
        wb=[np.zeros(n), np.zeros(n)],
        clusters=[],
        kf=[np.array([100.0, 10.0, 100.0, 1.0]), np.ones(n)],
        kb=[np.ones(n), np.ones(n)],
    )
    second = rg.Guide(
        forward=[np.full((n, 3), 2.0), np.zeros((n, 3))],
        backward=z(),
        wf=[np.array([0.9, 0.9, 0.9, 0.0]), np.zeros(n)],
        wb=[np.zeros(n), np.zeros(n)],
        clusters=[],
    )
    m = merge_guides(first, second, 0.5)
    assert list(m.forward[0][:, 0]) == [1.0, 1.0, 2.0, 1.0]
    assert list(m.kf[0]) == [100.0, 10.0, 1.0, 1.0]
    assert merge_guides(second, second, 0.5).kf is None


def _frames(seed=0):
    rng = np.random.default_rng(seed)
    return [rng.normal(0, 1.0, size=(40, 3)), rng.normal(0, 1.0, size=(35, 3))]


def test_guide_term_weights_are_confidence_times_keep(ti64):
    """The guide term with keep factors: w / N sum c k |F - G|^2 per first step against NumPy,
    gradient against central differences; priors.pull_weights is c k."""
    from taichi_flow.engine import kernels
    from taichi_flow.engine.objective import ObjectiveConfig
    from taichi_flow.engine.priors import PriorData, pull_weights

    P = _frames()
    rng = np.random.default_rng(3)
    g = lambda: [rng.normal(0, 0.4, size=p.shape) for p in P]  # noqa: E731
    c = lambda: [(rng.random(len(p)) < 0.7).astype(np.float32) for p in P]  # noqa: E731
    k = lambda: [np.where(rng.random(len(p)) < 0.3, 100.0, 1.0) for p in P]  # noqa: E731
    guide = rg.Guide(forward=g(), backward=g(), wf=c(), wb=c(), clusters=[], kf=k(), kb=k())
    pw = pull_weights(guide)
    for w, c_, k_ in zip(pw, guide.wf + guide.wb, guide.kf + guide.kb):
        assert np.array_equal(w, c_ * k_)
    pd = PriorData(P, ObjectiveConfig(guide_weight=0.7), guide)
    n0, n1 = len(P[0]), len(P[1])
    segs = [(0, 0, 1), (n0, 1, -1)]
    want = [(guide.forward[0], guide.wf[0] * guide.kf[0]), (guide.backward[1], guide.wb[1] * guide.kb[1])]
    F = np.concatenate([rng.normal(0, 0.3, size=(n0, 3)), rng.normal(0, 0.3, size=(n1, 3))])

    def total(Fa):
        return sum(
            0.7 * float((m * ((Fa[o : o + len(G)] - G) ** 2).sum(1)).sum()) / len(G)
            for (o, _, _), (G, m) in zip(segs, want)
        )

    G = kernels.ndarray(F.shape)
    vals = pd.run(pd.plan(segs), kernels.from_numpy(F), kernels.from_numpy(F), G)
    assert vals["guide"] == pytest.approx(total(F), rel=1e-10)
    grad, h = G.to_numpy(), 1e-6
    for r in rng.choice(len(F), 20, replace=False):
        for j in range(3):
            Fp, Fm = F.copy(), F.copy()
            Fp[r, j] += h
            Fm[r, j] -= h
            assert grad[r, j] == pytest.approx((total(Fp) - total(Fm)) / (2 * h), rel=1e-5, abs=1e-9)


def test_regression_holds_the_small_fast_guess_only_when_kept(ti64):
    """A grid field (with its smoothness prior) regressed onto the guesses of a big slab
    (still) and a small cube beside it (moving 1.0, twice its size): without keep factors the
    prior lays the cube's few points back towards the slab's zero; with keep 100 on the cube
    and 10 on the slab's points beside it the cube keeps its guess (the oracle: the guess
    itself) and the slab stays near zero."""
    from taichi_flow.engine.fields.grid import GridField
    from taichi_flow.engine.warm_start import regress_on_guide
    from taichi_flow.units import time_feature

    rng = np.random.default_rng(4)
    slab = rng.uniform([-3, -3, 0], [3, 3, 0.2], size=(1500, 3))
    cube = rng.uniform([3.1, -0.25, 0], [3.6, 0.25, 0.5], size=(12, 3))
    P = [np.concatenate([slab, cube]), np.concatenate([slab, cube + [1.0, 0, 0]])]
    ids = np.repeat([0, 1], [len(slab), len(cube)])
    fw = [np.where(ids[:, None] == 1, [1.0, 0, 0], 0.0), np.zeros_like(P[1])]
    bw = [np.zeros_like(P[0]), np.where(ids[:, None] == 1, [-1.0, 0, 0], 0.0)]
    ones = [np.ones(len(p), np.float32) for p in P]
    near = np.linalg.norm(P[0][:, None, :2] - cube[None, :, :2], axis=2).min(1) <= 2.0
    kf = [np.where(ids == 1, 100.0, np.where(near, 10.0, 1.0)), np.ones(len(P[1]))]
    kb = [np.ones(len(P[0])), kf[0].copy()]
    errs = {}
    for name, keep in (("plain", None), ("kept", (kf, kb))):
        field = GridField.from_config({"kind": "grid", "cells": [2.0, 1.0, 0.5]}, frames=P)
        g = rg.Guide(forward=fw, backward=bw, wf=ones, wb=ones, clusters=[])
        if keep is not None:
            g.kf, g.kb = keep
        regress_on_guide(field, P, g, indices=[np.arange(len(p)) for p in P], lr=8e-5)
        f = field.evaluate(P[0], time_feature(0, 2), +1.0)
        errs[name] = (np.linalg.norm(f[ids == 1] - [1.0, 0, 0], axis=1).mean(), np.abs(f[ids == 0]).max(1).mean())
    assert errs["plain"][0] > 0.3  # the cube's guess is not held: the prior wins
    assert errs["kept"][0] < 0.5 * errs["plain"][0] and errs["kept"][0] < 0.2
    assert errs["kept"][1] < 0.05
