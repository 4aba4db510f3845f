"""A fit killed before its first checkpoint can be resumed (the same fit
again from step 0), --resume refuses another recording or configuration, and a fit that stops
on NaN or divergence exits non-zero, says so and leaves a folder --resume accepts.

In-process through ``taichi_flow.app.cli.main`` on tiny recordings; the one subprocess test kills a
real ``taichi-flow fit`` with SIGKILL."""

import json
import os
import signal
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest

from capture import synthetic
from taichi_flow.app.cli import main

FIT = ["--field", "grid", "--no-rrd", "--quiet"]


@pytest.fixture(scope="module")
def recs(tmp_path_factory):
    root = tmp_path_factory.mktemp("faults")
    a = synthetic.render(str(root / "a"), frames=4, width=96, height=72, seed=5)
    b = synthetic.render(str(root / "b"), frames=4, width=96, height=72, seed=6)
    return a, b


def _fit(*args):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return main(["fit", *map(str, args), *FIT])


def _history(run):
    return json.load(open(os.path.join(run, "history.json")))


def test_resume_without_checkpoint_restarts_from_step_0(recs, tmp_path):
    a, _ = recs
    ref = tmp_path / "ref"
    assert _fit(a, "--out", ref, "--max-steps", 3) == 0
    run = tmp_path / "run"
    assert _fit(a, "--out", run, "--max-steps", 3, "--no-results") == 0
    for name in ("checkpoint.npz", "field.npz", "history.json"):  # what a kill before the first checkpoint leaves
        os.remove(run / name)
    assert sorted(os.listdir(run)) == ["config.json", "sequence.npz"]
    assert _fit(a, "--out", run, "--max-steps", 3) == 2  # a plain rerun: the folder is not empty
    assert _fit(a, "--out", run, "--max-steps", 3, "--resume") == 0
    h, h_ref = _history(run), _history(ref)
    assert len(h["step_cost"]) == 3
    np.testing.assert_allclose(h["step_cost"], h_ref["step_cost"], rtol=1e-4)
    assert (run / "flow.npz").exists() and (run / "checkpoint.npz").exists()


def test_resume_refuses_another_recording_or_configuration(recs, tmp_path, capsys):
    a, b = recs
    run = tmp_path / "run"
    assert _fit(a, "--out", run, "--max-steps", 2, "--no-results") == 0
    config_before = (run / "config.json").read_text()
    capsys.readouterr()
    assert _fit(b, "--out", run, "--max-steps", 4, "--resume") == 2
    err = capsys.readouterr().err
    assert "checkpoint.npz" in err and "other points" in err and "Traceback" not in err
    assert _fit(a, "--out", run, "--max-steps", 4, "--resume", "--seed", 1) == 2
    assert "seed" in capsys.readouterr().err
    assert (run / "config.json").read_text() == config_before  # nothing rewritten by a refused resume
    os.remove(run / "checkpoint.npz")  # before the first checkpoint: config.json is the reference
    assert _fit(b, "--out", run, "--max-steps", 4, "--resume") == 2
    err = capsys.readouterr().err
    assert "config.json" in err and "other points" in err


def test_divergence_exits_nonzero_and_stays_resumable(recs, tmp_path, capsys):
    a, _ = recs
    run = tmp_path / "run"
    capsys.readouterr()
    assert _fit(a, "--out", run, "--max-steps", 5, "--lr", 1e30) == 1
    err = capsys.readouterr().err
    assert "error" in err and "stopped at step" in err
    assert not (run / "flow.npz").exists() and not (run / "metrics.json").exists()
    assert _history(run)["stop_reason"] in ("nan", "diverged")
    assert _fit(a, "--out", run, "--max-steps", 5, "--lr", 1e30, "--resume") == 1  # not a dead end: rerun
    assert "no checkpoint" not in capsys.readouterr().err


