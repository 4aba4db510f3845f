"""The GPU's kernel paths, compiled and run by the CPU backend (``runtime.init(paths="gpu")``):
the Chamfer's atomic scatter and parallel grid build, the grid field's atomic backward, the
MLP's gpu layout, parallel point-wise loops and Adam's parallel norm, each against the NumPy
oracles and the CPU's paths; ``launch.fast``'s argument setting against Taichi's own launch
for every argument kind the package uses; ``--arch cuda`` without a GPU.

Tolerances: in float64 the two paths add the same terms in other orders, so they agree to
~1e-12 relative (stated per test); the float32 fit's cost curves agree to 1e-4 relative over
its steps (the rounding of a different summation order, ~1e-7 per step, grows through Adam).
"""

import logging

import numpy as np
import pytest
import taichi as ti

from conftest import _ARCH

from oracle_eulerflow import mlp_layers, window_cost as oracle_cost


def _init(fp, paths):
    from taichi_flow.engine import runtime

    return runtime.init(arch=_ARCH[0], fp=fp, paths=paths)


@pytest.fixture
def gpu64():
    """Taichi in float64 with every "auto" strategy the GPU's."""
    return _init(64, "gpu")


@pytest.fixture
def gpu32():
    return _init(32, "gpu")


# ---- the option selects every GPU strategy ---------------------------------------------------


def test_paths_gpu_selects_every_gpu_strategy(gpu64):
    from taichi_flow.engine import chamfer, kernels, runtime
    from taichi_flow.engine.fields.grid import GridField
    from taichi_flow.engine.fields.mlp import MLPField
    from taichi_flow.engine.optim import Adam

    assert runtime.gpu_paths() and runtime.info()["paths"] == "gpu"
    assert MLPField(depth=2, width=8).layout == "gpu"
    f = GridField.from_config({"kind": "grid", "cells": [1.0]}, frames=[np.zeros((4, 3)), np.ones((4, 3))])
    assert f._chunks == 0  # the atomic scatter
    stack = chamfer.PointStack([np.zeros((3, 3))])
    assert chamfer.ChamferBatch(stack).fold is False  # atomic
    assert chamfer._serial_build(10) is False  # the parallel passes
    assert kernels.serial_pointwise() is False
    assert Adam(f.params, f.grads)._runs == 0
    with pytest.raises(ValueError, match="paths"):
        runtime.init(arch="cpu", fp=64, paths="tpu")
    with pytest.raises(ValueError, match="scatter"):
        chamfer.ChamferBatch(stack, scatter="bogus")
    with pytest.raises(ValueError, match="build"):
        chamfer.PointGrid(build="bogus")


# ---- the window cost and its gradient --------------------------------------------------------


@pytest.mark.parametrize("T,a", [(5, 0), (6, 1)])
def test_window_cost_and_gradient_on_gpu_paths(gpu64, T, a):
    """The MLP (gpu layout) window cost with the atomic Chamfer, the parallel builds and the
    parallel point-wise loops == the NumPy statement (rel 1e-6, test_objective.py's), and its
    gradient == central differences (test_objective.py's check)."""
    from test_objective import _fd_check, _setup

    field, obj, P = _setup(T)
    assert field.layout == "gpu" and not obj.chamfer.fold
    layers = mlp_layers(field.params.to_numpy(), 3, 16)
    field.reset_tape()
    assert obj.window_cost(a, backward=False) == pytest.approx(oracle_cost(layers, P, a), rel=1e-6)
    _fd_check(field, obj, a)


def test_grid_window_atomic_scatter_matches_runs_and_differences(gpu64):
    """The grid field with the atomic scatter (runs = 0) on the GPU paths: its window gradient
    == central differences, and == the CPU's per-run buffers (runs = 2) to 1e-12 relative (the
    same terms, added in another order)."""
    from test_objective import _fd_check, _grid_setup

    field, obj = _grid_setup(5, 0)
    _fd_check(field, obj, 0)
    field.reset_tape()
    field.zero_grad()
    c0 = obj.window_cost(0, backward=True)
    g0 = field.grads.to_numpy().copy()
    field.set_backward_runs(2)
    field.reset_tape()
    field.zero_grad()
    c2 = obj.window_cost(0, backward=True)
    field.finish_backward()
    assert c2 == pytest.approx(c0, rel=1e-12)
    np.testing.assert_allclose(field.grads.to_numpy(), g0, rtol=1e-12, atol=1e-12 * np.abs(g0).max())


