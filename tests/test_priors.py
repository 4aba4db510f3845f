"""The rigidity priors (docs/objective.md §11): values against a NumPy statement (clusters from a
direct Open3D call, edges from brute-force distances), gradients against central differences in
float64, through both fields; and the options' validation."""

import numpy as np
import pytest


def _frames(T=3, seed=0):
    """T small clouds (model units): two separated blobs and a slab, moving differently."""
    rng = np.random.default_rng(seed)
    a = rng.normal([0, 0, 1.5], 0.3, size=(25, 3))
    b = rng.normal([3, 0, 1.0], 0.3, size=(20, 3))
    slab = rng.uniform([-2, -2, 0], [4, 2, 0.1], size=(25, 3))
    out = []
    for t in range(T):
        out.append(
            np.concatenate([a + [0.3 * t, 0, 0], b + [0, 0.2 * t, 0], slab, [[9.0, 9.0, 9.0]]])
            + rng.normal(0, 0.01, size=(71, 3))
        )
    return out


EPS, MINP, K, RADIUS = 0.8, 3, 5, 1.2


def _np_labels(p):
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(p, np.float64)))
    return np.asarray(pc.cluster_dbscan(eps=EPS, min_points=MINP))


def _np_cluster(F, labels, w):
    ok = labels >= 0
    tot = 0.0
    for c in np.unique(labels[ok]):
        f = F[labels == c]
        tot += ((f - f.mean(0)) ** 2).sum()
    return w * tot / ok.sum()


def _np_edges(p):
    """Brute force: i < j with j among the K nearest of i or i of j, shorter than RADIUS."""
    d = np.linalg.norm(p[:, None] - p[None], axis=2)
    np.fill_diagonal(d, np.inf)
    nn = np.argsort(d, axis=1)[:, :K]
    E = set()
    for i in range(len(p)):
        for j in nn[i]:
            if d[i, j] < RADIUS:
                E.add((min(i, j), max(i, j)))
    return np.array(sorted(E))


def _np_rigidity(P, F, edges, w):
    X = P + F
    l = np.linalg.norm(X[edges[:, 0]] - X[edges[:, 1]], axis=1)
    l0 = np.linalg.norm(P[edges[:, 0]] - P[edges[:, 1]], axis=1)
    return w * np.mean((l - l0) ** 2)


def _cfg(**kw):
    from taichi_flow.engine.objective import ObjectiveConfig

    base = dict(cluster_eps=EPS, cluster_min_points=MINP, rigidity_k=K, rigidity_radius=RADIUS)
    return ObjectiveConfig(**{**base, **kw})


def test_prior_kernels_match_numpy_value_and_gradient(ti64):
    """The kernels on given flows of two frames in one batch: values against the NumPy statement,
    gradients against central differences of it."""
    from taichi_flow.engine import kernels
    from taichi_flow.engine.priors import PriorData

    P = _frames(2)
    cfg = _cfg(cluster_weight=0.7, rigidity_weight=1.3)
    pd = PriorData(P, cfg)
    rng = np.random.default_rng(1)
    F = [rng.normal(0, 0.3, size=p.shape) for p in P]
    labels = [_np_labels(p) for p in P]
    edges = [_np_edges(p) for p in P]
    assert all(len(np.unique(lab[lab >= 0])) >= 3 and (lab < 0).any() for lab in labels)
    assert all(np.array_equal(e, pd.edges["edges"][t]) for t, e in enumerate(edges))
    # batch rows: frame 1's flows first, then frame 0's (offsets as the objective lays them out)
    n0, n1 = len(P[0]), len(P[1])
    Fall = np.concatenate([F[1], F[0]])
    Xall = np.concatenate([P[1], P[0]]) + Fall
    plan = pd.plan([(0, 1, 1), (n1, 0, 1)])
    G = kernels.ndarray((n0 + n1, 3))
    vals = pd.run(plan, kernels.from_numpy(Fall), kernels.from_numpy(Xall), G)
    want_c = sum(_np_cluster(F[t], labels[t], 0.7) for t in (0, 1))
    want_r = sum(_np_rigidity(P[t], F[t], edges[t], 1.3) for t in (0, 1))
    assert vals["cluster"] == pytest.approx(want_c, rel=1e-10)
    assert vals["rigidity"] == pytest.approx(want_r, rel=1e-10)
    g = G.to_numpy()

    def total(Fa):
        return (
            _np_cluster(Fa[:n1], labels[1], 0.7)
            + _np_cluster(Fa[n1:], labels[0], 0.7)
            + _np_rigidity(P[1], Fa[:n1], edges[1], 1.3)
            + _np_rigidity(P[0], Fa[n1:], edges[0], 1.3)
        )

    h = 1e-6
    for r in rng.choice(n0 + n1, 20, replace=False):
        for k in range(3):
            Fp, Fm = Fall.copy(), Fall.copy()
            Fp[r, k] += h
            Fm[r, k] -= h
            assert g[r, k] == pytest.approx((total(Fp) - total(Fm)) / (2 * h), rel=1e-5, abs=1e-9)
    # the noise points get no cluster gradient; the far point has no edges: no gradient at all
    assert np.all(g[n1 - 1] == 0) and np.all(g[-1] == 0)


