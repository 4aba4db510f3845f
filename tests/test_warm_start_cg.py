"""The warm start's conjugate gradients (engine/warm_start.py) on the grid field: a flow the
field can represent is reached (the oracle: the flow itself) and the plateau rule stops the
iterations early; a guide it cannot represent keeps them going; the result is the least-squares
minimum, at or below the cost of many more Adam steps; the same bits on every run."""

import numpy as np
import pytest

from taichi_flow.fitting.guides import rigid as rg


def _cloud(rng, frames, n=900):
    base = rng.uniform([-2, -2, 0], [2, 2, 0.6], size=(n, 3))
    return [base + rng.normal(0, 0.01, base.shape) for _ in range(frames)]


def _guide(P, flow):
    """A guide whose forward guess at frame t is flow(P_t) and backward guess -flow(P_t)."""
    T = len(P)
    fw = [flow(p) if t < T - 1 else np.zeros_like(p) for t, p in enumerate(P)]
    bw = [-flow(p) if t > 0 else np.zeros_like(p) for t, p in enumerate(P)]
    ones = [np.ones(len(p), np.float32) for p in P]
    return rg.Guide(forward=fw, backward=bw, wf=ones, wb=ones, clusters=[])


def _field(P, **options):
    from taichi_flow.engine.fields.grid import GridField

    return GridField.from_config({"kind": "grid", "cells": [2.0, 1.0, 0.5], **options}, frames=P)


def _regress(field, P, g, **kw):
    from taichi_flow.engine.warm_start import regress_on_guide

    return regress_on_guide(field, P, g, indices=[np.arange(len(p)) for p in P], lr=8e-5, **kw)


def test_the_floor_of_iterations(ti32):
    """The plateau is only tested after ``min_steps`` iterations: an easy guide runs them all."""
    rng = np.random.default_rng(1)
    P = _cloud(rng, 2)
    g = _guide(P, lambda p: np.tile([0.3, -0.1, 0.05], (len(p), 1)))
    free = _regress(_field(P), P, g, steps=100, min_steps=0)
    floor = _regress(_field(P), P, g, steps=100, min_steps=free["steps"] + 10)
    assert floor["steps"] >= free["steps"] + 10 and floor["cost_last"] <= free["cost_last"]


def test_plateau_rule():
    """The last window's fall against all the fall since the first cost."""
    from taichi_flow.engine.warm_start import plateau

    assert not plateau([10.0, 5.0], tol=0.01, window=5)  # too few steps to judge
    assert not plateau([10.0, 9.0, 8.0, 7.0, 6.0, 5.0, 4.0], tol=0.01, window=5)  # 5 of 6
    assert plateau([10.0, 4.0, 4.0, 4.0, 4.0, 4.0, 3.99], tol=0.01, window=5)  # 0.01 of 6.01
    assert not plateau([4.0, 4.0, 4.0, 4.0, 4.0, 4.0, 3.9], tol=0.01, window=5)  # 0.1 of 0.1


@pytest.mark.parametrize("frames", [2, 3])
def test_an_affine_flow_is_reached_and_stops_early(frames, ti32):
    """An affine flow (trilinear interpolation reproduces it at every level) with a negligible
    smoothness weight: the field's flow at the points is the affine flow (the oracle), the cost
    falls to a thousandth and the plateau stops the iterations well before the cap."""
    from taichi_flow.units import time_feature

    rng = np.random.default_rng(3)
    P = _cloud(rng, frames)
    B = np.array([[0.05, -0.1, 0.0], [0.1, 0.02, 0.0], [0.0, 0.03, -0.04]])
    c = np.array([0.3, -0.2, 0.1])
    g = _guide(P, lambda p: p @ B.T + c)
    field = _field(P, smooth=1e-6, temporal=1e-6)
    rep = _regress(field, P, g, steps=400, min_steps=0)
    assert rep["solver"] == "cg" and "failed" not in rep
    assert rep["steps"] < 200  # the plateau, not the cap
    assert rep["cost_last"] < 1e-3 * rep["cost_first"]
    for t in range(frames - 1):
        f = field.evaluate(P[t], time_feature(t, frames), +1.0)
        want = P[t] @ B.T + c
        err, size = np.linalg.norm(f - want, axis=1), np.linalg.norm(want, axis=1).max()
        assert err.mean() < 0.02 * size and err.max() < 0.1 * size


def test_a_guide_the_field_cannot_hold_keeps_it_going(ti32):
    """At a weak smoothness: a rotation (affine, held at every level) stops within a few
    iterations; waves three finest cells long (detail the coarse levels cannot hold and the
    fine ones hold only in part) keep the cost falling for far longer, at the same rule."""
    rng = np.random.default_rng(5)
    P = _cloud(rng, 2)
    rot = lambda p: 0.2 * np.stack([-p[:, 1], p[:, 0], 0 * p[:, 2]], 1)  # noqa: E731
    easy = _regress(_field(P, smooth=0.1), P, _guide(P, rot), steps=300, min_steps=0)
    wave = lambda p: 0.3 * np.sin(2 * np.pi * p / 1.5)  # noqa: E731
    hard = _regress(_field(P, smooth=0.1), P, _guide(P, wave), steps=300, min_steps=0)
    assert easy["cost_last"] < 0.01 * easy["cost_first"]
    assert hard["cost_last"] > 0.1 * hard["cost_first"]  # (it cannot hold the waves)
    assert hard["steps"] >= 1.5 * easy["steps"]


def test_at_or_below_many_more_adam_steps_and_reproducible(monkeypatch, ti32):
    """The same regression by 300 Adam steps (the solver for fields that are not linear) ends at
    no lower a cost than 60 conjugate-gradient iterations; two CG runs give the same bits."""
    from taichi_flow.engine import warm_start

    rng = np.random.default_rng(7)
    P = _cloud(rng, 3)
    g = _guide(
        P,
        lambda p: 0.4 * np.stack([np.sin(p[:, 1]), np.cos(p[:, 0]), 0.2 * p[:, 2]], 1),
    )
    runs = []
    for _ in range(2):
        field = _field(P)
        rep = _regress(field, P, g, steps=60, tol=0.0)
        runs.append((field.params.to_numpy(), rep))
    assert runs[0][1]["steps"] == 60
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    monkeypatch.setattr(warm_start, "is_linear", lambda f: False)
    field = _field(P)
    adam = _regress(field, P, g, steps=300)
    assert adam["solver"] == "adam"
    assert runs[0][1]["cost_last"] <= adam["cost_last"] * 1.001


def test_the_gpu_paths_give_the_same_regression():
    """The parallel reductions (the GPU's paths, run by the CPU backend) against the CPU's
    per-thread runs, in float64: the same iterations, params to float rounding."""
    from conftest import _ARCH
    from taichi_flow.engine import runtime

    out = {}
    for paths in ("cpu", "gpu"):
        runtime.init(arch=_ARCH[0], fp=64, paths=paths)
        P = _cloud(np.random.default_rng(9), 2)
        g = _guide(P, lambda p: 0.3 * np.sin(2 * np.pi * p / 2.0))
        field = _field(P)
        rep = _regress(field, P, g, steps=30, tol=0.0)
        out[paths] = (field.params.to_numpy(), rep)
    runtime.init(arch=_ARCH[0], fp=32)
    (pa, ra), (pb, rb) = out["cpu"], out["gpu"]
    assert ra["steps"] == rb["steps"] == 30
    np.testing.assert_allclose(ra["cost_last"], rb["cost_last"], rtol=1e-9)
    np.testing.assert_allclose(pa, pb, rtol=1e-6, atol=1e-9 * np.abs(pa).max())
