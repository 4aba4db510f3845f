"""`taichi-flow batch`: inputs, names and the manifest (fast), and real batches with the local
engine (spawned worker processes) and a real local Ray cluster (slow)."""

import json
import os
import signal
import threading
import time

import numpy as np
import pytest

from taichi_flow.app import batch as B
from taichi_flow.app.cli import main

FIT = ["--field", "grid", "--max-steps", "10", "--no-rrd"]
# Taichi keys its kernel cache by the CPU thread count: workers with the test process's count
# (every core) reuse the kernels it compiled instead of compiling them all again
THREADS = ["--threads", str(os.cpu_count())]


# ---- fast: inputs, names, manifest ---------------------------------------------------------


def test_expand_inputs_paths_globs_lists(tmp_path):
    for n in ("a", "b", "c"):
        (tmp_path / "recs" / n).mkdir(parents=True)
    lst = tmp_path / "recs" / "list.txt"
    lst.write_text("# two of them\na\n\n" + str(tmp_path / "recs" / "c") + "  # absolute\n")
    got = B.expand_inputs([str(tmp_path / "recs" / "b"), str(lst), str(tmp_path / "recs" / "[ab]")])
    r = str(tmp_path / "recs")
    assert got == [f"{r}/b", f"{r}/a", f"{r}/c"]  # input order, duplicates dropped
    with pytest.raises(B.BatchError, match="nothing.*no such recording"):
        B.expand_inputs([str(tmp_path / "nothing")])
    with pytest.raises(B.BatchError, match=r"\*.zip: the pattern matches no"):
        B.expand_inputs([str(tmp_path / "*.zip")])
    bad = tmp_path / "recs" / "bad.txt"
    bad.write_text("a\nmissing\n")
    with pytest.raises(B.BatchError, match=r"missing: no such recording \(listed in .*bad.txt\)"):
        B.expand_inputs([str(bad)])


def test_names_collisions_and_manifest(tmp_path):
    for d in ("x/rec", "y/rec", "z/rec.bag"):
        p = tmp_path / d
        if d.endswith(".bag"):
            p.parent.mkdir(parents=True)
            p.write_bytes(b"")
        else:
            p.mkdir(parents=True)
    ins = B.expand_inputs([str(tmp_path / "x/rec"), str(tmp_path / "y/rec"), str(tmp_path / "z/rec.bag")])
    out = tmp_path / "out"
    m = B.Manifest.open(str(out), ins, {"max_steps": 10})
    assert [e["name"] for e in m.entries] == ["rec", "rec-2", "rec-3"]
    assert all(
        e["state"] == "pending" and e["run"] == e["name"] and m.run_dir(e) == str(out / e["name"]) for e in m.entries
    )  # relative in the manifest: a copied batch folder acts on the copy
    out.mkdir()
    m.save()
    doc = json.load(open(out / "batch.json"))
    assert doc["version"] == 1 and doc["fit_options"] == {"max_steps": 10} and len(doc["recordings"]) == 3
    # reopening keeps the names; a new input avoids taken names and existing folders
    (out / "rec-4").mkdir()
    (tmp_path / "w/rec").mkdir(parents=True)
    m2 = B.Manifest.open(str(out), ins + [str(tmp_path / "w/rec")], {"max_steps": 10})
    assert [e["name"] for e in m2.entries] == ["rec", "rec-2", "rec-3", "rec-5"]
    # other fit options than the manifest's are refused
    with pytest.raises(B.BatchError, match="batch.json: the batch was started with max_steps=10"):
        B.Manifest.open(str(out), ins, {"max_steps": 20})
    # a plan skips done ones and failed ones unless retried
    m2.entries[0]["state"], m2.entries[1]["state"], m2.entries[2]["state"] = "done", "failed", "running"
    assert [e["name"] for e in m2.plan(ins)] == ["rec-3"]
    assert [e["name"] for e in m2.plan(ins, retry_failed=True)] == ["rec-2", "rec-3"]


