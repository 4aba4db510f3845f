"""Adam and the gradient norm against NumPy statements of PyTorch's update (float64)."""
import math

import numpy as np
import pytest


@pytest.mark.parametrize("n", [1, 7, 1000, 100_003])
def test_grad_norm_matches_numpy_and_flags_non_finite(ti64, n):
    from taichi_flow import kernels
    from taichi_flow.optim import Adam
    g = np.random.default_rng(n).normal(size=n)
    opt = Adam(kernels.ndarray((n,)), kernels.from_numpy(g))
    assert opt.grad_norm() == pytest.approx(np.linalg.norm(g), rel=1e-12)
    for bad in (np.nan, np.inf):
        h = g.copy()
        h[n // 2] = bad
        opt.grads.from_numpy(h)
        assert not math.isfinite(opt.grad_norm())


def test_adam_steps_match_torch_formula(ti64):
    from taichi_flow import kernels
    from taichi_flow.optim import Adam
    rng = np.random.default_rng(0)
    p0 = rng.normal(size=50)
    p = kernels.from_numpy(p0)
    g = kernels.ndarray((50,))
    opt = Adam(p, g, lr=1e-2, weight_decay=0.1)
    want, m, v = p0.copy(), np.zeros(50), np.zeros(50)
    for t in range(1, 6):
        gt = rng.normal(size=50)
        g.from_numpy(gt)
        opt.step()
        gi = gt + 0.1 * want
        m = 0.9 * m + 0.1 * gi
        v = 0.999 * v + 0.001 * gi * gi
        want = want - 1e-2 / (1 - 0.9 ** t) * m / (np.sqrt(v) / math.sqrt(1 - 0.999 ** t) + 1e-8)
    np.testing.assert_allclose(p.to_numpy(), want, rtol=1e-12, atol=1e-14)