@pytest.mark.slow
def test_sigkill_before_the_first_checkpoint_then_resume(recs, tmp_path):
    """A real ``taichi-flow fit`` killed with SIGKILL as soon as its run folder has a config.json
    (long before its first checkpoint at epoch 30), then resumed to completion."""
    a, _ = recs
    run = tmp_path / "run"
    args = ["fit", a, "--out", str(run), "--max-steps", "40", "--checkpoint-every", "30", *FIT, "--no-results"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "taichi_flow.app.cli", *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    try:
        while proc.poll() is None and not (run / "config.json").exists():
            time.sleep(0.02)  # polling the folder; the test is bounded by the fit's steps
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the fit ended before it could be killed"
    killed_with = sorted(n for n in os.listdir(run) if not n.startswith(".tmp-"))
    assert "checkpoint.npz" not in killed_with and "field.npz" not in killed_with
    assert _fit(a, "--out", run, "--max-steps", 6, "--checkpoint-every", 30, "--resume") == 0
    h = _history(run)
    assert h["stop_reason"] == "max_steps" and len(h["step_cost"]) == 6


def _children():
    """PIDs of this process's direct children (from /proc)."""
    me, out = os.getpid(), []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = open(f"/proc/{d}/stat").read()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == me:
                out.append(int(d))
    return out


def _listening(ports):
    """{(address hex, port)} of the sockets in LISTEN state on ``ports``, as the kernel reports them."""
    out = set()
    for f in ("/proc/net/tcp", "/proc/net/tcp6"):
        if not os.path.exists(f):
            continue
        for line in open(f).read().splitlines()[1:]:
            parts = line.split()
            addr, port = parts[1].split(":")
            if parts[3] == "0A" and int(port, 16) in ports:
                out.add((addr, int(port, 16)))
    return out


@pytest.mark.skipif(not os.path.exists("/proc/net/tcp"), reason="needs Linux /proc/net/tcp")
def test_view_serve_listens_on_loopback_only(tmp_path, capsys):
    """§2: `view --serve` without --bind: the kernel's socket table shows both ports (web viewer,
    gRPC) bound to 127.0.0.1 and nowhere else."""
    import socket
    import threading
    import rerun as rr
    from taichi_flow.viz.recording import viewer_command

    if viewer_command() is None:
        pytest.skip("the Rerun viewer binary is not installed")
    rrd = str(tmp_path / "t.rrd")
    rec = rr.RecordingStream("serve-test")
    rec.save(rrd)
    rec.log("p", rr.Points3D([[0.0, 0.0, 0.0]]))
    rec.flush()
    del rec

    def free_port():
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    web, grpc = free_port(), free_port()
    before = set(_children())
    rc = []
    t = threading.Thread(
        target=lambda: rc.append(main(["view", rrd, "--serve", "--web-port", str(web), "--grpc-port", str(grpc)]))
    )
    t.start()
    try:
        seen = set()
        for _ in range(1200):  # until both ports listen or the server has gone
            seen = _listening({web, grpc})
            if {p for _, p in seen} == {web, grpc} or not t.is_alive():
                break
            time.sleep(0.025)
    finally:
        for pid in set(_children()) - before:  # the rerun server cmd_view started
            os.kill(pid, signal.SIGTERM)
        t.join()
    assert {p for _, p in seen} == {web, grpc}, seen
    assert {a for a, _ in seen} <= {"0100007F", "00000000000000000000000001000000"}, seen  # 127.0.0.1, ::1
    assert rc == [0]


def test_checkpoint_every_sets_the_checkpoint_epochs(recs, tmp_path):
    """--checkpoint-every N: checkpoint.npz is rewritten at every N-th epoch (4 frames, window 5:
    one window, so one step per epoch); seen from the fit's per-step callback."""
    import capture
    from taichi_flow.fitting.loop import FitConfig, fit
    from taichi_flow.store.folder import RunFolder

    a, _ = recs
    folder = RunFolder(str(tmp_path / "run"))
    seen = []

    def cb(step, field, info):
        seen.append(folder.read_checkpoint()["state"]["step"] if folder.exists("checkpoint.npz") else None)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        seq = capture.open(a).to_sequence()
    cfg = FitConfig(
        preset="tabletop", field="grid", max_steps=7, checkpoint_every=3, checkpoint_seconds=1e9, progress=False
    )
    res = fit(seq, cfg, out=folder, callback=cb)
    assert res.history["windows_per_epoch"] == 1
    assert seen == [None, None, None, 3, 3, 3, 6]  # the callback runs before its step's epoch ends
    assert folder.read_checkpoint()["state"]["step"] == 7  # and the budget's end leaves one
