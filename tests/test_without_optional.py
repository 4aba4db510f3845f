"""Without rerun-sdk or Open3D (the GPU machine's image has neither, and their wheels are too big
to carry there): the CLI still builds, a fit with --no-rrd runs, the commands that need Rerun say
so in one line with exit 2 before any work, and the device check's end-to-end phase times the
plain fit with the guide off and says why."""

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture
def blocked(tmp_path):
    """A PYTHONPATH whose sitecustomize makes ``import rerun`` and ``import open3d`` fail, as on a
    machine without them."""
    d = tmp_path / "block"
    d.mkdir()
    (d / "sitecustomize.py").write_text("import sys\nfor m in ('rerun', 'open3d'):\n    sys.modules[m] = None\n")
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(d), ROOT]), "TAICHI_FLOW_THREADS": "1"}


def run(args, env, timeout=600):
    return subprocess.run([sys.executable, *map(str, args)], env=env, capture_output=True, text=True, timeout=timeout)


def test_the_block_works(blocked):
    r = run(["-c", "import rerun"], blocked)
    assert r.returncode != 0 and "rerun" in r.stderr


def test_fit_without_rerun_asks_for_no_rrd_before_fitting(blocked, tmp_path):
    out = tmp_path / "run"
    r = run(["-m", "taichi_flow.app.cli", "fit", tmp_path / "rec", "--out", out], blocked)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "rerun-sdk is not installed" in lines[0] and "--no-rrd" in lines[0], r.stderr
    assert not out.exists()


def test_view_without_rerun_is_one_line(blocked, tmp_path):
    r = run(["-m", "taichi_flow.app.cli", "view", tmp_path / "run"], blocked)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot view" in lines[0] and "rerun-sdk" in lines[0], r.stderr


def test_device_check_end_to_end_without_open3d(blocked, tmp_path):
    """The device check's plain-fit phase on the CPU, in the device's conditions (no Open3D, no Rerun)."""
    out = tmp_path / "dc"
    r = run(
        [
            os.path.join(ROOT, "benchmarks", "device_check.py"),
            "--arch",
            "cpu",
            "--quick",
            "--skip",
            "tests,bench,fit",
            "--out",
            out,
        ],
        blocked,
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    rep = json.load(open(out / "device_check.json"))
    e2e = rep["phases"]["end_to_end"]
    assert e2e["ok"], e2e
    assert e2e["fit_args"][:2] == ["--guide", "off"] and "Open3D" in e2e["guide_off_reason"]
    assert e2e["stop"] == "converged" and e2e["steps"] > 0
    for phase in ("open_preprocess", "motion_estimate", "first_step", "steps", "flow"):
        assert phase in e2e["phases"], phase
    assert "guide" not in e2e["phases"]  # no guide ran
    assert e2e["phases"]["steps"]["count"] == e2e["steps"] - 1  # the first step is its own phase
    assert e2e["wall"] >= sum(v["seconds"] if isinstance(v, dict) else v for v in e2e["phases"].values())
    # its log holds the fit's own output
    assert "fit" in (out / "end_to_end.log").read_text()


def test_device_check_rejects_an_unknown_phase(tmp_path):
    r = run(
        [os.path.join(ROOT, "benchmarks", "device_check.py"), "--skip", "tests,nope", "--out", tmp_path], os.environ
    )
    assert r.returncode == 2 and "nope" in r.stderr
