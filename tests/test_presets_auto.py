"""--preset auto: the sensor kind from the input, the motion settings from the
data, and a fast mover that the old fixed tabletop settings miss, scored against the renderer's
exact ground truth."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def fast_ball(tmp_path_factory):
    """The ball alone at 7.5 fps: 5 cm/frame, more than the tabletop truncation radius (4 cm)."""
    from capture import synthetic

    return synthetic.render(
        tmp_path_factory.mktemp("fast") / "rec",
        frames=3,
        fps=7.5,
        width=160,
        height=120,
        seed=0,
        noise=0.0,
        objects=("ball",),
    )


def _ball_epe(res, rec):
    """Mean EPE (m) of the forward flow at the fitted ball points (label 4), from gt/."""
    from taichi_flow.units import time_feature

    s, u, errs = res.sequence, res.units, []
    for i in range(len(s) - 1):
        r, c = s.pixels[i][:, 0], s.pixels[i][:, 1]
        g = np.load(os.path.join(rec, "gt", f"flow_{i:06d}.npy"))[r, c]
        ball = np.load(os.path.join(rec, "gt", f"label_{i:06d}.npy"))[r, c] == 4
        pred = res.field.evaluate(u.to_model(s.points[i][ball]), time_feature(i, len(s)), +1.0) / u.scale
        errs.append(np.linalg.norm(pred - g[ball], axis=1))
    e = np.concatenate(errs)
    assert len(e) >= 20  # enough ball points to mean something
    return float(e.mean())


def test_auto_fits_a_fast_ball_that_the_fixed_tabletop_settings_miss(ti32, fast_ball):
    import capture
    from taichi_flow.fitting import presets
    from taichi_flow.fitting.loop import FitConfig, fit

    rec = capture.open(fast_ball)
    common = dict(field="grid", progress=False, arch="cpu", max_steps=300)
    old = fit(rec.to_sequence(), FitConfig(preset="tabletop", **common))
    new = fit(rec.to_sequence(**presets.auto_preprocess(rec.is_rgbd)), FitConfig(preset="auto", **common))
    assert new.config.preset == "tabletop" and new.config.auto["plane_removed"]
    e_old, e_new = _ball_epe(old, fast_ball), _ball_epe(new, fast_ball)
    # the bound: 12 mm (zero flow: 50 mm). Measured (300 steps): old 18 mm (the ball's next-frame
    # neighbours are table points), auto 6.6 mm
    assert e_new < 0.012, (e_old, e_new)
    assert e_old > 0.015, (e_old, e_new)


def test_sensor_kind_and_the_recorded_choice(fast_ball):
    import capture
    from capture.sequence import Sequence
    from taichi_flow.fitting import presets
    from taichi_flow.fitting.loop import FitConfig, resolve

    seq = capture.open(fast_ball).to_sequence()
    assert presets.sensor_kind(seq) == "tabletop"
    cloud = Sequence(points=[p * 30 for p in seq.points], times=seq.times)  # no pixels, no intrinsics
    assert presets.sensor_kind(cloud) == "lidar"
    cfg = resolve(FitConfig(preset="auto", field="auto"), seq)
    assert cfg.resolved and cfg.field == presets.PRESETS["tabletop"].fit_field
    b = cfg.auto["motion_m_per_frame"]["bound"]
    assert 0.025 <= b <= 0.052  # the ball's 5 cm/frame, read as a nearest-neighbour lower bound
    assert cfg.radii[0] == pytest.approx(min(2 * b, presets.PRESETS["tabletop"].motion["max_radius"]))
    assert cfg.radii[-1] == pytest.approx(np.sqrt(2.0) / 35.0)
    lidar = resolve(FitConfig(preset="auto"), cloud)
    assert lidar.preset == "lidar" and lidar.model_scale == 1.0
    assert resolve(cfg, seq) is cfg  # nothing left on auto: unchanged


@pytest.mark.slow
def test_plain_cli_fit_prints_and_records_its_choices(tmp_path):
    """`taichi-flow fit REC --out RUN` with no options: the chosen preset, field and motion
    settings on stderr and in config.json; the fit ends by itself."""
    from capture import synthetic

    rec = synthetic.render(tmp_path / "rec", frames=4, width=160, height=120, seed=1)
    env = {**os.environ, "PYTHONPATH": ROOT}
    r = subprocess.run(
        [sys.executable, "-m", "taichi_flow.app.cli", "-q", "fit", rec, "--out", str(tmp_path / "run"), "--no-rrd"],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert "preset tabletop" in r.stderr and "field grid" in r.stderr and "motion estimate" in r.stderr
    assert "stopped by converged" in r.stdout
    cfg = json.load(open(tmp_path / "run" / "config.json"))
    assert cfg["fit"]["preset"] == "tabletop" and cfg["fit"]["field"] == "grid"
    assert cfg["fit"]["auto"]["plane_removed"] and cfg["fit"]["radii"] == cfg["fit"]["auto"]["radii_m"]
