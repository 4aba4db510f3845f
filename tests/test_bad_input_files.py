"""The file system's refusals (a read-only target, a full disk, a folder in the way)
end in one line naming the path, exit code 2, checked before the work where possible, and never
leave a half-written file."""

import os
import resource
import signal
import warnings

import numpy as np
import pytest

from taichi_flow.app.cli import main


def _one_line(err):
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    return err


def _read_only_dir(tmp_path):
    """A folder this process cannot write into: chmod 0555, or for root (who ignores the mode) a
    read-only file system such as sysfs; None when neither refuses."""
    d = tmp_path / "ro"
    d.mkdir()
    os.chmod(d, 0o555)
    for cand in (str(d), "/sys"):
        try:
            fd = os.open(os.path.join(cand, ".probe"), os.O_CREAT | os.O_WRONLY)
            os.close(fd)
            os.unlink(os.path.join(cand, ".probe"))
        except OSError:
            return cand
    return None


def test_fit_out_under_a_file(small_recording, tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("x")
    assert main(["fit", small_recording, "--out", str(f / "run"), "--quiet"]) == 2
    err = _one_line(capsys.readouterr().err)
    assert str(f / "run") in err and "not a folder" in err


def test_fit_out_read_only_is_refused_before_work(small_recording, tmp_path, capsys):
    ro = _read_only_dir(tmp_path)
    if ro is None:
        pytest.skip("no read-only folder available to this user")
    out = os.path.join(ro, "run")
    assert main(["fit", small_recording, "--out", out, "--quiet", "--field", "grid"]) == 2
    err = _one_line(capsys.readouterr().err)
    assert out in err and "not writable" in err


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from capture import synthetic

    root = tmp_path_factory.mktemp("files")
    rec = synthetic.render(str(root / "rec"), frames=4, width=96, height=72, seed=2)
    out = str(root / "run")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["fit", rec, "--out", out, "--field", "grid", "--max-steps", "2", "--no-results", "--quiet"]) == 0
    return out


def test_track_out_existing_folder_and_grid_0(run, tmp_path, capsys):
    assert main(["track", run, "--out", str(tmp_path)]) == 2
    assert str(tmp_path) in _one_line(capsys.readouterr().err)
    assert main(["track", run, "--grid", "0"]) == 2
    assert "--grid" in _one_line(capsys.readouterr().err)
    assert not os.path.exists(os.path.join(run, "tracks.npz"))


def test_flow_target_blocked_by_a_folder(run, capsys):
    target = os.path.join(run, "flow.npz")
    os.mkdir(target)
    try:
        assert main(["flow", run]) == 2
        err = _one_line(capsys.readouterr().err)
        assert target in err
    finally:
        os.rmdir(target)
    assert not [n for n in os.listdir(run) if n.startswith(".tmp-")]


def test_disk_full_while_writing_keeps_the_old_file(run, capsys):
    """RLIMIT_FSIZE makes writes past a size fail with EFBIG, as a full disk fails them with
    ENOSPC: the error is one line naming the run folder, the previous flow.npz is untouched."""
    assert main(["flow", run]) == 0  # compiles the kernels; writes the reference flow.npz
    path = os.path.join(run, "flow.npz")
    before = open(path, "rb").read()
    assert len(before) > 4096
    old_sig = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    old_lim = resource.getrlimit(resource.RLIMIT_FSIZE)
    capsys.readouterr()
    try:
        resource.setrlimit(resource.RLIMIT_FSIZE, (4096, old_lim[1]))
        rc = main(["flow", run])
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, old_lim)
        signal.signal(signal.SIGXFSZ, old_sig)
    assert rc == 2
    err = _one_line(capsys.readouterr().err)
    assert run in err
    assert open(path, "rb").read() == before
    assert not [n for n in os.listdir(run) if n.startswith(".tmp-")]
    np.load(path)  # still a whole file
