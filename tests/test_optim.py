"""Adam and the gradient norm against NumPy statements of PyTorch's update (float64)."""

import math

import numpy as np
import pytest


@pytest.mark.parametrize("n", [1, 7, 1000, 100_003])
def test_grad_norm_matches_numpy_and_flags_non_finite(ti64, n):
    from taichi_flow.engine import kernels
    from taichi_flow.engine.optim import Adam

    g = np.random.default_rng(n).normal(size=n)
    opt = Adam(kernels.ndarray((n,)), kernels.from_numpy(g))
    assert opt.grad_norm() == pytest.approx(np.linalg.norm(g), rel=1e-12)
    for bad in (np.nan, np.inf):
        h = g.copy()
        h[n // 2] = bad
        opt.grads.from_numpy(h)
        assert not math.isfinite(opt.grad_norm())


@pytest.mark.parametrize("n", [3, 50, 1003])  # fewer than, and not a multiple of, the kernel's 8 lanes
def test_adam_steps_match_torch_formula(ti64, n):
    from taichi_flow.engine import kernels
    from taichi_flow.engine.optim import Adam

    rng = np.random.default_rng(0)
    p0 = rng.normal(size=n)
    p = kernels.from_numpy(p0)
    g = kernels.ndarray((n,))
    opt = Adam(p, g, lr=1e-2, weight_decay=0.1)
    want, m, v = p0.copy(), np.zeros(n), np.zeros(n)
    for t in range(1, 6):
        gt = rng.normal(size=n)
        g.from_numpy(gt)
        opt.step()
        gi = gt + 0.1 * want
        m = 0.9 * m + 0.1 * gi
        v = 0.999 * v + 0.001 * gi * gi
        want = want - 1e-2 / (1 - 0.9**t) * m / (np.sqrt(v) / math.sqrt(1 - 0.999**t) + 1e-8)
    np.testing.assert_allclose(p.to_numpy(), want, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("n", [5, 1003])
def test_adam_keep_and_zero_grad_change_nothing_else(ti64, n):
    """step(keep=K, zero_grad=True) makes the same update as step(), puts the weights from
    before it in K and leaves the gradient zero (the fit loop's last good weights)."""
    from taichi_flow.engine import kernels
    from taichi_flow.engine.optim import Adam

    rng = np.random.default_rng(1)
    p0 = rng.normal(size=n)
    plain = Adam(kernels.from_numpy(p0), kernels.ndarray((n,)), lr=1e-2)
    fused = Adam(kernels.from_numpy(p0), kernels.ndarray((n,)), lr=1e-2)
    keep = kernels.ndarray((n,))
    for _ in range(3):
        gt = rng.normal(size=n)
        plain.grads.from_numpy(gt)
        fused.grads.from_numpy(gt)
        before = fused.params.to_numpy()
        plain.step()
        fused.step(keep=keep, zero_grad=True)
        np.testing.assert_array_equal(keep.to_numpy(), before)
        assert not fused.grads.to_numpy().any()
        np.testing.assert_allclose(fused.params.to_numpy(), plain.params.to_numpy(), rtol=1e-15, atol=0)
        np.testing.assert_array_equal(plain.grads.to_numpy(), gt)  # the plain step leaves it
    with pytest.raises(ValueError, match="keep has shape"):
        fused.step(keep=kernels.ndarray((n + 1,)))


def test_adam_rows_update_only_those(ti64):
    """step(rows=(lo, hi)) is the plain update of that slice (moments included); the others
    keep weights, moments and gradient; grad_norm(rows) is the slice's norm."""
    from taichi_flow.engine import kernels
    from taichi_flow.engine.optim import Adam

    rng = np.random.default_rng(4)
    n, lo, hi = 1000, 126, 717
    p0 = rng.normal(size=n)
    full = Adam(kernels.from_numpy(p0), kernels.ndarray((n,)), lr=1e-2)
    part = Adam(kernels.from_numpy(p0[lo:hi].copy()), kernels.ndarray((hi - lo,)), lr=1e-2)
    keep = kernels.from_numpy(np.full(n, 5.0))
    for _ in range(3):
        gt = rng.normal(size=n)
        full.grads.from_numpy(gt)
        part.grads.from_numpy(gt[lo:hi].copy())
        assert full.grad_norm((lo, hi)) == pytest.approx(np.linalg.norm(gt[lo:hi]), rel=1e-12)
        before = full.params.to_numpy()
        full.step(keep=keep, zero_grad=True, rows=(lo, hi))
        part.step()
        after = full.params.to_numpy()
        np.testing.assert_allclose(after[lo:hi], part.params.to_numpy(), rtol=1e-15, atol=0)
        np.testing.assert_array_equal(after[:lo], p0[:lo])
        np.testing.assert_array_equal(after[hi:], p0[hi:])
        np.testing.assert_array_equal(keep.to_numpy()[lo:hi], before[lo:hi])
        assert (keep.to_numpy()[:lo] == 5.0).all() and (keep.to_numpy()[hi:] == 5.0).all()
        g_after = full.grads.to_numpy()
        assert not g_after[lo:hi].any()
        np.testing.assert_array_equal(g_after[:lo], gt[:lo])
    assert not full.m.to_numpy()[:lo].any() and not full.v.to_numpy()[hi:].any()
    for bad in ((5, 2), (-1, 3), (0, n + 1)):
        with pytest.raises(ValueError, match="outside"):
            full.step(rows=bad)
