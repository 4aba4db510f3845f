"""A short fit on a small synthetic recording measurably lowers the cost and the dynamic EPE
against the untrained field; --resume continues a stopped fit with the same result."""

import json
import os

import numpy as np
import pytest

from gt_helpers import dynamic_epe


def _sequence(path, n=400):
    import capture
    from taichi_flow.fitting.loop import cap_points

    return cap_points(capture.open(path).to_sequence(), n, 0)


def test_short_fit_lowers_cost_and_dynamic_epe(ti32, small_recording, tmp_path):
    from taichi_flow.engine.fields import make_field
    from taichi_flow.fitting.loop import FitConfig, fit
    from taichi_flow.units import Units

    seq = _sequence(small_recording)
    cfg = FitConfig(preset="tabletop", field="mlp", max_steps=60, progress=False, arch="cpu", depth=4)
    untrained = make_field(cfg.field_config(), seed=cfg.seed)
    units = Units(scale=35.0)
    epe0 = dynamic_epe(untrained, units, seq, small_recording)
    res = fit(seq, cfg, out=str(tmp_path / "run"))
    epe1 = dynamic_epe(res.field, res.units, res.sequence, small_recording)
    costs = res.history["epoch_cost"]
    assert len(costs) >= 10
    # Measured (60 steps, depth 4, 400 points/frame): epoch cost 24.5 -> 23.4 (most of it is the
    # Chamfer floor of depth noise, which no flow removes), dynamic EPE 26 mm -> ~11 mm.
    assert costs[-1] < 0.97 * costs[0], costs
    assert epe1 < 0.6 * epe0, (epe0, epe1)
    for name in ("config.json", "field.npz", "history.json", "sequence.npz", "checkpoint.npz"):
        assert os.path.exists(tmp_path / "run" / name)
    cfgj = json.load(open(tmp_path / "run" / "config.json"))
    assert cfgj["arch"] == "cpu" and cfgj["seed"] == 0


def test_resume_matches_uninterrupted(ti32, small_recording, tmp_path):
    from taichi_flow.fitting.loop import FitConfig, fit

    seq = _sequence(small_recording, 200)
    base = dict(preset="tabletop", field="mlp", progress=False, arch="cpu", depth=3, width=32, checkpoint_every=1)
    full = fit(seq, FitConfig(max_steps=14, **base), out=str(tmp_path / "a"))
    # "killed" after 5 steps (mid-epoch: 2 windows per epoch at 6 frames), then resumed to 14
    fit(seq, FitConfig(max_steps=5, **base), out=str(tmp_path / "b"))
    resumed = fit(seq, FitConfig(max_steps=14, **base), out=str(tmp_path / "b"), resume=True)
    assert resumed.steps == full.steps == 14
    np.testing.assert_allclose(resumed.history["step_cost"], full.history["step_cost"], rtol=1e-5)
    np.testing.assert_allclose(resumed.field.params.to_numpy(), full.field.params.to_numpy(), rtol=1e-4, atol=1e-7)
    assert resumed.best_epoch == full.best_epoch


def test_existing_run_is_not_overwritten(ti32, small_recording, tmp_path):
    from taichi_flow.fitting.loop import FitConfig, FitError, fit

    seq = _sequence(small_recording, 100)
    out = tmp_path / "run"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    with pytest.raises(FitError, match="not empty"):
        fit(
            seq, FitConfig(preset="tabletop", field="mlp", max_steps=1, progress=False, depth=2, width=16), out=str(out)
        )
    assert os.listdir(out) == ["keep.txt"]


def test_grid_divergence_restores_the_last_good_weights(ti32, small_recording):
    """The grid field's updates touch only their window's frames; a fit that diverges at its
    second step (before any epoch ends) ends on the weights that gave the first step's good
    cost: the initial zero flow."""
    from taichi_flow.fitting.loop import FitConfig, fit

    seq = _sequence(small_recording, 100)
    seen = []
    res = fit(
        seq,
        FitConfig(preset="tabletop", max_steps=50, lr=1e3, progress=False, field="grid", divergence_cost=1e4),
        callback=lambda step, field, info: seen.append(field.params.to_numpy()) and False,
    )
    assert res.stop_reason == "diverged" and res.steps == 1 and res.best_epoch < 0
    assert np.abs(seen[0]).max() > 100  # the update that made the next cost diverge
    assert not res.field.params.to_numpy().any()


def test_nan_stops_with_last_good_weights(ti32, small_recording):
    from taichi_flow.fitting.loop import FitConfig, fit

    seq = _sequence(small_recording, 100)
    # a learning rate this large blows the weights up within a few steps
    res = fit(
        seq,
        FitConfig(
            preset="tabletop",
            field="mlp",
            max_steps=200,
            lr=1e6,
            progress=False,
            depth=2,
            width=16,
            divergence_cost=1e4,
        ),
    )
    assert res.stop_reason in ("nan", "diverged")
    assert np.all(np.isfinite(res.field.params.to_numpy()))
    assert "error" in res.history
