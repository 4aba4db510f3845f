"""The command line as a user runs it: synth -> fit -> flow/track/eval, errors with exit 2, and
the demo end to end (its outputs checked)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def cli(*args, cwd=None, timeout=600):
    env = {**os.environ, "PYTHONPATH": ROOT}
    return subprocess.run(
        [sys.executable, "-m", "taichi_flow.app.cli", "-q", *map(str, args)],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    rec, run = d / "rec", d / "run"
    r = cli("synth", rec, "--frames", 6, "--width", 160, "--height", 120)
    assert r.returncode == 0, r.stderr
    r = cli("fit", rec, "--out", run, "--arch", "cpu", "--max-steps", 12, "--max-points", 300)
    assert r.returncode == 0, r.stderr
    return rec, run


def test_fit_writes_the_run_folder(fitted):
    rec, run = fitted
    for name in (
        "config.json",
        "field.npz",
        "history.json",
        "sequence.npz",
        "flow.npz",
        "tracks.npz",
        "metrics.json",
        "recording.rrd",
    ):
        assert (run / name).exists(), name
    cfg = json.load(open(run / "config.json"))
    assert cfg["arch"] == "cpu" and cfg["fit"]["max_steps"] == 12
    flow = np.load(run / "flow.npz")
    assert "flow_000000" in flow and "flow_back_000000" not in flow and "flow_000005" not in flow
    assert flow["flow_000000"].shape == flow["points_000000"].shape
    tracks = np.load(run / "tracks.npz")
    assert tracks["points"].shape[0] == 6 and tracks["visible"].shape == tracks["points"].shape[:2]
    m = json.load(open(run / "metrics.json"))
    assert m["flow"]["epe"] > 0


def test_flow_track_eval_commands(fitted, tmp_path):
    rec, run = fitted
    r = cli("flow", run, "--full-res")
    assert r.returncode == 0, r.stderr
    flow = np.load(run / "flow.npz")
    img = flow["flow_image_000000"]
    assert img.shape == (120, 160, 3) and np.isfinite(img).any() and np.isnan(img).any()
    pts = np.load(run / "sequence.npz")["points_000002"][:5]
    np.save(tmp_path / "q.npy", pts)
    r = cli(
        "track",
        run,
        "--points",
        tmp_path / "q.npy",
        "--from-frame",
        2,
        "--out",
        tmp_path / "t.npz",
        "--substeps",
        2,
        "--ply",
        tmp_path / "ply",
    )
    assert r.returncode == 0, r.stderr
    t = np.load(tmp_path / "t.npz")
    np.testing.assert_allclose(t["points"][2], pts, atol=1e-6)
    assert len(os.listdir(tmp_path / "ply")) == 6
    r = cli("eval", run)
    assert r.returncode == 0, r.stderr
    assert "epe" in r.stdout.lower()


@pytest.mark.parametrize(
    "args,needle",
    [
        (("fit", "/nonexistent/rec", "--out", "/tmp/x"), "/nonexistent/rec"),
        (("flow", "/nonexistent/run"), "/nonexistent/run"),
        (("eval", "/nonexistent/run"), "/nonexistent/run"),
        (("fit", "REC", "--out", "RUN", "--epochs", "0"), "epochs"),
    ],
)
def test_bad_input_exits_2_without_traceback(fitted, args, needle):
    rec, run = fitted
    args = [str(rec) if a == "REC" else str(run.parent / "new") if a == "RUN" else a for a in args]
    r = cli(*args)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and needle in r.stderr


def test_fit_refuses_to_overwrite_a_run(fitted):
    rec, run = fitted
    before = sorted(os.listdir(run))
    r = cli("fit", rec, "--out", run, "--max-steps", 1)
    assert r.returncode == 2 and "not empty" in r.stderr
    assert sorted(os.listdir(run)) == before


def test_track_from_frame_out_of_range(fitted):
    rec, run = fitted
    r = cli("track", run, "--grid", 16, "--from-frame", 99)
    assert r.returncode == 2 and "from-frame" in r.stderr


def test_demo_end_to_end(tmp_path):
    """The README's main command, with a small step budget: its run folder and printed metrics."""
    r = cli("demo", "--out", tmp_path / "demo", "--max-steps", 20, "--frames", 6, cwd=tmp_path, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    out = tmp_path / "demo"
    for name in ("flow.npz", "tracks.npz", "metrics.json", "recording.rrd", "field.npz", "demo_summary.json"):
        assert (out / name).exists(), name
    s = json.load(open(out / "demo_summary.json"))
    # the fitted field beats the untrained one on the dynamic points
    assert s["fitted"]["epe_dynamic"] < s["untrained"]["epe_dynamic"]