@pytest.mark.parametrize("t_idx,d", [(1.6, -1.0)])
def test_grid_forward_and_atomic_backward(gpu64, t_idx, d):
    """GridField.evaluate on the GPU paths == the NumPy interpolation (test_field_grid's
    oracle), and the atomic backward's parameter and input gradients == central differences of
    <g, f(x)> (parameters: the 6 largest entries and a random direction; x: a random
    direction)."""
    from test_field_grid import _field, _frames, _oracle, _queries, _run_backward
    from taichi_flow.units import time_feature

    frames = _frames()
    f = _field(frames)
    assert f._chunks == 0
    rng = np.random.default_rng(4)
    x = _queries(frames, 1, rng, 20)
    t = time_feature(t_idx, len(frames))
    np.testing.assert_allclose(f.evaluate(x, t, d), _oracle(f, x, t, d), rtol=1e-10, atol=1e-12)
    g = rng.normal(size=x.shape)
    gp, gx = _run_backward(f, x, t, d, g)
    assert np.count_nonzero(gp) > 20
    C = lambda p=None, xx=x: float((f.evaluate(xx, t, d) * g).sum())  # noqa: E731
    p0 = f.params.to_numpy().copy()
    eps = 1e-6
    dirs = [np.eye(len(p0))[i] for i in np.argsort(-np.abs(gp))[:6]] + [rng.normal(size=p0.shape)]
    for v in dirs:
        f.load_params(p0 + eps * v)
        cp = C()
        f.load_params(p0 - eps * v)
        cm = C()
        f.load_params(p0)
        assert (cp - cm) / (2 * eps) == pytest.approx(gp @ v, rel=1e-6, abs=1e-7)
    u = rng.normal(size=x.shape)
    fd = (C(xx=x + eps * u) - C(xx=x - eps * u)) / (2 * eps)
    assert float((gx * u).sum()) == pytest.approx(fd, rel=1e-6, abs=1e-7)


# ---- the parallel grid build against the serial one ------------------------------------------


def test_parallel_build_equals_serial_build_and_kdtree(gpu64):
    """PointGrid with the parallel passes (CUDA's) and the serial one (the CPU's): the same
    bucket offsets (integers: exact), the same points in each bucket (their order inside a
    bucket may differ), the same nearest indices (exact) and distances (1e-12), and cKDTree's
    answers (test_grid.py's check)."""
    from test_grid import check_against_kdtree, grid_nearest, nd
    from taichi_flow.engine.chamfer import PointGrid

    rng = np.random.default_rng(7)
    P = rng.uniform(-6, 6, (3000, 3))
    Q = P[rng.integers(0, 3000, 800)] + rng.normal(0, 0.8, (800, 3))
    grids = {b: PointGrid(2.0, build=b).build(nd(P)) for b in ("serial", "parallel")}
    s, p = grids["serial"], grids["parallel"]
    n, nb = s.num_points, s._nbuckets
    st = s.start.to_numpy()[: nb + 1]
    np.testing.assert_array_equal(p.start.to_numpy()[: nb + 1], st)
    si, pi = s.sidx.to_numpy()[:n], p.sidx.to_numpy()[:n]
    for b in np.flatnonzero(np.diff(st)):
        assert sorted(si[st[b] : st[b + 1]]) == sorted(pi[st[b] : st[b + 1]])
    (ds, is_), (dp, ip) = grid_nearest(s, Q), grid_nearest(p, Q)
    np.testing.assert_array_equal(ip, is_)
    np.testing.assert_allclose(dp, ds, rtol=1e-12)
    check_against_kdtree(P, Q, 2.0, grid=PointGrid(2.0, build="parallel"))


