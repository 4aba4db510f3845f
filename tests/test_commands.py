"""The commands say what they do: --version (and config.json's record of it), `info RUN`, `track`
keeping the fit's tracks, `fit` refusing a taken --out before any work, `synth` naming the
option to pass, `eval` printing units, `demo --help` naming its folders."""

import json
import os

import numpy as np
import pytest

from taichi_flow.app.cli import main


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    """A 4-frame synthetic recording fitted for 5 grid steps, with its results (no .rrd)."""
    from capture import synthetic

    root = tmp_path_factory.mktemp("cmd")
    rec = synthetic.render(str(root / "rec"), frames=4, width=120, height=90, seed=4)
    run = str(root / "run")
    assert (
        main(
            ["-q", "fit", rec, "--out", run, "--preset", "tabletop", "--field", "grid", "--max-steps", "5", "--no-rrd"]
        )
        == 0
    )
    return rec, run


def test_version_is_printed_and_recorded(fitted, capsys):
    import taichi_flow

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"taichi-flow {taichi_flow.__version__}"
    cfg = json.load(open(os.path.join(fitted[1], "config.json")))
    assert cfg["versions"]["taichi_flow"] == taichi_flow.__version__


def test_info_describes_a_run_folder(fitted, capsys):
    rec, run = fitted
    capsys.readouterr()
    assert main(["info", run]) == 0
    out = capsys.readouterr().out
    hist = json.load(open(os.path.join(run, "history.json")))
    m = json.load(open(os.path.join(run, "metrics.json")))
    assert f"source: {rec}" in out and "frames: 4" in out
    assert f"steps: {len(hist['step_cost'])}" in out and f"stopped by {hist['stop_reason']}" in out
    assert f"EPE {m['flow']['epe'] * 1000:.2f} mm" in out  # the score, in mm, from metrics.json


def test_track_keeps_the_fits_tracks_unless_told(fitted, capsys):
    rec, run = fitted
    fit_tracks = open(os.path.join(run, "tracks.npz"), "rb").read()
    assert main(["track", run, "--grid", "24"]) == 0
    assert "is kept (--overwrite replaces it)" in capsys.readouterr().err
    assert open(os.path.join(run, "tracks.npz"), "rb").read() == fit_tracks
    beside = np.load(os.path.join(run, "tracks-2.npz"))
    assert (
        beside["points"].shape[0] == 4
        and beside["points"].shape[1] != np.load(os.path.join(run, "tracks.npz"))["points"].shape[1]
    )
    assert main(["track", run, "--grid", "24"]) == 0 and os.path.exists(os.path.join(run, "tracks-3.npz"))
    assert main(["track", run, "--grid", "24", "--overwrite"]) == 0
    np.testing.assert_array_equal(np.load(os.path.join(run, "tracks.npz"))["points"], beside["points"])


def test_fit_refuses_a_taken_out_before_reading_anything(tmp_path, capsys):
    out = tmp_path / "taken"
    out.mkdir()
    (out / "x.txt").write_text("x")
    bad = tmp_path / "not-a-recording"
    bad.mkdir()
    (bad / "junk.bin").write_bytes(b"\0" * 10)  # reading this would fail with its own error
    assert main(["-q", "fit", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"--out {out}: the run folder exists and is not empty" in err and "not-a-recording" not in err


def test_synth_into_a_full_folder_names_the_option(tmp_path, capsys):
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "x").write_text("x")
    assert main(["synth", str(tmp_path / "r"), "--frames", "2"]) == 2
    err = capsys.readouterr().err
    assert "pass --overwrite" in err and "overwrite=True" not in err


def test_eval_prints_units(fitted, capsys):
    rec, run = fitted
    capsys.readouterr()
    assert main(["eval", run]) == 0
    out = capsys.readouterr().out
    m = json.load(open(os.path.join(run, "metrics.json")))
    line = next(ln for ln in out.splitlines() if ln.split()[:1] == ["epe_dynamic"])
    assert line.split()[1:] == [f"{m['flow']['epe_dynamic'] * 1000:.3f}", "mm"]
    assert "static EPE mm" in out and "fraction" in out


def test_demo_help_names_its_folders(capsys):
    with pytest.raises(SystemExit):
        main(["demo", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "runs/demo-recording/" in out and "runs/demo/recording/" not in out