def _guide_of(P, seed=3):
    """A Guide of frames P with random guesses and a random 0/1 mask per point and direction."""
    from taichi_flow.fitting.guides.rigid import Guide

    rng = np.random.default_rng(seed)
    g = lambda: [rng.normal(0, 0.4, size=p.shape) for p in P]
    m = lambda: [(rng.random(len(p)) < 0.7).astype(np.float32) for p in P]
    return Guide(forward=g(), backward=g(), wf=m(), wb=m(), clusters=[])


def _np_guide(F, G, m, w):
    return w * float((m * ((F - G) ** 2).sum(1)).sum()) / len(F)


def test_guide_pull_matches_numpy_value_and_gradient(ti64):
    """The guide's pull on a batch of first steps in both directions (frame 1 forward, frame 0
    forward, frame 1 reverse): value against the NumPy statement, gradient against central
    differences; masked points get no gradient."""
    from taichi_flow.engine import kernels
    from taichi_flow.engine.priors import PriorData

    P = _frames(2)
    guide = _guide_of(P)
    pd = PriorData(P, _cfg(guide_weight=0.9), guide)
    rng = np.random.default_rng(2)
    n0, n1 = len(P[0]), len(P[1])
    segs = [(0, 1, 1), (n1, 0, 1), (n1 + n0, 1, -1)]
    F = [rng.normal(0, 0.3, size=(n1, 3)), rng.normal(0, 0.3, size=(n0, 3)), rng.normal(0, 0.3, size=(n1, 3))]
    want = [(guide.forward[1], guide.wf[1]), (guide.forward[0], guide.wf[0]), (guide.backward[1], guide.wb[1])]
    Fall = np.concatenate(F)
    G = kernels.ndarray(Fall.shape)
    vals = pd.run(pd.plan(segs), kernels.from_numpy(Fall), kernels.from_numpy(Fall), G)
    total = lambda Fa: sum(_np_guide(Fa[o : o + len(f)], gs, m, 0.9) for (o, _, _), f, (gs, m) in zip(segs, F, want))
    assert vals["guide"] == pytest.approx(total(Fall), rel=1e-10)
    g = G.to_numpy()
    h = 1e-6
    for r in rng.choice(len(Fall), 25, replace=False):
        for k in range(3):
            Fp, Fm = Fall.copy(), Fall.copy()
            Fp[r, k] += h
            Fm[r, k] -= h
            assert g[r, k] == pytest.approx((total(Fp) - total(Fm)) / (2 * h), rel=1e-5, abs=1e-9)
    mask = np.concatenate([m for _, m in want])
    assert np.all(g[mask == 0] == 0) and np.any(g[mask > 0] != 0)


