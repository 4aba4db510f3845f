"""What `batch` and `fit` may touch: run folders only inside --out (relative in batch.json, a
name is one folder name), deleted only when the batch made them; a lock on the batch folder and
on every run folder being written (checked with two real processes); workers that die with a
killed driver, and a rerun that resumes them honestly; a Ray address that does not answer is an
error within 30 s."""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import time

import pytest

from taichi_flow.app import batch as B
from taichi_flow.store import locks
from taichi_flow.app.cli import main
from test_batch import _entry  # batch.json's entry for a recording (None until there is one)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
THREADS = ["--threads", str(os.cpu_count())]  # the test process's count: workers reuse its kernels
CLI = [sys.executable, "-m", "taichi_flow.app.cli"]


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _wait_for(pred, what, seconds=120.0):
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        v = pred()
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def _alive(pid) -> bool:
    """The process exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _snapshot(folder):
    """Every file under ``folder``: relative path -> (size, mtime_ns)."""
    out = {}
    for d, _, files in os.walk(folder):
        for n in files:
            p = os.path.join(d, n)
            st = os.stat(p)
            out[os.path.relpath(p, folder)] = (st.st_size, st.st_mtime_ns)
    return out


class Holder:
    """Another real process that holds a folder's lock until it is killed."""

    def __init__(self, folder, name=locks.RUN_LOCK, what="a test holder"):
        code = textwrap.dedent(f"""
            import sys, time
            from taichi_flow.store import locks
            locks.acquire({folder!r}, {what!r}, {name!r})
            print("held", flush=True)
            time.sleep(600)
        """)
        self.p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, env=_env())
        assert self.p.stdout.readline().strip() == "held"

    def kill(self):
        self.p.kill()
        self.p.wait()


@pytest.fixture
def recording(tmp_path):
    from capture import synthetic

    return synthetic.render(str(tmp_path / "recs" / "REC"), frames=4, width=120, height=90, seed=0)


# ---- fast: names, run paths, what is deleted, locks ----------------------------------------

FAST = ["--max-steps", "5"]


def _options(fit_argv):
    """The fit options `batch` stores for these command-line options (as cmd_batch does)."""
    from taichi_flow.app import cli

    a = cli.build_parser().parse_args(["batch", "REC", "--out", "B", *fit_argv])
    return {k: getattr(a, k) for k in cli._fit_option_names()}


def _manifest_with(out, rec, opts=None, **changes):
    m = B.Manifest.open(str(out), [rec], _options(FAST) if opts is None else opts)
    os.makedirs(out, exist_ok=True)
    m.entries[0].update(changes)
    m.save()


@pytest.mark.parametrize("name", ["../../escape", "a/b", "", "..", ".hidden", "logs", "batch.json"])
def test_manifest_names_must_be_one_folder_name(tmp_path, recording, name):
    out = tmp_path / "B"
    _manifest_with(out, recording, {}, name=name, run=name)
    with pytest.raises(B.BatchError, match=r"batch\.json: recording name .* is not one folder name"):
        B.Manifest.open(str(out), [recording], {})