def test_bad_manifest_and_folder(tmp_path):
    (tmp_path / "rec").mkdir()
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "something").write_text("x")
    with pytest.raises(B.BatchError, match="full: the folder exists, is not empty and has no batch.json"):
        B.Manifest.open(str(tmp_path / "full"), [str(tmp_path / "rec")], {})
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "batch.json").write_text("{not json")
    with pytest.raises(B.BatchError, match="batch.json: not a readable batch manifest"):
        B.Manifest.open(str(tmp_path / "b"), [str(tmp_path / "rec")], {})


def test_cli_bad_arguments_exit_2(tmp_path, capsys):
    assert main(["batch", str(tmp_path / "nope"), "--out", str(tmp_path / "o"), *FIT]) == 2
    err = capsys.readouterr().err
    assert "nope: no such recording" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()  # nothing written
    (tmp_path / "rec").mkdir()
    assert main(["batch", str(tmp_path / "rec"), "--out", str(tmp_path / "o"), "--workers", "0", *FIT]) == 2
    assert "--workers must be >= 1" in capsys.readouterr().err


def test_flatten_metrics():
    m = {"flow": {"epe": 0.01, "count": 10, "per_object": {"box": {"epe": 1.0}}, "ok": True}, "tracks": {"median": 2}}
    assert B.flatten_metrics(m) == {"flow.epe": 0.01, "flow.count": 10, "tracks.median": 2}


# ---- slow: real batches ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """Three tiny recordings and a broken one (a corrupt depth PNG)."""
    import shutil
    from capture import synthetic

    root = tmp_path_factory.mktemp("recs")
    paths = [synthetic.render(str(root / f"rec{k}"), frames=4, width=120, height=90, seed=k) for k in range(3)]
    broken = str(root / "broken")
    shutil.copytree(paths[2], broken)
    with open(os.path.join(broken, "depth", "000001.png"), "wb") as f:
        f.write(b"this is not a PNG")
    return paths, broken


def _check_done(e, rec, out):
    assert e["state"] == "done" and e["error"] is None and e["steps"] == 10 and e["seconds"] > 0
    run = os.path.join(out, e["run"])
    flow = np.load(os.path.join(run, "flow.npz"))
    assert {f"points_{i:06d}" for i in range(4)} <= set(flow.files)
    # the manifest's metrics are the run's metrics.json
    saved = B.flatten_metrics(json.load(open(os.path.join(run, "metrics.json"))))
    assert e["metrics"] == pytest.approx(saved) and len(saved) > 3


@pytest.mark.slow
def test_local_batch_two_workers_one_broken(recordings, tmp_path, capsys):
    paths, broken = recordings
    out = tmp_path / "batch"
    rc = main(["-q", "batch", paths[0], paths[1], broken, "--out", str(out), "--workers", "2", *THREADS, *FIT])
    assert rc == 1
    text = capsys.readouterr().out
    assert "3 recordings" in text and "2 done, 1 failed" in text and "failed: broken" in text
    doc = json.load(open(out / "batch.json"))
    by = {e["name"]: e for e in doc["recordings"]}
    assert list(by) == ["rec0", "rec1", "broken"]
    _check_done(by["rec0"], paths[0], out)
    _check_done(by["rec1"], paths[1], out)
    assert by["broken"]["state"] == "failed" and "000001.png" in by["broken"]["error"]
    assert by["rec0"]["worker_pid"] != by["rec1"]["worker_pid"]  # separate worker processes
    log = open(out / "logs" / "rec0.log").read()
    assert "fit: 10 steps" in log
    # a rerun does nothing for the done ones and fails the broken one again only with --retry-failed
    mtime = os.path.getmtime(out / "rec0" / "field.npz")
    assert main(["-q", "batch", paths[0], paths[1], broken, "--out", str(out), *FIT]) == 1
    doc2 = json.load(open(out / "batch.json"))
    assert [e["attempts"] for e in doc2["recordings"]] == [1, 1, 1]
    assert os.path.getmtime(out / "rec0" / "field.npz") == mtime


def _wait_for(pred, what, limit_polls=3000):
    for _ in range(limit_polls):  # bounded by polls, 0.1 s each
        v = pred()
        if v:
            return v
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def _entry(out, name):
    try:
        doc = json.load(open(os.path.join(out, "batch.json")))
    except (OSError, ValueError):
        return None
    return next((e for e in doc["recordings"] if e["name"] == name), None)