@pytest.mark.parametrize("scatter,build", [("atomic", "parallel"), ("fold", "parallel"), ("atomic", "serial")])
def test_chamfer_batch_strategies_match_numpy(gpu64, scatter, build):
    """ChamferBatch's value and gradient with each scatter and build == NumPy's per pair
    (test_grid.py's np_chamfer; 1e-12 / 1e-10 as there)."""
    from test_grid import np_chamfer
    from taichi_flow.engine import kernels
    from taichi_flow.engine.chamfer import ChamferBatch, PointStack

    rng = np.random.default_rng(11)
    clouds = [rng.uniform(-3, 3, (n, 3)) for n in (120, 90)]
    xs = [clouds[0][:100] + rng.normal(0, 0.3, (100, 3)), clouds[1] + rng.normal(0, 0.2, (90, 3))]
    stack = PointStack(clouds, 2.0)
    batch = ChamferBatch(stack, scatter=scatter, build=build)
    table = batch.table([(0, 100, 0, 1.0, 0.0), (100, 90, 1, 2.0, 1.0)])
    X = np.concatenate(xs)
    G = kernels.ndarray(X.shape)
    tot, tagged = batch.run(kernels.from_numpy(X), table, G)
    v0, gf0, gr0, _ = np_chamfer(xs[0], clouds[0])
    v1, gf1, gr1, _ = np_chamfer(xs[1], clouds[1])
    assert tot == pytest.approx(v0 + v1, rel=1e-12) and tagged == pytest.approx(v1, rel=1e-12)
    np.testing.assert_allclose(G.to_numpy(), np.concatenate([gf0 + gr0, 2 * (gf1 + gr1)]), rtol=1e-10, atol=1e-14)


# ---- Adam over windows -------------------------------------------------------------------------


def test_adam_over_windows_gpu_norm(gpu64):
    """Adam over alternating windows of parameters (rows = a window's frames, the grid's lazy
    update) with the parallel norm (the GPU's, norm_runs = 0) and the CPU's runs: the norms ==
    NumPy's (1e-12), the updates == a NumPy statement of PyTorch's Adam on the window's rows
    (1e-12; the other rows untouched, bit for bit)."""
    from taichi_flow.engine import kernels
    from taichi_flow.engine.optim import Adam

    rng = np.random.default_rng(2)
    n = 2000
    windows = [(0, 700), (500, 1300), (1200, 2000)]
    p0 = rng.normal(size=n)
    opts = [Adam(kernels.from_numpy(p0), kernels.ndarray((n,)), lr=1e-2, norm_runs=r) for r in (0, 3)]
    assert opts[0]._runs == 0 and opts[1]._runs == 3
    P, M, V = p0.copy(), np.zeros(n), np.zeros(n)
    b1, b2, eps, lr = 0.9, 0.999, 1e-8, 1e-2
    for t in range(1, 7):
        lo, hi = windows[t % 3]
        g = np.zeros(n)
        g[lo:hi] = rng.normal(size=hi - lo)
        s = slice(lo, hi)
        M[s] = b1 * M[s] + (1 - b1) * g[s]
        V[s] = b2 * V[s] + (1 - b2) * g[s] ** 2
        P[s] -= lr / (1 - b1**t) * M[s] / (np.sqrt(V[s]) / np.sqrt(1 - b2**t) + eps)
        out = np.ones(n, bool)
        out[s] = False
        for o in opts:
            o.grads.from_numpy(g)
            assert o.grad_norm((lo, hi)) == pytest.approx(np.linalg.norm(g), rel=1e-12)
            before = o.params.to_numpy()
            o.step(rows=(lo, hi))
            got = o.params.to_numpy()
            np.testing.assert_allclose(got, P, rtol=1e-12)
            np.testing.assert_array_equal(got[out], before[out])  # the other windows' rows: untouched


# ---- a short fit: the same cost curve ---------------------------------------------------------


def _short_fit(field, seq):
    from taichi_flow.fitting.loop import FitConfig, fit

    kw = dict(depth=2, width=16) if field == "mlp" else {}
    res = fit(
        seq,
        FitConfig(
            preset="tabletop",
            field=field,
            max_steps=12,
            progress=False,
            arch="auto",
            lr=1e-3 if field == "mlp" else 8e-5,
            **kw,
        ),
    )
    return np.array(res.history["step_cost"])


@pytest.mark.parametrize("field", ["grid"])
def test_short_fit_same_cost_curve_on_both_paths(small_recording, field):
    """12 steps of a float32 grid fit on the CPU's paths and on the GPU's (atomic grid
    backward, atomic Chamfer, parallel builds and loops): the same cost curve to 1e-4 relative
    (see the module docstring), and the curve moves (so the check can fail). (The MLP's gpu
    layout: the window test above and tests/test_field_mlp.py.)"""
    import capture
    from taichi_flow.fitting.loop import cap_points

    seq = cap_points(capture.open(small_recording).to_sequence(), 300, 0)
    _init(32, "cpu")
    cpu = _short_fit(field, seq)
    _init(32, "gpu")
    gpu = _short_fit(field, seq)
    assert len(cpu) == len(gpu) == 12
    np.testing.assert_allclose(gpu, cpu, rtol=1e-4)
    assert abs(cpu[-1] - cpu[0]) > 1e-3 * abs(cpu[0])


