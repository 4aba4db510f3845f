"""The sparse-grid flow field: forward against a NumPy interpolation, backward (parameters and
query points) and each prior's gradient against finite differences in float64, the documented
zero flow outside the stored cells, save/rebuild from state(), and a short fit on a synthetic
recording that reaches a stated dynamic EPE."""

import numpy as np
import pytest

from gt_helpers import dynamic_epe

OPTS = {"cells": [1.0, 0.5], "reach": 1, "margin": 1, "smooth": 0.3, "temporal": 0.2, "decay": 0.05}


def _frames(seed=0, T=4, n=60):
    """T small clouds drifting along x (model units)."""
    rng = np.random.default_rng(seed)
    base = rng.uniform(0.0, 2.0, (n, 3))
    return [base + np.array([0.15 * k, 0.0, 0.0]) + rng.normal(0, 0.02, (n, 3)) for k in range(T)]


def _field(frames, seed=1, **over):
    from taichi_flow.engine.fields.grid import GridField

    f = GridField.from_config({"kind": "grid", **OPTS, **over}, frames=frames)
    f.load_params(np.random.default_rng(seed).normal(0, 0.3, f.num_params))
    return f


def _oracle(field, x, t, d):
    """NumPy statement of the field: trilinear per level, linear in time, missing vertices 0."""
    table = {(int(fl), *map(int, ijk)): v for v, (fl, ijk) in enumerate(zip(field.vertex_fl, field.vertex_ijk))}
    p = field.params.to_numpy().reshape(-1, 2, 3) * field.gain
    T, L = field.T, field.L
    s = min(max((t + 0.5) * (T - 1), 0.0), T - 1.0)
    k0 = min(int(np.floor(s + 1e-9)), T - 1)
    w = s - k0 if k0 < T - 1 else 0.0
    out = np.zeros((len(x), 3))
    for k, wk in ((k0, 1.0 - w), (k0 + 1, w)):
        if wk == 0:
            continue
        for l, h in enumerate(field.cells):
            q = (x - field.origin) / h
            b = np.floor(q).astype(int)
            fr = q - b
            for a in np.ndindex(2, 2, 2):
                wt = np.prod(np.where(np.array(a) == 1, fr, 1 - fr), axis=1)
                for n in range(len(x)):
                    v = table.get((k * L + l, *(b[n] + a)))
                    if v is not None:
                        out[n] += wk * wt[n] * p[v, 0 if d > 0 else 1]
    return out


def _np_regularizer(field, frames=None, params=None):
    """NumPy statement of the three priors from the vertex list (dict of values); with
    ``frames``, of those frames only (vertices, and temporal edges between two of them)."""
    u = (field.params.to_numpy() if params is None else params).reshape(-1, 6) * field.gain
    h = np.asarray(field.cells)
    L = field.L
    keep = set(range(field.T)) if frames is None else set(frames)
    table = {
        (int(fl), *map(int, ijk)): v
        for v, (fl, ijk) in enumerate(zip(field.vertex_fl, field.vertex_ijk))
        if int(fl) // L in keep
    }
    sm = tm = dc = 0.0
    for v, (fl, ijk) in enumerate(zip(field.vertex_fl, field.vertex_ijk)):
        if int(fl) // L not in keep:
            continue
        lev = int(fl) % L
        for ax in range(3):
            nb = list(map(int, ijk))
            nb[ax] += 1
            b = table.get((int(fl), *nb))
            if b is not None:
                sm += ((u[v] - u[b]) ** 2).sum() / h[lev] ** 2
        b = table.get((int(fl) + L, *map(int, ijk)))
        if b is not None:
            tm += ((u[v] - u[b]) ** 2).sum()
        dc += (u[v] ** 2).sum() * h[0] / h[lev]
    n = field.n_ref
    o = field.options
    return {"smooth": o["smooth"] * sm / n, "temporal": o["temporal"] * tm / n, "decay": o["decay"] * dc / n}


def _queries(frames, k, rng, n=25):
    """Points near frame k's cloud (inside the stored region) in model units."""
    return frames[k][:n] + rng.normal(0, 0.1, (n, 3))


