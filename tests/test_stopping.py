"""The plateau stopping rule: against cost sequences whose plateau is known,
and in a real fit, where it ends the fit by itself and moves through the coarse-to-fine stages."""

import math

import numpy as np
import pytest


def _first_stop(costs, P, tol):
    """The first check step (a multiple of P, >= 2P) at which the rule fires, as the fit loop runs it."""
    from taichi_flow.fitting.loop import plateau

    for n in range(2 * P, len(costs) + 1, P):
        if plateau(costs[:n], P, tol):
            return n
    return None


def test_exponential_decay_stops_where_the_closed_form_says():
    # c_k = 1 + A exp(-k / s): the mean over [a, a + P) has the closed form
    # 1 + A e^{-a/s} (1 - e^{-P/s}) / (P (1 - e^{-1/s})); the relative improvement between two
    # consecutive windows is then known exactly, so is the first check where it is under tol.
    A, s, P, tol = 10.0, 300.0, 100, 0.002
    k = np.arange(6000)
    costs = list(1 + A * np.exp(-k / s))
    g = (1 - math.exp(-P / s)) / (P * (1 - math.exp(-1 / s)))
    mean = lambda a: 1 + A * math.exp(-a / s) * g
    want = next(n for n in range(2 * P, 6001, P) if (mean(n - 2 * P) - mean(n - P)) < tol * mean(n - 2 * P))
    assert _first_stop(costs, P, tol) == want


def test_noisy_plateau_is_found_after_its_onset_not_before():
    # linear descent (4 % per 100 steps) until step S, then flat with noise (sigma 1 % of the
    # level): the rule must not fire during the descent and must fire within 2P of the onset.
    rng = np.random.default_rng(0)
    S, P, tol = 1700, 100, 0.002
    k = np.arange(5000)
    level = np.where(k < S, 2.0 - 0.0008 * k, 2.0 - 0.0008 * S)
    costs = list(level + 0.01 * level * rng.standard_normal(len(k)))
    n = _first_stop(costs, P, tol)
    assert n is not None and S <= n <= S + 2 * P, n


def test_a_rising_cost_counts_as_no_improvement_and_short_histories_never_stop():
    from taichi_flow.fitting.loop import plateau

    assert plateau(list(np.linspace(1, 2, 200)), 100, 0.002)
    assert not plateau([1.0] * 199, 100, 0.002)
    assert not plateau(list(np.linspace(2, 1, 200)), 100, 0.002)


def test_options_are_checked():
    from taichi_flow.fitting.loop import FitConfig

    with pytest.raises(ValueError, match="stop"):
        FitConfig(stop="never")
    with pytest.raises(ValueError, match="plateau_steps"):
        FitConfig(plateau_steps=0)
    with pytest.raises(ValueError, match="radii"):
        FitConfig(radii=[0.1, -1])


def test_a_grid_fit_stops_by_itself_and_walks_the_stages(ti32, small_recording):
    """A small grid fit with two coarse-to-fine stages ends by the plateau rule (not by its step
    cap), at a multiple of its plateau window, after visiting both radii in order."""
    import capture
    from taichi_flow.fitting.loop import FitConfig, cap_points, fit

    seq = cap_points(capture.open(small_recording).to_sequence(), 200, 0)
    cfg = FitConfig(
        field="grid",
        preset="tabletop",
        radii=[0.08, 0.04],
        plateau_steps=20,
        plateau_tol=0.01,
        max_steps=3000,
        progress=False,
        arch="cpu",
    )
    res = fit(seq, cfg)
    st = res.history["stages"]
    assert res.stop_reason == "converged" and res.steps < 3000
    assert [s["radius_m"] for s in st] == [0.08, 0.04]
    P = res.history["plateau_steps"]
    assert P % res.history["windows_per_epoch"] == 0 and P >= 20
    assert st[1]["step"] % P == 0 and (res.steps - st[1]["step"]) % P == 0
    assert st[1]["step"] >= 2 * P and res.steps - st[1]["step"] >= 2 * P
