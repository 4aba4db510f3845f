"""Chunked fits: the frames a chunk owns at its end get the motion its interior frames get (the
overlap holds a window's margin on both sides of every owned frame), and a chunked fit killed
mid-chunk resumes (its finished chunks kept) to the uninterrupted fit's result."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from taichi_flow.fitting import chunked

FRAMES, CHUNK = 16, 12  # rec16's frames; chunks of 12 frames (the default overlap: 8)
FIT = ["--field", "grid", "--max-points", "600", "--lr", "2e-4", "--no-rrd", "--no-results", "--quiet"]


# ---- the plan (no Taichi) --------------------------------------------------------------------
@pytest.mark.parametrize("T,N,W", [(60, 20, 5), (16, 12, 5), (30, 9, 5), (20, 8, 3), (40, 13, 4)])
def test_every_owned_frame_has_a_window_of_its_chunk_on_both_sides(T, N, W):
    """With the default overlap, each owned frame has W - 1 frames of its owner before it and
    after it, except where the recording itself begins or ends: the frames where a window's
    terms all fit (docs/objective.md §2.4)."""
    K = chunked.default_overlap(N, W)
    assert chunked.margin_note(K, W) is None
    plan = chunked.plan_chunks(T, N, K)
    owner = chunked.frame_owners(plan, K)
    for i in range(T):
        s, e = plan[owner[i]]
        assert i - s >= min(W - 1, i), (i, plan[owner[i]])
        assert e - 1 - i >= min(W - 1, T - 1 - i), (i, plan[owner[i]])


def test_a_smaller_overlap_misses_the_margin_and_says_so():
    """The old default (4 at window 5) leaves chunk 1's last owned frame 2 frames before its end."""
    plan = chunked.plan_chunks(60, 20, 4)
    own = chunked.owned_ranges(plan, 4)
    assert plan[1][1] - own[1][1] == 2  # frame 33 is chunk 1's (16-35) last owned
    note = chunked.margin_note(4, 5)
    assert "--overlap 4" in note and "8" in note and "\n" not in note
    with pytest.raises(ValueError, match="--chunk 8 is too short"):
        chunked.default_overlap(8, 5)


# ---- fits (grid field, 16 or 24 frames at 160x120, 600 points) -------------------------------
@pytest.fixture(scope="module")
def rec16(tmp_path_factory):
    from capture import synthetic

    path = str(tmp_path_factory.mktemp("rec") / "rec16")
    synthetic.render(path, frames=FRAMES, width=160, height=120, fps=15.0, seed=5, objects=("box",))
    return path


def _per_frame_motion(run_path, rec_path):
    """(T - 1,) mean predicted over mean true flow magnitude at the pixels that move >= 2 mm in the
    renderer's ground truth (the oracle), frame i -> i + 1."""
    import capture
    from capture.geometry import valid_depth_mask
    from capture.groundtruth import load_gt
    from taichi_flow.analysis.query import flow_image
    from taichi_flow.runs.run import load_run

    run = load_run(run_path)
    rec, gt = capture.open(rec_path), load_gt(rec_path)
    drange = tuple(run.sequence.meta.get("preprocessing", {}).get("depth_range", (0.0, np.inf)))
    out = []
    for i in range(run.num_frames - 1):
        depth = rec[i].depth
        img = flow_image(run.field, run.units, run.num_frames, i, depth, rec.intrinsics.K, depth_range=drange)
        g = gt.flow(i)
        ok = valid_depth_mask(np.asarray(depth, np.float32), depth_range=drange) & np.isfinite(g).all(-1)
        p, g = img[ok], g[ok]
        mv = np.linalg.norm(g, axis=1) >= 0.002
        assert mv.sum() > 50
        out.append(np.linalg.norm(p[mv], axis=1).mean() / np.linalg.norm(g[mv], axis=1).mean())
    return np.array(out)


@pytest.fixture(scope="module")
def rec24(tmp_path_factory):
    """24 frames of the default tabletop scene (its objects move all through)."""
    from capture import synthetic

    path = str(tmp_path_factory.mktemp("rec") / "rec24")
    synthetic.render(path, frames=24, width=160, height=120, fps=15.0, seed=5)
    return path


