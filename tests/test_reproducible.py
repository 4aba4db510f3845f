"""A grid fit is reproducible on a given thread count. Two fits with one seed
on two CPU threads give the same parameters and cost curve bit for bit (the same kernels on
the same machine: the Chamfer's Y -> X gradients and the grid's per-thread buffers are folded
in a fixed order, chamfer.SCATTERS / GridField.set_backward_runs). One thread against two:
equal to rounding only (the grid backward's runs are one per thread, so the per-parameter sums
are grouped differently; measured 8e-6 of the largest parameter after 30 steps), stated here
as 1e-3 relative on the cost curve and 1e-3 of the largest parameter."""

import numpy as np

STEPS = 30


def _fit(seq, threads):
    from taichi_flow.engine import runtime
    from taichi_flow.fitting.loop import FitConfig, fit

    runtime.init(arch="cpu", fp=32, threads=threads, paths="cpu")
    res = fit(seq, FitConfig(preset="tabletop", field="grid", max_steps=STEPS, progress=False, arch="auto", seed=0))
    return res.field.params.to_numpy(), np.array(res.history["step_cost"])


def test_grid_fit_is_bit_identical_on_two_threads_and_close_on_one(small_recording):
    import capture
    from taichi_flow.fitting.loop import cap_points

    seq = cap_points(capture.open(small_recording).to_sequence(), 1500, 0)
    p_a, c_a = _fit(seq, 2)
    p_b, c_b = _fit(seq, 2)
    assert len(c_a) == STEPS and c_a[-1] < c_a[0]
    np.testing.assert_array_equal(c_a, c_b)  # same kernels, same machine: bit for bit
    np.testing.assert_array_equal(p_a, p_b)
    p_1, c_1 = _fit(seq, 1)
    np.testing.assert_allclose(c_1, c_a, rtol=1e-3)
    np.testing.assert_allclose(p_1, p_a, rtol=0, atol=1e-3 * np.abs(p_a).max())
