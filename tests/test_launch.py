"""launch.fast: a kernel launched through the fast path computes what Taichi's own call does
(the oracle: the same kernel called through Taichi, and NumPy), for every argument kind it
handles, and anything else goes through Taichi's path."""

import numpy as np
import pytest
import taichi as ti

from taichi_flow.engine import kernels, launch


@launch.fast
@ti.kernel
def _axpy_sum(
    x: ti.types.ndarray(ndim=2), y: ti.types.ndarray(ndim=2), a: float, n: ti.i32, twice: ti.template()
) -> ti.f64:
    s = ti.f64(0.0)
    for i in range(n):
        for k in ti.static(range(3)):
            v = a * x[i, k] + y[i, k]
            if ti.static(twice):
                v *= 2.0
            y[i, k] = v
            s += ti.cast(v, ti.f64)
    return s


@launch.fast
@ti.kernel
def _moments(x: ti.types.ndarray(ndim=1), lo: ti.i32, hi: ti.i32) -> ti.types.vector(2, ti.f64):
    s = ti.f64(0.0)
    q = ti.f64(0.0)
    for i in range(lo, hi):
        v = ti.cast(x[i], ti.f64)
        s += v
        q += v * v
    return ti.Vector([s, q])


@launch.fast
@ti.kernel
def _count_up(c: ti.types.ndarray(ndim=1)):
    for i in range(c.shape[0]):
        c[i] += i


def _fast_on() -> bool:
    """Whether the fast path runs on the current arch (on CUDA only with
    TAICHI_FLOW_FAST_LAUNCH_CUDA=1: engine/launch.py); else every call is Taichi's."""
    from taichi.lang import impl

    return launch.enabled_on(impl.current_cfg().arch)


def _fresh(x, y):
    return kernels.from_numpy(x), kernels.from_numpy(y)


def test_fast_path_matches_taichi_path_and_numpy(ti64, monkeypatch):
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    for twice in (False, True):
        for a, n in ((0.5, 50), (-2.0, 17), (3, 0)):  # an int for a real argument, an empty range
            monkeypatch.setenv("TAICHI_FLOW_FAST_LAUNCH", "0")
            xs, ys = _fresh(x, y)
            want = _axpy_sum(xs, ys, a, n, twice)
            want_y = ys.to_numpy()
            monkeypatch.setenv("TAICHI_FLOW_FAST_LAUNCH", "1")
            for rep in range(3):  # the first call of a signature compiles through Taichi
                xs, ys = _fresh(x, y)
                before = _axpy_sum.fast_calls
                got = _axpy_sum(xs, ys, a, n, twice)
                assert got == want
                np.testing.assert_array_equal(ys.to_numpy(), want_y)
            assert _axpy_sum.fast_calls == before + (1 if _fast_on() else 0)
            ref = (a * x[:n] + y[:n]) * (2.0 if twice else 1.0)
            np.testing.assert_allclose(want_y[:n], ref, rtol=1e-14)
            np.testing.assert_array_equal(want_y[n:], y[n:])
            assert want == pytest.approx(ref.sum(), rel=1e-12)


def test_vector_return_and_no_return(ti64):
    v = np.arange(10.0)
    xs = kernels.from_numpy(v)
    for lo, hi in ((0, 10), (3, 7), (5, 5)):
        for rep in range(2):
            s, q = _moments(xs, lo, hi)
            assert (s, q) == (v[lo:hi].sum(), (v[lo:hi] ** 2).sum())
    c = kernels.ndarray((6,), dtype=ti.i32)
    for rep in range(3):
        assert _count_up(c) is None
    np.testing.assert_array_equal(c.to_numpy(), 3 * np.arange(6))
    assert _count_up.fast_calls >= (2 if _fast_on() else 0)


def test_other_calls_take_taichi_path(ti64):
    xs = kernels.from_numpy(np.arange(10.0))
    _moments(xs, 0, 10)
    n = _moments.fast_calls
    # keyword arguments, a NumPy integer, a NumPy array: Taichi's own checks and conversions
    assert _moments(xs, 0, hi=4)[0] == 6.0
    assert _moments(xs, np.int64(1), 3)[0] == 3.0
    assert _moments(np.arange(10.0), 0, 10)[0] == 45.0
    assert _moments.fast_calls == n
    # Taichi's errors stay Taichi's: a float for an integer argument
    with pytest.raises(Exception):
        _moments(xs, 0.5, 3)


def test_recompiles_after_reinit():
    """A new Taichi program (another precision) compiles the kernel again, not a stale one."""
    from taichi_flow.engine import runtime

    for fp in (32, 64, 32):
        runtime.init(arch="cpu", fp=fp)
        xs = kernels.from_numpy(np.arange(4.0))
        for rep in range(2):
            assert tuple(_moments(xs, 0, 4)) == (6.0, 14.0)


def test_an_instance_compiled_again_replaces_the_kept_one(ti64):
    """Taichi's own path compiling an instance again under the same key (another object) makes
    the kept entry stale: the next call goes through Taichi and keeps the new instance."""
    xs = kernels.from_numpy(np.arange(4.0))
    for rep in range(2):
        assert tuple(_moments(xs, 0, 4)) == (6.0, 14.0)
    sig, (key, kept) = next((s, e) for s, e in _moments._cache.items() if e[0] in _moments._prim.compiled_kernels)
    compiled = _moments._prim.compiled_kernels
    del compiled[key]
    assert tuple(_moments.kernel(xs, 0, 4)) == (6.0, 14.0)  # Taichi's path: compiled again
    assert compiled[key] is not kept
    n = _moments.fast_calls
    assert tuple(_moments(xs, 0, 4)) == (6.0, 14.0)
    assert _moments.fast_calls == n  # not launched from the stale entry
    assert _moments._cache[sig][1] is compiled[key]
    assert tuple(_moments(xs, 0, 4)) == (6.0, 14.0)
    assert _moments.fast_calls == n + (1 if _fast_on() else 0)  # the new one, fast again


def test_off_switch(ti64, monkeypatch):
    monkeypatch.setenv("TAICHI_FLOW_FAST_LAUNCH", "0")
    assert not launch.enabled()
    xs = kernels.from_numpy(np.arange(4.0))
    n = _moments.fast_calls
    for rep in range(3):
        _moments(xs, 0, 4)
    assert _moments.fast_calls == n