def test_owned_end_frames_move_as_the_interior_does(rec24, tmp_path):
    """`fit --chunk 12` (the default overlap) on 24 frames, 40 steps a chunk: at the last frame
    each chunk owns, the predicted motion (against the renderer's flow, the oracle) is no less
    than 0.8 x the median of the frames a window inside the chunks. Measured: 0.80, 0.74, 0.79
    at frames 7, 11, 15 against a median of 0.78. Before (overlap 4, the next chunk warm-started
    from the previous one's unfitted last frame, not regressed onto the guide) frame 17, 2
    frames before chunk 1's end, predicted 0.46 (0.75 around it)."""
    from taichi_flow.app.cli import main

    run = tmp_path / "run"
    assert main(["fit", rec24, "--out", str(run), "--chunk", str(CHUNK), "--max-steps", "40", *FIT]) == 0
    doc = json.load(open(run / "chunks.json"))
    assert doc["overlap"] == chunked.min_overlap(5) and doc["complete"] is True
    ratio = _per_frame_motion(str(run), rec24)
    ends = [c["owned"][1] - 1 for c in doc["chunks"][:-1]]  # the last frame each chunk but the last owns
    inner = [i for c in doc["chunks"] for i in range(c["start"] + 4, c["stop"] - 5) if i not in ends]
    assert len(ends) == 3 and inner
    ref = float(np.median(ratio[inner]))
    assert ref > 0.5, ratio  # the fit learnt the motion inside the chunks
    assert all(ratio[i] >= 0.8 * ref for i in ends), (ratio, ends, inner)


def test_cli_refuses_a_chunk_too_short_for_the_default_overlap(rec16, tmp_path, capsys):
    from taichi_flow.app.cli import main

    code = main(["fit", rec16, "--out", str(tmp_path / "r"), "--chunk", "8", *FIT])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "--chunk 8" in err and "--overlap" in err and len(err.splitlines()) == 1, err
    assert not os.path.exists(tmp_path / "r" / "chunks.json")


# ---- kill and resume -----------------------------------------------------------------------
def _fit_one_thread(*argv):
    """``taichi-flow -q fit ARGV`` in a process of its own on one Taichi thread, so that two fits
    run the same kernels in the same order (with two threads the gradient's atomic adds land in
    another order each run, and Adam turns near-zero gradients' rounding into steps as large as
    the weights'): (returncode, stderr)."""
    r = subprocess.run(
        [sys.executable, "-m", "taichi_flow.app.cli", "-q", "fit", *argv],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        timeout=600,
        env={**os.environ, "TAICHI_FLOW_THREADS": "1"},
    )
    return r.returncode, r.stderr


def _chunk_done(run, c):
    try:
        with open(run / "chunks.json") as f:
            return bool(json.load(f)["chunks"][c]["done"])
    except (OSError, ValueError, KeyError, IndexError):
        return False