@pytest.mark.parametrize("t_idx,d", [(1, +1.0), (2, -1.0), (1.37, +1.0), (3, +1.0)])
def test_forward_matches_numpy_interpolation(ti64, t_idx, d):
    from taichi_flow.units import time_feature

    frames = _frames()
    f = _field(frames)
    x = _queries(frames, int(t_idx), np.random.default_rng(2))
    t = time_feature(t_idx, len(frames))
    np.testing.assert_allclose(f.evaluate(x, t, d), _oracle(f, x, t, d), rtol=1e-10, atol=1e-12)


def test_fractional_time_is_linear_between_frames(ti64):
    from taichi_flow.units import time_feature

    frames = _frames()
    f = _field(frames)
    x = _queries(frames, 1, np.random.default_rng(3))
    a, b = f.evaluate(x, time_feature(1, 4), 1), f.evaluate(x, time_feature(2, 4), 1)
    np.testing.assert_allclose(f.evaluate(x, time_feature(1.25, 4), 1), 0.75 * a + 0.25 * b, atol=1e-12)
    assert np.abs(a - b).max() > 1e-3  # the frames differ, so the check can fail


def _run_backward(f, x, t, d, g):
    from taichi_flow.engine import kernels

    f.reset_tape()
    f.zero_grad()
    xs = kernels.from_numpy(x)
    out = kernels.ndarray(xs.shape)
    h = f.forward(xs, t, d, out)
    gx = kernels.from_numpy(np.full_like(x, 0.5))  # backward ADDS into grad_x
    f.backward(h, kernels.from_numpy(g), gx)
    f.finish_backward()
    return f.grads.to_numpy(), gx.to_numpy() - 0.5


