"""Each example in examples/ runs, as a user would run it, on a small synthetic recording."""

import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_example(name, *args):
    env = {**os.environ, "PYTHONPATH": ROOT}
    r = subprocess.run(
        [sys.executable, os.path.join(ROOT, "examples", name), *map(str, args)],
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return r.stdout


@pytest.fixture(scope="module")
def example_run(tmp_path_factory):
    from capture import synthetic

    d = tmp_path_factory.mktemp("ex")
    rec = synthetic.render(str(d / "rec"), frames=6, width=160, height=120, seed=1)
    out = run_example("fit_tabletop.py", rec, d / "run", "--max-steps", 20, "--points", 300)  # bounded by steps
    assert "steps" in out
    return rec, d / "run"


def test_fit_tabletop_example(example_run):
    rec, run = example_run
    for name in ("flow.npz", "tracks.npz", "recording.rrd"):
        assert (run / name).exists()


def test_track_deformable_example(example_run):
    rec, run = example_run
    out = run_example("track_deformable.py", run, "--gt-object", "cloth", "--substeps", 2, "--max-points", 50)
    t = np.load(run / "cloth_tracks.npz")
    assert t["points"].shape[1] > 0 and "points tracked" in out
    assert len(os.listdir(run / "cloth_ply")) == 6


def test_score_run_example(example_run):
    rec, run = example_run
    out = run_example("score_run.py", run)
    assert "dynamic EPE" in out and (run / "metrics.json").exists()