@pytest.mark.slow
def test_sigkill_mid_chunk_then_resume_keeps_the_done_chunks(rec16, tmp_path):
    """A real `taichi-flow fit --chunk` killed with SIGKILL once chunk 0 is done and chunk 1 has a
    checkpoint, then `--resume`d: chunk 0's folder is kept as it was (not fitted again), chunk 1
    continues from its checkpoint, and every chunk's weights equal the uninterrupted fit's."""
    args = ["--chunk", str(CHUNK), "--max-steps", "24", "--checkpoint-every", "1", *FIT]
    whole = tmp_path / "whole"
    code, err = _fit_one_thread(rec16, "--out", str(whole), *args)
    assert code == 0, err
    run = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "taichi_flow.app.cli", "fit", rec16, "--out", str(run), *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, "TAICHI_FLOW_THREADS": "1"},
    )
    try:
        while proc.poll() is None and not (_chunk_done(run, 0) and (run / "chunk_001" / "checkpoint.npz").exists()):
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the fit ended before it could be killed"
    assert not _chunk_done(run, 1) and not (run / "chunk_001" / "field.npz").exists()
    kept = (run / "chunk_000" / "field.npz").stat().st_mtime_ns
    with np.load(run / "chunk_001" / "checkpoint.npz") as z:
        assert 0 < int(json.loads(str(z["state"]))["step"]) < 24  # killed mid-chunk
    from taichi_flow.runs.run import RunError, load_run

    with pytest.raises(RunError, match="--resume"):  # an unfinished chunked run is no result
        load_run(str(run))
    code, err = _fit_one_thread(rec16, "--out", str(run), *args, "--resume")
    assert code == 0, err
    assert (run / "chunk_000" / "field.npz").stat().st_mtime_ns == kept  # kept, not fitted again
    doc, ref = json.load(open(run / "chunks.json")), json.load(open(whole / "chunks.json"))
    assert doc["complete"] and [c["done"] for c in doc["chunks"]] == [True] * len(ref["chunks"])
    assert [r["steps"] for r in doc["results"]] == [r["steps"] for r in ref["results"]] == [24] * len(ref["chunks"])
    for c in range(len(ref["chunks"])):
        with np.load(run / f"chunk_{c:03d}" / "field.npz") as a, np.load(whole / f"chunk_{c:03d}" / "field.npz") as b:
            np.testing.assert_allclose(a["params"], b["params"], rtol=1e-4, atol=1e-6)
        assert not (run / f"chunk_{c:03d}" / "checkpoint.npz").exists()
    h, hw = json.load(open(run / "history.json")), json.load(open(whole / "history.json"))
    np.testing.assert_allclose(h["step_cost"], hw["step_cost"], rtol=1e-4)
    rw, rr = load_run(str(whole)), load_run(str(run))
    x = rw.units.to_model(rw.sequence.points[7])
    from taichi_flow.units import time_feature

    np.testing.assert_allclose(
        rr.field.evaluate(x, time_feature(7, FRAMES), 1.0),
        rw.field.evaluate(x, time_feature(7, FRAMES), 1.0),
        rtol=1e-4,
        atol=1e-6,
    )


def test_resume_refuses_another_chunking(rec16, tmp_path, capsys):
    """--resume of a chunked run with another --chunk, or without --chunk: one line, exit 2."""
    from taichi_flow.app.cli import main

    run = tmp_path / "run"
    assert main(["fit", rec16, "--out", str(run), "--chunk", str(CHUNK), "--max-steps", "2", *FIT]) == 0
    capsys.readouterr()
    for extra, needle in ((["--chunk", "13"], "--chunk"), ([], "--chunk 12 --overlap 8")):
        code = main(["fit", rec16, "--out", str(run), "--max-steps", "2", *FIT, *extra, "--resume"])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and needle in err[-1] and "Traceback" not in "".join(err), err


@pytest.mark.slow
def test_resume_refits_a_chunk_stopped_before_its_first_checkpoint(rec16, tmp_path):
    """The state a kill leaves when chunk 1 had written its config.json and sequence.npz but no
    checkpoint yet (made from a finished run: chunk 1 marked not done, its results removed):
    `--resume` keeps chunk 0 and fits chunk 1 again from step 0, to the same weights."""
    run = tmp_path / "run"
    args = ["--chunk", str(CHUNK), "--max-steps", "16", *FIT]
    code, err = _fit_one_thread(rec16, "--out", str(run), *args)
    assert code == 0, err
    with np.load(run / "chunk_001" / "field.npz") as z:
        want = z["params"].copy()
    doc = json.load(open(run / "chunks.json"))
    doc["chunks"][1]["done"], doc["complete"] = False, False
    del doc["chunks"][1]["result"], doc["results"]
    with open(run / "chunks.json", "w") as f:
        json.dump(doc, f)
    for name in ("field.npz", "history.json"):
        os.remove(run / "chunk_001" / name)
    os.remove(run / "history.json")
    kept = (run / "chunk_000" / "field.npz").stat().st_mtime_ns
    code, err = _fit_one_thread(rec16, "--out", str(run), *args, "--resume")
    assert code == 0, err
    assert (run / "chunk_000" / "field.npz").stat().st_mtime_ns == kept
    with np.load(run / "chunk_001" / "field.npz") as z:
        np.testing.assert_allclose(z["params"], want, rtol=1e-4, atol=1e-6)
    assert json.load(open(run / "chunks.json"))["complete"] is True