# ---- launch.fast under the launch rules ---------------------------------------------------------


@ti.kernel
def _every_kind(
    a: ti.types.ndarray(ndim=2),
    b: ti.types.ndarray(ndim=1),
    c: ti.types.ndarray(ndim=1),
    x: float,
    n: ti.i32,
    k: ti.i64,
    flag: ti.template(),
    scale: ti.template(),
) -> ti.f64:
    """Every argument kind the package's fast kernels take: real ndarrays (2-D), i32 and i64
    ndarrays (1-D), a real scalar, i32 and i64 scalars, templates; a scalar return."""
    s = ti.f64(0.0)
    for i in range(n):
        v = a[i, 0] * x + ti.cast(b[i], float) + ti.cast(c[i] * k, float)
        if ti.static(flag):
            v *= scale
        a[i, 1] = v
        s += ti.cast(v, ti.f64)
    return s


class _Recorder:
    """A launch context that records every set_arg_* call and passes it on to the real one."""

    def __init__(self, ctx):
        self._ctx, self.calls = ctx, []

    def __getattr__(self, name):
        real = getattr(self._ctx, name)
        if not name.startswith("set_arg"):
            return real

        def rec(idx, *vals):
            self.calls.append((name, tuple(idx), tuple(id(v) if not isinstance(v, (int, float)) else v for v in vals)))
            return real(idx, *vals)

        return rec


class _Kern:
    """The compiled kernel with a recording make_launch_context (for Taichi's launch_kernel)."""

    def __init__(self, kern):
        self.kern, self.recorder = kern, None

    def make_launch_context(self):
        self.recorder = _Recorder(self.kern.make_launch_context())
        return self.recorder


def _calls_both_ways(fk, args):
    """(Taichi's launch_kernel's set_arg calls, launch.set_args's) for args of FastKernel fk."""
    from taichi_flow.engine import launch

    prim = fk._prim
    key = prim.ensure_compiled(*args)
    kern = prim.compiled_kernels[key]
    probe = _Kern(kern)
    try:  # Taichi sets every argument, then hands the compiled kernel to the program, which
        prim.launch_kernel(probe, *args)  # refuses the probe: the arguments are what we compare
    except Exception:  # noqa: BLE001
        pass
    ours = _Recorder(kern.make_launch_context())
    launch.set_args(ours, fk._kinds, args)
    return probe.recorder.calls, ours.calls


def test_fast_launch_sets_what_taichis_launch_sets(gpu32):
    """For every argument kind the package uses, and for the package's own hot kernels (Adam,
    the row helpers, the grid backward), launch.set_args makes the same set_arg calls (kind,
    slot, value or the same ndarray allocation) as Taichi 1.7's Kernel.launch_kernel, and the
    kernel computes the same result through either path."""
    from taichi_flow.engine import kernels, launch, optim

    fk = launch.fast(_every_kind)
    rng = np.random.default_rng(0)
    A = rng.normal(size=(20, 2)).astype(np.float32)
    B = rng.integers(-5, 5, 20).astype(np.int32)
    C = rng.integers(-5, 5, 20).astype(np.int64)

    def args(flag):
        return (
            kernels.from_numpy(A),
            kernels.from_numpy(B, ti.i32),
            kernels.from_numpy(C, ti.i64),
            0.5,
            17,
            3,
            flag,
            2.0,
        )

    for flag in (False, True):
        a = args(flag)
        taichi_calls, our_calls = _calls_both_ways(fk, a)
        assert taichi_calls == our_calls and len(our_calls) == 6
        want = _every_kind(*args(flag))  # Taichi's path
        for _ in range(2):  # the first call compiles through Taichi, the second is fast
            b = args(flag)
            assert fk(*b) == pytest.approx(want, rel=1e-6)
        from taichi.lang import impl

        assert fk.fast_calls >= (1 if launch.enabled_on(impl.current_cfg().arch) else 0)
        ref = (A[:17, 0] * 0.5 + B[:17] + C[:17] * 3) * (2.0 if flag else 1.0)
        np.testing.assert_allclose(b[0].to_numpy()[:17, 1], ref, rtol=1e-6)
    n = 37
    p, g, m, v, keep = (kernels.from_numpy(rng.normal(size=n)) for _ in range(5))
    adam_args = (p, g, m, v, keep, 1e-2, 0.9, 0.999, 1e-8, 0.1, 0.03, 0.0, 3, 30, True, False)
    taichi_calls, our_calls = _calls_both_ways(optim._adam_step, adam_args)
    assert taichi_calls == our_calls and len(our_calls) == 14
    X = kernels.from_numpy(rng.normal(size=(10, 3)))
    taichi_calls, our_calls = _calls_both_ways(kernels.add_rows, (X, 1, X, 2, X, 0, 5))
    assert taichi_calls == our_calls and len(our_calls) == 7