@pytest.mark.parametrize("t_idx,d", [(1, +1.0), (1.6, -1.0)])
def test_backward_matches_finite_differences(ti64, t_idx, d):
    from taichi_flow.units import time_feature

    frames = _frames()
    f = _field(frames)
    rng = np.random.default_rng(4)
    x = _queries(frames, 1, rng, 20)
    t = time_feature(t_idx, len(frames))
    g = rng.normal(size=x.shape)
    gp, gx = _run_backward(f, x, t, d, g)
    C = lambda: float((f.evaluate(x, t, d) * g).sum())
    p0 = f.params.to_numpy()
    assert np.count_nonzero(gp) > 20
    eps = 1e-6
    # parameters: the 8 largest gradient entries and a random direction
    for idx in np.argsort(-np.abs(gp))[:8]:
        p = p0.copy()
        p[idx] += eps
        f.load_params(p)
        cp = C()
        p[idx] -= 2 * eps
        f.load_params(p)
        cm = C()
        assert abs((cp - cm) / (2 * eps) - gp[idx]) < 1e-7 * max(1, abs(gp[idx]))
    v = rng.normal(size=p0.shape)
    f.load_params(p0 + eps * v)
    cp = C()
    f.load_params(p0 - eps * v)
    cm = C()
    f.load_params(p0)
    assert abs((cp - cm) / (2 * eps) - gp @ v) < 1e-6 * max(1, abs(gp @ v))
    # query points: every coordinate (trilinear interpolation is smooth inside a cell)
    fd = np.zeros_like(x)
    for n in range(len(x)):
        for k in range(3):
            xp = x.copy()
            xp[n, k] += eps
            xm = x.copy()
            xm[n, k] -= eps
            fd[n, k] = ((f.evaluate(xp[n : n + 1], t, d) - f.evaluate(xm[n : n + 1], t, d)) @ g[n]).item() / (2 * eps)
    np.testing.assert_allclose(gx, fd, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("t_idx,d", [(1, +1.0), (1.6, -1.0), (2.999, +1.0)])
def test_backward_runs_agree_with_the_atomic_scatter(ti64, t_idx, d):
    """The CPU backward's per-run buffers (1, 2, 3 and 7 runs of points) give the gradient of
    the atomic scatter, and leave no residue behind: two backwards in a row add up exactly,
    including at fractional times that touch two frames' vertices."""
    from taichi_flow.engine import kernels
    from taichi_flow.units import time_feature

    frames = _frames(T=4, n=80)
    f = _field(frames)
    rng = np.random.default_rng(7)
    x = np.concatenate(frames)[rng.choice(320, 150, replace=False)] + rng.normal(0, 0.05, (150, 3))
    t = time_feature(t_idx, len(frames))
    g = rng.normal(size=x.shape)
    f.set_backward_runs(0)
    want_p, want_x = _run_backward(f, x, t, d, g)
    assert np.count_nonzero(want_p) > 20
    for runs in (1, 2, 3, 7):
        f.set_backward_runs(runs)
        gp, gx = _run_backward(f, x, t, d, g)
        np.testing.assert_allclose(gp, want_p, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(gx, want_x, rtol=1e-12, atol=1e-12)
        again, _ = _run_backward(f, x, t, d, g)  # the run buffers were folded and zeroed
        np.testing.assert_allclose(again, want_p, rtol=1e-12, atol=1e-12)
        # a backward left unfinished: zero_grad clears what the run buffers still hold
        f.reset_tape()
        xs = kernels.from_numpy(x)
        f.backward(f.forward(xs, t, d, kernels.ndarray(xs.shape)), kernels.from_numpy(g), None)
        f.zero_grad()
        assert not f.grads.to_numpy().any()
        again, _ = _run_backward(f, x, t, d, g)
        np.testing.assert_allclose(again, want_p, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="runs must be >= 0"):
        f.set_backward_runs(-1)


@pytest.mark.parametrize("runs", [0, 1, 2, 3])
def test_finish_backward_with_prior_is_the_fold_then_the_prior(ti64, runs):
    """The fused pass (fold the per-run buffers, add the touched frames' priors' gradient,
    return their value) equals the fold then those priors, and leaves the run buffers zeroed."""
    from taichi_flow.engine import kernels
    from taichi_flow.units import time_feature

    frames = _frames(T=4, n=80)
    f = _field(frames)
    f.set_backward_runs(runs)
    rng = np.random.default_rng(11)
    x = np.concatenate(frames)[rng.choice(320, 150, replace=False)]
    g = kernels.from_numpy(rng.normal(size=x.shape))
    xs = kernels.from_numpy(x)

    def backward():
        f.reset_tape()
        f.zero_grad()
        f.backward(f.forward(xs, time_feature(1.4, 4), 1.0, kernels.ndarray(xs.shape)), g, None)

    backward()
    f.finish_backward()
    o = f.options
    want_value = f._prior(o["smooth"], o["temporal"], o["decay"], p_range=f.touched_params())
    want = f.grads.to_numpy()
    assert want_value == pytest.approx(sum(_np_regularizer(f, [1, 2]).values()), rel=1e-10)  # t = 1.4: frames 1, 2
    for _ in range(2):  # the second time finds the buffers zeroed by the first
        backward()
        assert f.finish_backward(with_prior=True) == pytest.approx(want_value, rel=1e-12)
        np.testing.assert_allclose(f.grads.to_numpy(), want, rtol=1e-12, atol=1e-12)
    f.zero_grad()
    assert f.finish_backward(with_prior=True) == pytest.approx(want_value, rel=1e-12)  # nothing to fold
    g0 = _field(frames, smooth=0.0, temporal=0.0, decay=0.0)  # no prior: a plain fold, value 0
    g0.set_backward_runs(runs)
    g0.zero_grad()
    assert g0.finish_backward(with_prior=True) == 0.0


@pytest.mark.parametrize("t_idx", [1, 1.5, 3])
def test_step_prior_covers_the_touched_frames(ti64, t_idx):
    """finish_backward(with_prior=True) after evaluations at frame k (k and k + 1 at a
    fractional time) is the priors of those frames (NumPy statement), its gradient matches
    central differences of that statement in every parameter, and touched_params is their
    parameter range (the gradient is zero outside)."""
    from taichi_flow.engine import kernels
    from taichi_flow.units import time_feature

    frames = _frames(T=4, n=60)
    f = _field(frames)
    f.set_backward_runs(2)
    x = kernels.from_numpy(np.concatenate(frames)[:50])
    f.reset_tape()
    assert f.touched_params() == (0, 0)
    f.zero_grad()
    h = f.forward(x, time_feature(t_idx, 4), -1.0, kernels.ndarray(x.shape))
    f.backward(h, kernels.ndarray(x.shape), None)  # zero data gradient: the prior's alone
    value = f.finish_backward(with_prior=True)
    k0 = int(np.floor(t_idx))
    touched = [k0] if t_idx == k0 else [k0, k0 + 1]
    want = _np_regularizer(f, touched)
    assert value == pytest.approx(sum(want.values()), rel=1e-10)
    assert 0 < value < f.regularizer()  # the other frames' priors are left out
    lo, hi = f.touched_params()
    assert (lo, hi) == (f._frame_p[touched[0]], f._frame_p[touched[-1] + 1])
    f.zero_grad()
    f.reset_tape()
    f.backward(f.forward(x, time_feature(t_idx, 4), -1.0, kernels.ndarray(x.shape)), kernels.ndarray(x.shape), None)
    f.finish_backward(with_prior=True)
    grad = f.grads.to_numpy()
    assert not grad[:lo].any() and not grad[hi:].any() and np.abs(grad[lo:hi]).max() > 0
    p0 = f.params.to_numpy()
    rng = np.random.default_rng(2)
    for _ in range(2):  # exact quadratics: a large step has no truncation error
        v = rng.normal(size=p0.shape)
        vals = [sum(_np_regularizer(f, touched, p0 + sgn * 1e-2 * v).values()) for sgn in (+1, -1)]
        assert (vals[0] - vals[1]) / 2e-2 == pytest.approx(grad @ v, rel=1e-8)


def test_regularizer_values_and_gradients(ti64):
    frames = _frames(T=3, n=30)
    f = _field(frames)
    assert f.num_space_pairs > 0 and f.num_time_pairs > 0
    f.zero_grad()
    terms = f.regularizer_terms()
    want = _np_regularizer(f)
    for k in want:
        assert terms[k] == pytest.approx(want[k], rel=1e-10), k
    f.zero_grad()
    assert f.regularizer() == pytest.approx(sum(want.values()), rel=1e-10)
    # each prior's gradient against finite differences, alone (the others weighted 0)
    rng = np.random.default_rng(5)
    for name in ("smooth", "temporal", "decay"):
        g = _field(frames, **{k: (OPTS[k] if k == name else 0.0) for k in ("smooth", "temporal", "decay")})
        p0 = g.params.to_numpy()
        g.zero_grad()
        r0 = g.regularizer()
        assert r0 > 0
        grad = g.grads.to_numpy()
        v = rng.normal(size=p0.shape)
        # every prior is exactly quadratic in the parameters, so a central difference has no
        # truncation error at any step: a large step keeps the rounding of the values (which
        # reach ~1e7 with the gain squared) far below the tolerance
        eps = 1e-2
        vals = []
        for s in (+1, -1):
            g.load_params(p0 + s * eps * v)
            g.zero_grad()
            vals.append(g.regularizer())
        assert (vals[0] - vals[1]) / (2 * eps) == pytest.approx(grad @ v, rel=1e-7), name
        # and one coordinate with a large gradient
        i = int(np.argmax(np.abs(grad)))
        e = np.zeros_like(p0)
        e[i] = eps
        vals = []
        for s in (+1, -1):
            g.load_params(p0 + s * e)
            g.zero_grad()
            vals.append(g.regularizer())
        assert (vals[0] - vals[1]) / (2 * eps) == pytest.approx(grad[i], rel=1e-7), name


def test_regularizer_adds_into_grads(ti64):
    frames = _frames(T=2, n=20)
    f = _field(frames)
    f.grads.from_numpy(np.ones(f.num_params))
    f.regularizer()
    first = f.grads.to_numpy() - 1.0
    f.zero_grad()
    f.regularizer()
    np.testing.assert_allclose(first, f.grads.to_numpy(), atol=1e-12)


def test_outside_stored_cells_zero_flow_and_gradient(ti64):
    frames = _frames()
    f = _field(frames)
    far = np.array([[50.0, 50.0, 50.0], [-30.0, 1.0, 1.0], [1.0, 1.0, 400.0]])
    np.testing.assert_array_equal(f.evaluate(far, 0.0, 1.0), 0.0)
    gp, gx = _run_backward(f, far, 0.0, 1.0, np.ones_like(far))
    np.testing.assert_array_equal(gp, 0.0)
    np.testing.assert_array_equal(gx, 0.0)
    # continuity across the boundary: flow decays to 0 along a ray leaving the stored region
    ray = np.array([1.0, 1.0, 1.0]) + np.linspace(0, 8, 400)[:, None] * np.array([1.0, 0.0, 0.0])
    fl = f.evaluate(ray, 0.0, 1.0)
    assert np.abs(np.diff(fl, axis=0)).max() < 0.1 * max(np.abs(fl).max(), 1e-9) + 1e-12
    assert np.abs(fl[-1]).max() == 0.0 and np.abs(fl[0]).max() > 0.0


def test_memory_follows_occupied_cells_not_bounding_box(ti64):
    from taichi_flow.engine.fields.grid import GridField

    rng = np.random.default_rng(6)
    blob = rng.uniform(0, 1, (100, 3))
    near = GridField.from_config({"kind": "grid", **OPTS}, frames=[blob, np.concatenate([blob, blob + 2.0])])
    far = GridField.from_config({"kind": "grid", **OPTS}, frames=[blob, np.concatenate([blob, blob + 500.0])])
    # two blobs 500 units apart (a bounding box 250^3 times larger) cost the same as 2 units apart
    assert far.num_vertices <= near.num_vertices * 1.05


def test_state_rebuilds_the_same_field(ti64):
    from taichi_flow.engine.fields import make_field

    frames = _frames()
    f = _field(frames)
    st = {k: v for k, v in f.state().items()}
    g = make_field(f.config(), state={k: v for k, v in st.items() if k != "params"})
    g.load_params(st["params"])
    x = _queries(frames, 2, np.random.default_rng(7))
    np.testing.assert_array_equal(g.evaluate(x, 0.1, -1.0), f.evaluate(x, 0.1, -1.0))
    assert g.config() == f.config() and g.num_params == f.num_params


def test_bad_input_is_rejected(ti64):
    from taichi_flow.engine.fields.grid import GridField
    from taichi_flow.engine import kernels

    with pytest.raises(ValueError, match="frames"):
        GridField.from_config({"kind": "grid"})
    with pytest.raises(ValueError, match="unknown option"):
        GridField.from_config({"kind": "grid", "bogus": 1}, frames=_frames())
    with pytest.raises(ValueError, match="cells"):
        GridField.from_config({"kind": "grid", "cells": [0.0]}, frames=_frames())
    f = _field(_frames())
    with pytest.raises(ValueError, match="shape"):
        f.forward(kernels.ndarray((4, 3)), 0.0, 1.0, kernels.ndarray((5, 3)))
    with pytest.raises(ValueError, match="handle"):
        f.backward(3, kernels.ndarray((4, 3)))


# ---- a fit on a small synthetic recording ------------------------------------------------


class _Zero:
    def evaluate(self, x, t, d):
        return np.zeros_like(np.asarray(x, np.float64))


def test_grid_fit_reaches_dynamic_epe(ti32, small_recording, tmp_path):
    """Stated target: 150 steps (the loop's default lr, the field's default options) on 1,500
    points per frame take the dynamic EPE below 0.65x that of zero flow (measured: 4.2 mm against
    8.6 mm, ratio 0.49), and the saved run rebuilds the same field."""
    import capture
    from taichi_flow.fitting.loop import FitConfig, cap_points, fit
    from taichi_flow.runs.run import load_field
    from taichi_flow.store.folder import RunFolder

    seq = cap_points(capture.open(small_recording).to_sequence(), 1500, 0)
    cfg = FitConfig(preset="tabletop", field="grid", max_steps=150, progress=False, arch="cpu")
    res = fit(seq, cfg, out=str(tmp_path / "run"))
    epe0 = dynamic_epe(_Zero(), res.units, res.sequence, small_recording)
    epe = dynamic_epe(res.field, res.units, res.sequence, small_recording)
    assert epe < 0.65 * epe0, (epe, epe0)
    assert res.history["epoch_cost"][-1] < res.history["epoch_cost"][0]  # priors included: they start at 0
    field, units, _ = load_field(RunFolder(str(tmp_path / "run")))
    x = units.to_model(res.sequence.points[2])
    np.testing.assert_allclose(field.evaluate(x, 0.0, 1.0), res.field.evaluate(x, 0.0, 1.0), atol=1e-6)
