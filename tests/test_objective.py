"""The window cost against an independent NumPy statement of docs/objective.md §2.4, and its
hand-written gradient against finite differences (float64)."""

import numpy as np
import pytest
import taichi as ti

from oracle_eulerflow import mlp_layers, window_cost as oracle_cost


def _clouds(T, n=60, seed=0):
    """T small clouds in model units: a static slab and a blob moving ~0.3 units per frame, with
    pairs both inside and beyond the truncation radius (sqrt 2)."""
    rng = np.random.default_rng(seed)
    slab = rng.uniform([-3, -3, 0], [3, 3, 0.2], size=(n // 2, 3))
    blob0 = rng.normal([0, 0, 1.5], 0.6, size=(n - n // 2, 3))
    P = []
    for t in range(T):
        jitter = rng.normal(0, 0.02, size=(n, 3))
        P.append(np.concatenate([slab, blob0 + [0.3 * t, 0.1 * t, 0]]) + jitter)
    return P


def _setup(T, depth=3, width=16, seed=1, **objkw):
    from taichi_flow.engine import kernels
    from taichi_flow.engine.fields.mlp import MLPField
    from taichi_flow.engine.objective import Objective, ObjectiveConfig

    field = MLPField(depth=depth, width=width, seed=seed)
    # larger weights than xavier so that flows are O(1) and every term is exercised
    p = field.params.to_numpy()
    field.load_params(p * 1.5)
    P = _clouds(T)
    obj = Objective(field, [kernels.from_numpy(x) for x in P], ObjectiveConfig(**objkw))
    return field, obj, P


@pytest.mark.parametrize("T,a", [(5, 0), (7, 2), (2, 0), (3, 0), (4, 0)])
def test_window_cost_matches_numpy_statement(ti64, T, a):
    field, obj, P = _setup(T)
    layers = mlp_layers(field.params.to_numpy(), 3, 16)
    field.reset_tape()
    ours = obj.window_cost(a, backward=False)
    ref = oracle_cost(layers, P, a)
    assert ours == pytest.approx(ref, rel=1e-6)
    assert obj.last_terms["k1"] > 0 and obj.last_terms["cycle"] > 0
    if T >= 4:
        assert obj.last_terms["kstep"] > 0


@pytest.mark.parametrize(
    "kw",
    [
        dict(advance_time=True),
        dict(cycle_weight=0.01),
        dict(cycle_weight=0.0),
        dict(rollout=2),
        dict(speed_threshold=0.2),
        dict(window=3),
    ],
)
def test_window_cost_options_match_numpy(ti64, kw):
    field, obj, P = _setup(6, **kw)
    layers = mlp_layers(field.params.to_numpy(), 3, 16)
    field.reset_tape()
    ours = obj.window_cost(1 if kw.get("window", 5) <= 5 else 0, backward=False)
    okw = {
        "advance_time": kw.get("advance_time", False),
        "cycle_weight": kw.get("cycle_weight", 1.0),
        "K": kw.get("rollout", 3),
        "v": kw.get("speed_threshold", 6.0),
        "W": kw.get("window", 5),
    }
    assert ours == pytest.approx(oracle_cost(layers, P, 1, **okw), rel=1e-6)


def _fd_check(field, obj, a, n_coords=24, eps=1e-6, seed=0):
    field.reset_tape()
    field.zero_grad()
    obj.window_cost(a, backward=True)
    g = field.grads.to_numpy().copy()
    p0 = field.params.to_numpy().copy()
    rng = np.random.default_rng(seed)
    # coordinates with non-trivial gradient plus random ones
    idx = np.concatenate([np.argsort(-np.abs(g))[: n_coords // 2], rng.choice(len(p0), n_coords // 2, replace=False)])
    fd = []
    for i in idx:
        vals = []
        for s in (+1, -1):
            p = p0.copy()
            p[i] += s * eps
            field.load_params(p)
            field.reset_tape()
            vals.append(obj.window_cost(a, backward=False))
        fd.append((vals[0] - vals[1]) / (2 * eps))
    field.load_params(p0)
    fd = np.array(fd)
    np.testing.assert_allclose(g[idx], fd, rtol=1e-4, atol=1e-6 * max(1.0, np.abs(fd).max()))
    # and a random direction over all parameters
    u = rng.normal(size=len(p0))
    vals = []
    for s in (+1, -1):
        field.load_params(p0 + s * eps * u)
        field.reset_tape()
        vals.append(obj.window_cost(a, backward=False))
    field.load_params(p0)
    assert float(g @ u) == pytest.approx((vals[0] - vals[1]) / (2 * eps), rel=1e-4)


@pytest.mark.parametrize("T", [5, 2, 3])
def test_window_gradient_matches_finite_differences(ti64, T):
    field, obj, P = _setup(T)
    _fd_check(field, obj, 0)


def test_gradient_with_speed_regulariser_and_advancing_time(ti64):
    field, obj, P = _setup(5, speed_threshold=0.2, advance_time=True)
    _fd_check(field, obj, 0)
    assert obj.last_terms["speed"] > 0


def _grid_setup(T, runs, **priors):
    from taichi_flow.engine import kernels
    from taichi_flow.engine.fields.grid import GridField
    from taichi_flow.engine.objective import Objective

    P = _clouds(T)
    field = GridField.from_config(
        {
            "kind": "grid",
            "cells": [1.0, 0.5],
            "reach": 2,
            "margin": 1,
            "gain": 1.0,
            "smooth": 0.0,
            "temporal": 0.0,
            "decay": 0.0,  # priors: own test
            **priors,
        },
        frames=P,
    )
    field.load_params(np.random.default_rng(2).normal(0, 0.05, field.num_params))
    field.set_backward_runs(runs)
    return field, Objective(field, [kernels.from_numpy(x) for x in P])


@pytest.mark.parametrize("runs,T", [(0, 5), (3, 5), (2, 2), (2, 3)])
def test_window_gradient_with_the_grid_field_matches_finite_differences(ti64, runs, T):
    """The objective with the grid field: its fused Euler steps, the backward's identity path and
    the deferred fold of the CPU run buffers (runs = 3) against central differences (the priors,
    which window_cost(backward=False) leaves out, are checked in test_field_grid.py)."""
    field, obj = _grid_setup(T, runs)
    _fd_check(field, obj, 0)
    assert obj.last_terms["cycle"] > 0 and (obj.last_terms["kstep"] > 0) == (T >= 4)


@pytest.mark.parametrize("runs", [0, 2])
def test_grid_window_cost_adds_the_field_prior_with_its_gradient(ti64, runs):
    """window_cost(backward=True) = the data terms + the priors of the window's frames (added by
    the backward's last pass; NumPy statement), and its gradient = the data terms' + theirs."""
    from test_field_grid import _np_regularizer

    field, obj = _grid_setup(6, runs, smooth=0.3, temporal=0.2, decay=0.05)
    field.reset_tape()
    data = obj.window_cost(1, backward=False)
    assert obj.last_terms["field_prior"] == 0.0
    field.reset_tape()
    field.zero_grad()
    total = obj.window_cost(1)
    g_total = field.grads.to_numpy()
    prior = obj.last_terms["field_prior"]
    want = _np_regularizer(field, range(1, 6))
    assert prior == pytest.approx(sum(want.values()), rel=1e-10)
    assert prior > 0 and field.touched_params() == (field._frame_p[1], field._frame_p[6])
    field.zero_grad()
    field._prior(0.3, 0.2, 0.05, p_range=field.touched_params())
    g_prior = field.grads.to_numpy()
    assert total == pytest.approx(data + prior, rel=1e-12)
    bare, obj0 = _grid_setup(6, runs)  # the same field without priors: the data terms' gradient
    bare.load_params(field.params.to_numpy())
    bare.reset_tape()
    bare.zero_grad()
    assert obj0.window_cost(1) == pytest.approx(data, rel=1e-12)
    np.testing.assert_allclose(g_total, bare.grads.to_numpy() + g_prior, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("kind", ["mlp", "grid"])
def test_fused_euler_step_and_identity_path(ti64, kind):
    """forward(warped=W) writes W = x + f(x) beside f, and backward(through=True) adds grad_out
    itself into grad_x on top of J_x^T grad_out, for both fields."""
    from taichi_flow.engine import kernels

    if kind == "mlp":
        field, obj, P = _setup(3)
    else:
        field, obj = _grid_setup(3, 2)
        P = _clouds(3)
    x = kernels.from_numpy(P[1] + 0.1)
    out, W = kernels.ndarray(x.shape), kernels.ndarray(x.shape)
    field.reset_tape()
    h = field.forward(x, 0.0, 1.0, out, warped=W)
    np.testing.assert_allclose(W.to_numpy(), x.to_numpy() + out.to_numpy(), rtol=0, atol=1e-12)
    assert np.abs(out.to_numpy()).max() > 1e-3
    g = kernels.from_numpy(np.random.default_rng(0).normal(size=x.shape))
    plain, thru = kernels.ndarray(x.shape), kernels.ndarray(x.shape)
    field.backward(h, g, plain)
    field.backward(h, g, thru, through=True)
    field.finish_backward()
    np.testing.assert_allclose(thru.to_numpy(), plain.to_numpy() + g.to_numpy(), rtol=0, atol=1e-12)
    assert np.abs(plain.to_numpy()).max() > 1e-6


@pytest.mark.parametrize("kind", ["mlp", "grid"])
def test_segments_match_single_evaluations(ti64, kind):
    """forward_segments / backward_segments (the grid field's one launch, the MLP's per-segment
    default) give each segment's own forward and backward: flows, warped points, parameter
    gradient, and gradients added into the segments' x rows (through or not); rows of x and
    out outside every segment are left alone."""
    from taichi_flow.engine import kernels
    from taichi_flow.units import time_feature

    if kind == "mlp":
        field, obj, P = _setup(4)
    else:
        field, obj = _grid_setup(4, 2)
        P = _clouds(4)
    rng = np.random.default_rng(3)
    X = np.concatenate([P[0], P[2] + 0.05, P[1], np.zeros((5, 3))])
    n = [len(P[0]), len(P[2]), len(P[1])]
    segs = [
        (0, 7, n[0], time_feature(0, 4), 1.0),
        (n[0], 7 + n[0] + n[1], n[1], time_feature(2, 4), -1.0),
        (n[0] + n[1], 7 + n[0], 0, 0.0, 1.0),
        (n[0] + n[1], 7 + n[0], n[2], time_feature(1.5, 4), 1.0),
    ]
    R = 7 + sum(n) + 3
    Xn = kernels.from_numpy(X)
    out, W = kernels.from_numpy(np.full((R, 3), 9.0)), kernels.from_numpy(np.full((R, 3), 9.0))
    field.reset_tape()
    field.zero_grad()
    h = field.forward_segments(Xn, out, segs, warped=W)
    g = rng.normal(size=(R, 3))
    gx = kernels.from_numpy(np.full(X.shape, 0.5))
    field.backward_segments(h, kernels.from_numpy(g), gx, through=True)
    field.finish_backward()
    got_p, got_x = field.grads.to_numpy().copy(), gx.to_numpy() - 0.5
    want_out, want_x, want_p = np.full((R, 3), 9.0), np.zeros_like(X), np.zeros(field.num_params)
    for x_off, o_off, m, t, d in segs:
        if m == 0:
            continue
        field.reset_tape()
        field.zero_grad()
        xs = kernels.from_numpy(X[x_off : x_off + m])
        o = kernels.ndarray((m, 3))
        hh = field.forward(xs, t, d, o)
        want_out[o_off : o_off + m] = o.to_numpy()
        gxs = kernels.ndarray((m, 3))
        field.backward(hh, kernels.from_numpy(g[o_off : o_off + m]), gxs)
        field.finish_backward()
        want_p += field.grads.to_numpy()
        want_x[x_off : x_off + m] += gxs.to_numpy() + g[o_off : o_off + m]
    np.testing.assert_allclose(out.to_numpy(), want_out, rtol=1e-12, atol=1e-12)
    warped_rows = np.r_[7 : 7 + sum(n)]
    np.testing.assert_allclose(
        W.to_numpy()[warped_rows],
        want_out[warped_rows]
        + np.concatenate([X[0 : n[0]], X[n[0] + n[1] : n[0] + n[1] + n[2]], X[n[0] : n[0] + n[1]]]),
        rtol=1e-12,
        atol=1e-12,
    )
    assert (W.to_numpy()[:7] == 9.0).all() and (W.to_numpy()[7 + sum(n) :] == 9.0).all()
    np.testing.assert_allclose(got_p, want_p, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(got_x, want_x, rtol=1e-10, atol=1e-12)
    assert np.abs(want_p).max() > 1e-6 and np.abs(want_x[: sum(n)]).max() > 1e-6


def test_grid_static_segments_reuse_their_cells_exactly(ti64):
    """forward_segments(static=True) on the grid field: the first call finds and stores each
    segment's cell rows beside x, later calls reuse them; flows, warped points and gradients
    equal a plain call's to rounding (a range asked for in both directions at once is one pass
    over its points with 6 parameters per corner, which the compiler may sum in another order
    than the 3-parameter pass: Taichi allows reassociation). A range asked for at another time
    runs as a plain call."""
    from taichi_flow.engine import kernels
    from taichi_flow.units import time_feature

    field, obj = _grid_setup(4, 2)
    P = _clouds(4)
    X = kernels.from_numpy(np.concatenate(P[:3]))
    n = len(P[0])
    segs = [
        (0, 0, n, time_feature(0, 4), 1.0),
        (n, n, n, time_feature(1, 4), 1.0),
        (n, 2 * n, n, time_feature(1, 4), -1.0),
        (2 * n, 3 * n, n, time_feature(2, 4), -1.0),
    ]
    g = kernels.from_numpy(np.random.default_rng(5).normal(size=(4 * n, 3)))

    def run(static, sg=segs):
        field.reset_tape()
        field.zero_grad()
        out, W = kernels.ndarray((4 * n, 3)), kernels.ndarray((4 * n, 3))
        h = field.forward_segments(X, out, sg, warped=W, static=static)
        field.backward_segments(h, g, None)
        field.finish_backward()
        return out.to_numpy(), W.to_numpy(), field.grads.to_numpy()

    def same(got, want):  # float64: to ~10 ulp
        for a, b in zip(got, want):
            np.testing.assert_allclose(a, b, rtol=1e-14, atol=1e-15 * np.abs(b).max())

    want = run(False)
    assert np.abs(want[0]).max() > 1e-3 and np.abs(want[2]).max() > 1e-6
    for _ in range(3):
        same(run(True), want)
    later = [(n, 0, n, time_feature(2, 4), 1.0)]  # the rows of P[1] at another frame: not stored
    same(run(True, later), run(False, later))
    # one direction per range (no pair) and the pair's order reversed, with a gradient into x
    # (the plain reference runs one segment per call: a call's segments may not share x rows)
    for sg in ([segs[0], segs[3]], [segs[2], segs[1]]):
        got, want = [], []
        for static, res in ((True, got), (False, want)):
            field.reset_tape()
            field.zero_grad()
            out, W, gx = kernels.ndarray((4 * n, 3)), kernels.ndarray((4 * n, 3)), kernels.ndarray((3 * n, 3))
            for part in [sg] if static else [[one] for one in sg]:
                h = field.forward_segments(X, out, part, warped=W, static=static)
                field.backward_segments(h, g, gx, through=True)
            field.finish_backward()
            res.extend([out.to_numpy(), W.to_numpy(), field.grads.to_numpy(), gx.to_numpy()])
        same(got[:3], want[:3])
        np.testing.assert_allclose(got[3], want[3], rtol=1e-13, atol=1e-15 * np.abs(want[3]).max())
        assert np.abs(want[3]).max() > 1e-3


def test_grid_hinted_segments_equal_plain_ones(ti64):
    """forward_segments(like=(static cloud, offsets)): displaced copies of a static cloud's rows,
    some still in their cells and some moved out, at the frames the cloud's rows were stored
    for (and one segment at other frames, which gets no hint) give a plain call's flows and
    gradients exactly."""
    from taichi_flow.engine import kernels
    from taichi_flow.units import time_feature

    field, obj = _grid_setup(4, 2)
    P = _clouds(4)
    n = len(P[0])
    S = kernels.from_numpy(np.concatenate(P[:2]))
    field.forward_segments(
        S,
        kernels.ndarray((2 * n, 3)),
        [(0, 0, n, time_feature(0, 4), 1.0), (n, n, n, time_feature(1, 4), -1.0)],
        save=False,
        static=True,
    )
    rng = np.random.default_rng(8)
    shift = rng.normal(0, 0.05, (2 * n, 3))
    shift[::3] += rng.normal(0, 1.0, (len(shift[::3]), 3))  # a third leave their cells
    X = kernels.from_numpy(np.concatenate(P[:2]) + shift)
    segs = [
        (0, 0, n, time_feature(0, 4), 1.0),
        (n, n, n, time_feature(1, 4), -1.0),
        (0, 2 * n, n, time_feature(2, 4), 1.0),
    ]
    g = kernels.from_numpy(rng.normal(size=(3 * n, 3)))

    def run(like):
        field.reset_tape()
        field.zero_grad()
        out, _gx = kernels.ndarray((3 * n, 3)), kernels.ndarray((2 * n, 3))
        h = field.forward_segments(X, out, segs, like=like)
        field.backward_segments(h, g, None)
        field.finish_backward()
        return out.to_numpy(), field.grads.to_numpy()

    want = run(None)
    assert np.abs(want[0]).max() > 1e-3
    assert field._hints((S, [0, n, 0]), segs)[2] == [0, n, -1]  # the third is at other frames
    # The hinted and the plain forward are different compiled kernels: the same sums in the same
    # order here, but a CPU with other vector units (AVX2 vs AVX-512) may reassociate them, so
    # they agree to rounding (1e-12 relative in float64, ~1e4 ulp), not bit for bit.
    for a, b in zip(run((S, [0, n, 0])), want):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)
    # indexed hints (a point near a given point of the cloud): right, wrong and missing indices
    idx = np.where(rng.uniform(size=2 * n) < 0.2, -1, np.arange(2 * n) % n).astype(np.int32)
    idx[::7] = rng.integers(0, n, len(idx[::7]))  # some point at a far point of the range
    index = kernels.from_numpy(idx, dtype=ti.i32)
    like = (S, [(0, n), (n, n), (0, n)], index)
    assert field._hints(like, segs)[2] == [0, n, -1]
    for a, b in zip(run(like), want):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-15)  # to rounding, as above
    with pytest.raises(ValueError, match="index must be"):
        run((S, [(0, n), (n, n), (0, n)], kernels.from_numpy(idx[:n], dtype=ti.i32)))