def test_hand_edited_run_path_is_refused_and_nothing_outside_is_touched(tmp_path, recording, capsys):
    out, other = tmp_path / "B", tmp_path / "unrelated"
    other.mkdir()
    (other / "NOTES.txt").write_text("mine")
    _manifest_with(out, recording, run=str(other), state="running")
    assert main(["-q", "batch", recording, "--out", str(out), *FAST]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "batch.json" in err[0] and '"run"' in err[0] and "Traceback" not in err[0], err
    assert (other / "NOTES.txt").read_text() == "mine" and sorted(os.listdir(other)) == ["NOTES.txt"]
    assert sorted(os.listdir(out)) == ["batch.json"]  # no logs, no run folder, no lock left
    # a name that climbs out is refused before any log is written outside --out
    os.remove(out / "batch.json")
    _manifest_with(out, recording, name="../escape", run="../escape", state="running")
    assert main(["-q", "batch", recording, "--out", str(out), *FAST]) == 2
    assert "'../escape' is not one folder name" in capsys.readouterr().err
    assert not (tmp_path / "escape").exists() and not (tmp_path / "logs").exists()


def test_older_absolute_run_paths_mean_the_folder_inside_this_batch(tmp_path, recording):
    out = tmp_path / "Bcopy"
    _manifest_with(out, recording, {}, run=str(tmp_path / "B" / "REC"))  # a copied batch of the old format
    m = B.Manifest.open(str(out), [recording], {})
    assert m.entries[0]["run"] == "REC" and m.run_dir(m.entries[0]) == str(out / "REC")


def test_what_a_rerun_may_delete(tmp_path):
    """claim_run_folder (a worker's first step): only a folder the batch marked, without a
    checkpoint, holding only a fit's files, is emptied; anything else is left whole."""
    run = tmp_path / "B" / "REC"
    lock = B.claim_run_folder(str(run), "REC")  # missing: made, marked, locked
    assert json.load(open(run / B.MARKER)) == {"made_by": "taichi-flow batch", "name": "REC"}
    assert locks.is_held_here(str(run))
    locks.release(lock)
    assert not (run / locks.RUN_LOCK).exists()
    # an earlier attempt's files (a killed write's temp, a chunk folder): emptied, marker kept
    for n in ("config.json", "sequence.npz", ".tmp-abc"):
        (run / n).write_text("x")
    (run / "chunk_000").mkdir()
    (run / "chunk_000" / "config.json").write_text("x")
    locks.release(B.claim_run_folder(str(run), "REC"))
    assert sorted(os.listdir(run)) == [B.MARKER]
    # a user's file: nothing deleted, the error names it
    (run / "config.json").write_text("x")
    (run / "NOTES.txt").write_text("mine")
    with pytest.raises(
        B.BatchError,
        match=r"REC: holds no checkpoint to resume, and files a fit does not write "
        r"\(NOTES.txt\); nothing deleted",
    ):
        B.claim_run_folder(str(run), "REC")
    assert sorted(os.listdir(run)) == sorted([B.MARKER, "config.json", "NOTES.txt"])
    assert not locks.is_held_here(str(run))
    # a folder the batch did not make: nothing deleted
    (run / "NOTES.txt").unlink()
    (run / B.MARKER).unlink()
    with pytest.raises(B.BatchError, match="was not made by this batch"):
        B.claim_run_folder(str(run), "REC")
    assert os.listdir(run) == ["config.json"]
    # a symbolic link out of the batch folder is never followed
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "config.json").write_text("x")
    os.symlink(elsewhere, tmp_path / "B" / "LINK")
    with pytest.raises(B.BatchError, match="LINK: is a symbolic link"):
        B.claim_run_folder(str(tmp_path / "B" / "LINK"), "LINK")
    assert os.listdir(elsewhere) == ["config.json"]


def test_lock_held_by_another_process(tmp_path):
    run = str(tmp_path / "RUN")
    h = Holder(run)
    try:
        assert locks.holder(run)["pid"] == h.p.pid
        with pytest.raises(locks.LockedError, match=rf"RUN: in use by process {h.p.pid} \(a test holder\)"):
            locks.acquire(run, "test")
    finally:
        h.kill()  # SIGKILL: the kernel lets go of the lock; the stale file locks nothing
    assert os.path.exists(os.path.join(run, locks.RUN_LOCK)) and locks.holder(run) is None
    locks.release(locks.acquire(run, "test"))


def test_fit_refuses_a_run_folder_another_process_writes(tmp_path, recording, capsys):
    run = str(tmp_path / "RUN")
    h = Holder(run, what="taichi-flow fit --resume")
    try:
        rc = main(["-q", "fit", recording, "--out", run, "--resume", "--max-steps", "5", "--arch", "cpu"])
    finally:
        h.kill()
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"RUN: in use by process {h.p.pid}" in err[0], err


def test_batch_refuses_a_folder_another_batch_holds(tmp_path, recording, capsys):
    out = str(tmp_path / "B")
    h = Holder(out, locks.BATCH_LOCK, what="taichi-flow batch")
    try:
        t0 = time.monotonic()
        rc = main(["-q", "batch", recording, "--out", out, *FAST])
        took = time.monotonic() - t0
    finally:
        h.kill()
    assert rc == 2 and took < 10
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and out in err[0] and f"another batch is running on this folder (process {h.p.pid}" in err[0]
    assert os.listdir(out) == [locks.BATCH_LOCK]  # the holder's file; nothing written


def test_rerun_waits_for_a_running_entrys_worker_then_refuses(tmp_path, recording, capsys, monkeypatch):
    out = tmp_path / "B"
    _manifest_with(out, recording, state="running")
    h = Holder(str(out / "REC"), what="taichi-flow batch worker for REC")
    monkeypatch.setattr(B, "RELEASE_WAIT", 1.0)
    try:
        rc = main(["-q", "batch", recording, "--out", str(out), *FAST])
    finally:
        h.kill()
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"REC: recording REC (running) is still being written by process {h.p.pid}" in err[0]
    assert _entry(str(out), "REC")["attempts"] == 0 and not (out / "logs").exists()