def test_guide_needs_matching_frames():
    from taichi_flow.engine.priors import PriorData

    P = _frames(2)
    with pytest.raises(ValueError, match="needs a guide"):
        PriorData(P, _cfg(guide_weight=1.0))
    with pytest.raises(ValueError, match="points per frame"):
        PriorData(P, _cfg(guide_weight=1.0), _guide_of(_frames(2)[::-1] + [P[0][:5]]))


def _mlp(P, cfg):
    from taichi_flow.engine import kernels
    from taichi_flow.engine.fields.mlp import MLPField
    from taichi_flow.engine.objective import Objective

    field = MLPField(depth=2, width=16, seed=1)
    field.load_params(field.params.to_numpy() * 1.5)  # flows O(1): every term exercised
    return field, Objective(field, [kernels.from_numpy(x) for x in P], cfg)


def _grid(P, cfg):
    from taichi_flow.engine import kernels
    from taichi_flow.engine.fields.grid import GridField
    from taichi_flow.engine.objective import Objective

    field = GridField.from_config(
        {
            "kind": "grid",
            "cells": [1.0, 0.5],
            "reach": 2,
            "margin": 1,
            "gain": 1.0,
            "smooth": 0.0,
            "temporal": 0.0,
            "decay": 0.0,
        },
        frames=P,
    )
    field.load_params(np.random.default_rng(2).normal(0, 0.1, field.num_params))
    return field, Objective(field, [kernels.from_numpy(x) for x in P], cfg)


def _grads(field, obj, a):
    field.reset_tape()
    field.zero_grad()
    c = obj.window_cost(a)
    return c, field.grads.to_numpy().copy(), dict(obj.last_terms)


@pytest.mark.parametrize("make", [_mlp, _grid], ids=["mlp", "grid"])
@pytest.mark.parametrize("term", ["cluster", "rigidity"])
def test_prior_in_the_window_cost_matches_numpy_and_finite_differences(ti64, make, term):
    """The objective with one prior on: the term's value is the NumPy statement over the window's
    first-step flows (both directions), the cost is the plain cost plus it, and the gradient it
    adds equals central differences of its value."""
    from taichi_flow.units import time_feature

    P = _frames(3)
    w = {"cluster": 2.0, "rigidity": 3.0}[term]
    field, obj = make(P, _cfg(**{f"{term}_weight": w}))
    _, obj0 = make(P, _cfg())
    obj0.field = field  # the same field without the prior
    c, g, terms = _grads(field, obj, 0)
    c0, g0, _ = _grads(field, obj0, 0)
    want = 0.0
    for t in range(3):
        for d in (+1, -1):
            if 0 <= t + d < 3:
                F = field.evaluate(P[t], time_feature(t, 3), d)
                want += (
                    _np_cluster(F, _np_labels(P[t]), w)
                    if term == "cluster"
                    else _np_rigidity(P[t], F, _np_edges(P[t]), w)
                )
    assert terms[term] == pytest.approx(want, rel=1e-9) and want > 1e-3
    assert c == pytest.approx(c0 + want, rel=1e-9)
    gp = g - g0  # the prior's own gradient
    p0 = field.params.to_numpy().copy()
    rng = np.random.default_rng(0)
    idx = np.concatenate([np.argsort(-np.abs(gp))[:8], rng.choice(len(p0), 8, replace=False)])
    h = 1e-6

    def value(p):
        field.load_params(p)
        field.reset_tape()
        obj.window_cost(0, backward=False)
        return obj.last_terms[term]

    fd = []
    for i in idx:
        pp, pm = p0.copy(), p0.copy()
        pp[i] += h
        pm[i] -= h
        fd.append((value(pp) - value(pm)) / (2 * h))
    u = rng.normal(size=len(p0))
    fd_u = (value(p0 + h * u) - value(p0 - h * u)) / (2 * h)
    field.load_params(p0)
    fd = np.array(fd)
    np.testing.assert_allclose(gp[idx], fd, rtol=1e-4, atol=1e-7 * max(1.0, np.abs(fd).max()))
    assert float(gp @ u) == pytest.approx(fd_u, rel=1e-4)


