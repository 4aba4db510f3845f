"""One fit, one job (``taichi_flow.app.jobs.FitJob``): the Python API given a recording fits it as
``taichi-flow fit`` does (the same choices in config.json, the same preprocessed points), the
recording is opened once per fit (scoring included), and a library bug keeps its traceback
where bad input gets one line and exit code 2."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

STEPS = "3"


@pytest.fixture(scope="module")
def tiny_recording(tmp_path_factory):
    pytest.importorskip("open3d", reason="the synthetic renderer needs Open3D")
    from capture import synthetic

    path = str(tmp_path_factory.mktemp("jobs") / "rec")
    synthetic.render(path, frames=4, width=96, height=72, fps=15.0, seed=1)
    return path


class _Opens:
    """Counts the recordings opened (every ``capture.open`` goes through ``capture.opening.open_recording``)."""

    def __init__(self, mp):
        from capture import opening

        self.paths = []
        real = opening.open_recording

        def counted(path, *a, **k):
            self.paths.append(os.path.abspath(str(path)))
            return real(path, *a, **k)

        mp.setattr(opening, "open_recording", counted)


@pytest.fixture(scope="module")
def cli_run(tiny_recording, tmp_path_factory):
    """``taichi-flow fit REC --out RUN --max-steps 3``, in this process, with its results (flow,
    tracks, metrics against the recording's gt/, recording.rrd); the recordings it opened."""
    from taichi_flow.app.cli import main

    out = str(tmp_path_factory.mktemp("jobs") / "cli")
    with pytest.MonkeyPatch.context() as mp:
        opens = _Opens(mp)
        assert main(["fit", tiny_recording, "--out", out, "--max-steps", STEPS, "--arch", "cpu", "--quiet"]) == 0
    assert os.path.exists(os.path.join(out, "metrics.json")) and os.path.exists(os.path.join(out, "recording.rrd"))
    return out, opens.paths


@pytest.fixture(scope="module")
def api_run(tiny_recording, tmp_path_factory):
    """``taichi_flow.fit(REC, FitConfig(preset="auto", field="auto", max_steps=3), out=RUN)``."""
    import taichi_flow
    from taichi_flow import FitConfig

    out = str(tmp_path_factory.mktemp("jobs") / "api")
    cfg = FitConfig(preset="auto", field="auto", max_steps=int(STEPS), arch="cpu", progress=False)
    with pytest.MonkeyPatch.context() as mp:
        opens = _Opens(mp)
        res = taichi_flow.fit(tiny_recording, cfg, out=out)
    assert res.steps == int(STEPS) and res.out == out
    return out, opens.paths, res


def _config(run):
    with open(os.path.join(run, "config.json")) as f:
        return json.load(f)


def test_the_api_fits_a_recording_as_the_cli_does(cli_run, api_run):
    from capture.sequence import Sequence

    cli, api = _config(cli_run[0]), _config(api_run[0])
    fit_cli, fit_api = dict(cli["fit"]), dict(api["fit"])
    assert fit_cli.pop("progress") is False and fit_api.pop("progress") is False
    for k in ("preset", "field", "guide", "radii", "field_options", "scale", "max_points", "stop", "auto"):
        assert fit_api[k] == fit_cli[k], k
    assert fit_api == fit_cli
    assert fit_cli["auto"]["plane_removed"] is True  # --preset auto on RGB-D: the table plane removed
    for k in ("field", "units", "num_frames", "num_points", "sequence_digest", "recording"):
        assert api[k] == cli[k], k  # the same points: the same preprocessing and cap
    pre_cli = Sequence.load(os.path.join(cli_run[0], "sequence.npz")).meta["preprocessing"]
    pre_api = Sequence.load(os.path.join(api_run[0], "sequence.npz")).meta["preprocessing"]
    assert pre_api == pre_cli and pre_cli.get("remove_plane")


def test_the_recording_is_opened_once_per_fit(cli_run, api_run, tiny_recording):
    assert cli_run[1] == [os.path.abspath(tiny_recording)]  # read, scored and drawn from one open
    assert api_run[1] == [os.path.abspath(tiny_recording)]


def test_the_fitted_field_is_what_the_run_folder_holds(api_run):
    import taichi_flow
    from taichi_flow.app.jobs import run_of

    res = api_run[2]
    mem, disk = run_of(res), taichi_flow.load_run(api_run[0])
    assert mem.num_frames == disk.num_frames and mem.config == disk.config
    np.testing.assert_array_equal(mem.field.params.to_numpy(), disk.field.params.to_numpy())
    for i in range(mem.num_frames):
        np.testing.assert_array_equal(mem.sequence.points[i], disk.sequence.points[i])
    np.testing.assert_allclose(mem.flow(0), disk.flow(0), atol=0)


def test_a_sequence_is_fitted_as_it_is(tiny_recording):
    import capture
    import taichi_flow
    from taichi_flow import FitConfig

    seq = capture.open(tiny_recording).to_sequence(max_points=300)
    res = taichi_flow.fit(seq, FitConfig(preset="tabletop", field="grid", max_steps=2, arch="cpu", progress=False))
    assert res.steps == 2 and res.sequence.num_points == seq.num_points  # no plane removed, no other cap


def test_a_library_bug_keeps_its_traceback(tiny_recording, monkeypatch):
    """A ValueError from inside the library is a bug, not bad input: no one-line exit 2."""
    import capture
    from taichi_flow.app.cli import main

    def broken(*a, **k):
        raise ValueError("a bug inside the reader")

    monkeypatch.setattr(capture, "open", broken)
    with pytest.raises(ValueError, match="a bug inside the reader"):
        main(["info", tiny_recording])
    code = (
        "import sys, capture\n"
        "def broken(*a, **k):\n"
        "    raise ValueError('a bug inside the reader')\n"
        "capture.open = broken\n"
        "from taichi_flow.app.cli import main\n"
        f"sys.exit(main(['info', {tiny_recording!r}]))\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode not in (0, 2)
    assert "Traceback" in p.stderr and "ValueError: a bug inside the reader" in p.stderr


def test_bad_input_is_one_line_and_exit_2(tiny_recording, tmp_path, capsys):
    from taichi_flow.app.cli import main
    from taichi_flow.errors import BadInput, UserError, user_errors

    assert issubclass(BadInput, ValueError) and issubclass(BadInput, UserError)
    from taichi_flow.fitting.loop import FitError
    from taichi_flow.store.folder import RunFolderError
    from capture.errors import CaptureError

    for cls in (FitError, RunFolderError, CaptureError):
        assert issubclass(cls, user_errors())
    assert main(["info", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("taichi-flow: error: ") and len(err.strip().splitlines()) == 1 and "Traceback" not in err