@pytest.mark.slow
def test_local_batch_killed_worker_resumes(recordings, tmp_path):
    """Kill a real worker process mid-fit: the batch records it; a rerun with --retry-failed
    resumes it from its checkpoint (that a rerun leaves finished runs alone is checked in
    test_local_batch_two_workers_one_broken; one recording here keeps the processes few)."""
    paths, _ = recordings
    out = str(tmp_path / "batch")
    fit = ["--field", "grid", "--max-steps", "100", "--no-rrd", "--no-results"]
    argv = ["-q", "batch", paths[2], "--out", out, "--workers", "1", *THREADS, *fit]
    rc = []
    t = threading.Thread(target=lambda: rc.append(main(argv)))
    t.start()
    ck = os.path.join(out, "rec2", "checkpoint.npz")
    e = _wait_for(
        lambda: (
            lambda e: (
                e
                if e
                and e["state"] == "running"
                and os.path.exists(ck)
                and (B.checkpoint_step(os.path.join(out, "rec2")) or 0) > 0
                else None
            )
        )(_entry(out, "rec2")),
        "rec2's first checkpoint",
    )
    os.kill(e["worker_pid"], signal.SIGKILL)
    t.join()
    assert rc == [1]
    e = _entry(out, "rec2")
    assert e["state"] == "failed" and "killed by SIGKILL" in e["error"]
    step = B.checkpoint_step(os.path.join(out, "rec2"))
    assert 0 < step < 100
    assert main(argv[: -len(fit)] + ["--retry-failed", *fit]) == 0
    e = _entry(out, "rec2")
    assert e["state"] == "done" and e["resumed_from_step"] == step and e["steps"] == 100 and e["attempts"] == 2
    hist = json.load(open(os.path.join(out, "rec2", "history.json")))
    assert len(hist["step_cost"]) == 100  # the steps before the kill are kept, not redone


# ---- slow: a real local Ray cluster ----------------------------------------------------------


@pytest.fixture(scope="module")
def ray_cluster():
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.mark.slow
def test_ray_batch_one_broken(ray_cluster, recordings, tmp_path, capsys):
    paths, broken = recordings
    out = tmp_path / "batch"
    rc = main(["-q", "batch", *paths, broken, "--out", str(out), "--engine", "ray", "--num-cpus", "1", *THREADS, *FIT])
    assert rc == 1
    assert "3 done, 1 failed" in capsys.readouterr().out
    by = {e["name"]: e for e in json.load(open(out / "batch.json"))["recordings"]}
    for k in range(3):
        _check_done(by[f"rec{k}"], paths[k], out)
    assert by["broken"]["state"] == "failed" and "000001.png" in by["broken"]["error"]
    pids = {by[f"rec{k}"]["worker_pid"] for k in range(3)}
    assert os.getpid() not in pids  # fitted in Ray's worker processes


@pytest.mark.slow
def test_ray_killed_worker_is_retried_from_checkpoint(ray_cluster, recordings, tmp_path):
    paths, _ = recordings
    out = str(tmp_path / "batch")
    fit = ["--field", "grid", "--max-steps", "100", "--no-rrd", "--no-results"]
    rc = []
    t = threading.Thread(
        target=lambda: rc.append(
            main(["-q", "batch", paths[0], "--out", out, "--engine", "ray", "--ray-max-retries", "1", *THREADS, *fit])
        )
    )
    t.start()
    run = os.path.join(out, "rec0")
    wf = os.path.join(out, "logs", "rec0.worker.json")
    _wait_for(lambda: os.path.exists(wf) and (B.checkpoint_step(run) or 0) > 0, "the Ray task's first checkpoint")
    pid = json.load(open(wf))["pid"]
    assert pid != os.getpid()
    os.kill(pid, signal.SIGKILL)
    t.join()
    assert rc == [0]
    e = _entry(out, "rec0")
    assert e["state"] == "done" and e["steps"] == 100 and e["resumed_from_step"] > 0 and e["worker_pid"] != pid
    assert len(json.load(open(os.path.join(run, "history.json")))["step_cost"]) == 100