def test_every_fast_kernel_takes_only_the_compared_kinds(gpu32):
    """Every ``launch.fast`` kernel of the engine's modules (module level, and the grid's kernel
    factories' for their usual arguments) takes only templates, ndarrays, real and signed int
    scalars: the kinds the test above compares with Taichi's launch."""
    import importlib
    import pkgutil
    import taichi_flow.engine as eng
    from taichi_flow.engine import launch
    from taichi_flow.engine.fields import grid_kernels

    found = []
    for m in pkgutil.walk_packages(eng.__path__, "taichi_flow.engine."):
        mod = importlib.import_module(m.name)
        found += [v for v in vars(mod).values() if isinstance(v, launch.FastKernel)]
    found += [
        grid_kernels.make_backward(3, 0),
        grid_kernels.make_backward(3, 2, True),
        grid_kernels.make_fold(2),
        grid_kernels.make_prior(1),
        grid_kernels.make_forward(True, 3, True, True, True),
        grid_kernels.make_forward_static(3, True),
    ]
    assert len(found) >= 10
    bad = [k.__name__ for k in found if k._kinds is None]
    assert not bad, bad


def test_fast_launch_steps_aside_on_cuda(monkeypatch):
    """On CUDA the fast path is off unless TAICHI_FLOW_FAST_LAUNCH_CUDA=1 (a device check has to
    show it right first); on the CPU it is on."""
    from taichi_flow.engine import launch

    monkeypatch.delenv("TAICHI_FLOW_FAST_LAUNCH_CUDA", raising=False)
    monkeypatch.delenv("TAICHI_FLOW_FAST_LAUNCH", raising=False)
    assert launch.enabled_on(ti.cpu) and not launch.enabled_on(ti.cuda)
    monkeypatch.setenv("TAICHI_FLOW_FAST_LAUNCH_CUDA", "1")
    assert launch.enabled_on(ti.cuda)
    monkeypatch.setenv("TAICHI_FLOW_FAST_LAUNCH", "0")
    assert not launch.enabled_on(ti.cpu) and not launch.enabled_on(ti.cuda)


# ---- --arch cuda without a GPU; --arch auto falls back -------------------------------------------


def test_arch_cuda_without_gpu_is_an_error_and_auto_falls_back(monkeypatch, caplog, tmp_path, capsys):
    """With no usable GPU (the machine's driver says so, or TAICHI_FLOW_NO_CUDA=1 on a GPU
    machine) runtime.init("cuda") raises a one-line DeviceUnavailable and leaves the runtime as
    it was; the CLI's fit exits 2 with one line on stderr and writes nothing; "auto" runs on
    the CPU and logs one line saying so."""
    from taichi_flow.app import cli
    from taichi_flow.engine import runtime

    monkeypatch.setenv("TAICHI_FLOW_NO_CUDA", "1")
    before = runtime.init(arch="cpu", fp=32, paths="cpu")
    with pytest.raises(runtime.DeviceUnavailable) as e:
        runtime.init(arch="cuda", fp=32)
    assert "--arch cuda" in str(e.value) and "\n" not in str(e.value)
    assert runtime.info() == before
    out = tmp_path / "run"
    rc = cli.main(["fit", str(tmp_path / "no-such-recording"), "--out", str(out), "--arch", "cuda"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--arch cuda" in err[0] and "no usable CUDA GPU" in err[0], err
    assert not out.exists()
    with caplog.at_level(logging.INFO, logger="taichi_flow"):
        info = runtime.init(arch="auto", fp=32, paths="cpu", threads=1)  # a new setting: a real init
    assert info["arch"] == "cpu"
    msgs = [r.getMessage() for r in caplog.records if "--arch auto" in r.getMessage()]
    assert len(msgs) == 1 and "running on the CPU" in msgs[0]