# ---- slow: real batches, real kills ---------------------------------------------------------


@pytest.mark.slow
def test_copied_batch_folder_acts_on_the_copy(tmp_path, recording):
    """The recipe: batch, SIGINT once the run folder has its config, a user's file added, the
    batch folder copied, the copy rerun: the original is untouched; in the copy the user's file
    is kept (that attempt refused, naming it), and once moved away the copy is fitted."""
    b, bcopy = tmp_path / "B", tmp_path / "Bcopy"
    fit = ["--field", "grid", "--max-steps", "200", "--no-rrd", "--no-results"]
    p = subprocess.Popen(
        [*CLI, "-q", "batch", recording, "--out", str(b), *THREADS, *fit],
        env=_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    _wait_for(lambda: (b / "REC" / "config.json").exists(), "B/REC/config.json")
    p.send_signal(signal.SIGINT)
    assert p.wait(60) == 130, p.stderr.read()
    assert _entry(str(b), "REC")["state"] == "running"
    if (b / "REC" / "checkpoint.npz").exists():  # the recipe's state: killed before the first checkpoint
        os.remove(b / "REC" / "checkpoint.npz")
    (b / "REC" / "NOTES.txt").write_text("my notes")
    shutil.copytree(b, bcopy, symlinks=True)
    before = _snapshot(b)
    argv = ["-q", "batch", recording, "--out", str(bcopy), *THREADS, *fit]
    assert main(argv) == 1
    e = _entry(str(bcopy), "REC")
    assert e["state"] == "failed" and str(bcopy / "REC") in e["error"] and "NOTES.txt" in e["error"]
    assert (bcopy / "REC" / "NOTES.txt").read_text() == "my notes"
    os.remove(bcopy / "REC" / "NOTES.txt")
    assert main(argv + ["--retry-failed"]) == 0
    e = _entry(str(bcopy), "REC")
    assert e["state"] == "done" and e["steps"] == 200 and e["resumed_from_step"] is None and e["run"] == "REC"
    assert (bcopy / "REC" / "field.npz").exists()
    assert _snapshot(b) == before and (b / "REC" / "NOTES.txt").read_text() == "my notes"
    assert not (b / "REC" / "field.npz").exists()


@pytest.mark.slow
def test_second_batch_refused_and_workers_die_with_a_killed_driver(tmp_path, recording):
    out = str(tmp_path / "B")
    run = os.path.join(out, "REC")
    fit = ["--field", "grid", "--max-steps", "400", "--no-rrd", "--no-results"]
    argv = ["-q", "batch", recording, "--out", out, *THREADS, *fit]
    a = subprocess.Popen([*CLI, *argv], env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wf = os.path.join(out, "logs", "REC.worker.json")
        _wait_for(lambda: os.path.exists(wf), "the worker's start")
        worker = json.load(open(wf))["pid"]
        assert worker != a.pid and _alive(worker)
        # a second batch on the same folder: refused at once, naming the folder and the holder
        t0 = time.monotonic()
        r = subprocess.run([*CLI, *argv], env=_env(), capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and time.monotonic() - t0 < 30, r.stderr
        err = r.stderr.strip().splitlines()
        assert len(err) == 1 and out in err[0] and f"process {a.pid}" in err[0], err
        assert _alive(worker)  # the first batch goes on
        _wait_for(lambda: (B.checkpoint_step(run) or 0) > 0, "the first checkpoint")
        a.kill()  # SIGKILL of the driver: no handler runs
        a.wait()
    finally:
        if a.poll() is None:
            a.kill()
    _wait_for(lambda: not _alive(worker), "the worker's death", seconds=10)
    step = B.checkpoint_step(run)
    assert 0 < step < 400 and _entry(out, "REC")["state"] == "running"
    # a rerun at once: the dead worker's checkpoint is the last; resumed from it, steps not redone
    assert main(argv) == 0
    e = _entry(out, "REC")
    assert e["state"] == "done" and e["resumed_from_step"] == step and e["steps"] == 400 and e["attempts"] == 2
    assert len(json.load(open(os.path.join(run, "history.json")))["step_cost"]) == 400


@pytest.mark.slow
def test_two_fit_resumes_on_one_run_folder(tmp_path, recording):
    run = str(tmp_path / "RUN")
    fit = ["--field", "grid", "--no-rrd", "--no-results", "--arch", "cpu"]
    assert main(["-q", "fit", recording, "--out", run, "--max-steps", "30", *fit]) == 0
    assert B.checkpoint_step(run) == 30
    resume = [*CLI, "-q", "fit", recording, "--out", run, "--resume", "--max-steps", "100000", *fit]
    a = subprocess.Popen(resume, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_for(lambda: (locks.holder(run) or {}).get("pid") == a.pid, "the first resume's lock")
        r = subprocess.run(resume, env=_env(), capture_output=True, text=True, timeout=120)
        assert r.returncode == 2, r.stderr
        err = r.stderr.strip().splitlines()
        assert len(err) == 1 and f"{run}: in use by process {a.pid} (taichi-flow fit --resume)" in err[0], err
        assert a.poll() is None  # the first goes on
    finally:
        a.kill()
        a.wait()
    assert locks.holder(run) is None


def _free_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.mark.slow
def test_ray_address_that_does_not_answer(tmp_path, recording):
    """Nothing listening (the OS refuses the connection), and a listener that never answers:
    each a one-line exit 2 within 30 s, nothing written."""
    pytest.importorskip("ray")
    port = _free_port()
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection(("127.0.0.1", port), timeout=5).close()
    silent = socket.socket()
    silent.bind(("127.0.0.1", 0))
    silent.listen(16)  # the kernel accepts connections; nobody ever reads or answers
    try:
        for addr in (f"127.0.0.1:{port}", f"127.0.0.1:{silent.getsockname()[1]}"):
            out = tmp_path / f"B{addr.rsplit(':', 1)[1]}"
            t0 = time.monotonic()
            r = subprocess.run(
                [
                    *CLI,
                    "-q",
                    "batch",
                    recording,
                    "--out",
                    str(out),
                    "--engine",
                    "ray",
                    "--ray-address",
                    addr,
                    "--max-steps",
                    "5",
                ],
                env={**_env(), "RAY_AUTH_MODE": "disabled"},
                capture_output=True,
                text=True,
                timeout=90,
            )
            took = time.monotonic() - t0
            err = r.stderr.strip().splitlines()
            assert r.returncode == 2 and took < 30, (addr, took, r.stderr[-2000:])
            assert len(err) == 1 and f"--ray-address {addr}" in err[0] and "Traceback" not in r.stderr, err
            assert not out.exists()
    finally:
        silent.close()


@pytest.mark.slow
def test_ray_without_an_address_starts_a_local_cluster(tmp_path, recording):
    """Ray's convention (ray.init()): no --ray-address and no cluster running: one is started here."""
    pytest.importorskip("ray")
    out = tmp_path / "B"
    env = {k: v for k, v in _env().items() if k != "RAY_ADDRESS"}
    r = subprocess.run(
        [
            *CLI,
            "-q",
            "batch",
            recording,
            "--out",
            str(out),
            "--engine",
            "ray",
            "--num-cpus",
            "1",
            *THREADS,
            "--field",
            "grid",
            "--max-steps",
            "5",
            "--no-rrd",
            "--no-results",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    e = _entry(str(out), "REC")
    assert e["state"] == "done" and e["steps"] == 5 and e["error"] is None


@pytest.mark.slow
def test_resume_into_a_new_folder_is_a_fresh_fit_and_leaves_no_lock(tmp_path, recording):
    """The writer's own lock file is no run data: `fit --resume` into a folder that does not
    exist yet starts from step 0, and the lock file is gone when the fit ends."""
    run = tmp_path / "NEW"
    assert (
        main(
            [
                "-q",
                "fit",
                recording,
                "--out",
                str(run),
                "--resume",
                "--max-steps",
                "3",
                "--field",
                "grid",
                "--no-rrd",
                "--no-results",
                "--arch",
                "cpu",
            ]
        )
        == 0
    )
    assert B.checkpoint_step(str(run)) == 3 and not (run / locks.RUN_LOCK).exists()


def test_a_file_system_without_locks_is_written_unlocked_with_a_warning(tmp_path, monkeypatch):
    """flock answering ENOLCK (an NFS mount without a lock daemon): a warning naming the folder,
    the fit goes on; the lock file is removed again."""
    import errno
    import fcntl

    def no_locks(fd, op):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(fcntl, "flock", no_locks)
    run = tmp_path / "RUN"
    with pytest.warns(UserWarning, match=r"RUN: its file system does not support locks \(No locks available\)"):
        path = locks.acquire(str(run), "test")
    assert locks.is_held_here(str(run))
    locks.release(path)
    assert not run.exists()  # made by acquire, empty again: removed