def test_rigid_motion_costs_nothing(ti64):
    """A rigid motion of each cluster has zero cluster cost; a rigid motion of a whole frame has
    zero rigidity cost (edge lengths kept)."""
    from taichi_flow.engine import kernels
    from taichi_flow.engine.priors import PriorData

    P = _frames(1)
    pd = PriorData(P, _cfg(cluster_weight=1.0, rigidity_weight=1.0))
    lab = pd.clusters["labels"][0]
    F = np.zeros_like(P[0])
    for c in range(lab.max() + 1):
        F[lab == c] = np.random.default_rng(c).normal(size=3)
    th = 0.4
    R = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
    Frot = P[0] @ R.T + [1.0, -2.0, 0.5] - P[0]
    plan = pd.plan([(0, 0, 1)])
    G = kernels.ndarray(P[0].shape)
    v = pd.run(plan, kernels.from_numpy(F), kernels.from_numpy(P[0] + F), G)
    assert v["cluster"] == pytest.approx(0.0, abs=1e-20)
    v = pd.run(plan, kernels.from_numpy(Frot), kernels.from_numpy(P[0] + Frot), G)
    assert v["rigidity"] == pytest.approx(0.0, abs=1e-20)


@pytest.mark.parametrize(
    "kw",
    [
        dict(cluster_weight=-1.0),
        dict(rigidity_weight=float("nan")),
        dict(cluster_weight=float("inf")),
        dict(cluster_eps=0.0),
        dict(rigidity_radius=-1.0),
        dict(rigidity_k=0),
        dict(cluster_min_points=2.5),
        dict(rigidity_weight="1"),
    ],
)
def test_prior_options_are_validated(kw):
    from taichi_flow.engine.objective import ObjectiveConfig

    name = next(iter(kw))
    with pytest.raises(ValueError, match=name):
        ObjectiveConfig(**kw)


def test_fit_config_passes_prior_options_through():
    """FitConfig(objective={...}) reaches the objective, and the weights default to 0 (off)."""
    from taichi_flow.fitting.loop import FitConfig
    from taichi_flow.engine.objective import ObjectiveConfig

    assert ObjectiveConfig().cluster_weight == 0 and ObjectiveConfig().rigidity_weight == 0
    cfg = FitConfig(objective={"cluster_weight": 0.5, "rigidity_weight": 2.0, "rigidity_k": 6})
    assert cfg.objective.cluster_weight == 0.5 and cfg.objective.rigidity_k == 6
    assert FitConfig.from_dict(cfg.as_dict()).objective == cfg.objective
    with pytest.raises(ValueError, match="rigidity_weight"):
        FitConfig(objective={"rigidity_weight": -2.0})


def test_cli_prior_and_cap_options_reach_the_fit_config():
    """--cluster-weight / --rigidity-weight / --cap-sampling reach FitConfig; a bad weight is a
    one-line error naming the option."""
    from taichi_flow.app import cli

    p = cli.build_parser()
    a = p.parse_args(
        ["fit", "REC", "--out", "RUN", "--cluster-weight", "2.5", "--rigidity-weight", "4", "--cap-sampling", "lattice"]
    )
    cfg = cli._fit_config(a)
    assert (cfg.objective.cluster_weight, cfg.objective.rigidity_weight, cfg.cap_sampling) == (2.5, 4.0, "lattice")
    cfg = cli._fit_config(p.parse_args(["fit", "REC", "--out", "RUN"]))
    assert (cfg.objective.cluster_weight, cfg.objective.rigidity_weight, cfg.cap_sampling) == (0.0, 0.0, "random")
    with pytest.raises(cli.UserError, match="^--rigidity-weight must be a finite number >= 0"):
        cli._fit_config(p.parse_args(["fit", "REC", "--out", "RUN", "--rigidity-weight", "-1"]))
