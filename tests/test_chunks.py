"""Chunked fits (``taichi_flow.fitting.chunked``): the chunk plan and frame ownership,
the warm start, tracks across chunk boundaries, and the CLI's --chunk / --overlap checks."""

import json
import os

import numpy as np
import pytest

from taichi_flow.fitting import chunked
from taichi_flow.runs.run import ChunkedField

FRAMES = 10


# ---- the plan (no Taichi) --------------------------------------------------------------------
@pytest.mark.parametrize("T,N,K", [(10, 6, 2), (10, 4, 2), (11, 6, 3), (30, 8, 4), (7, 7, 2), (5, 9, 2)])
def test_chunks_cover_every_frame_and_owners_tile_them(T, N, K):
    plan = chunked.plan_chunks(T, N, K)
    assert plan[0][0] == 0 and plan[-1][1] == T
    for (s0, e0), (s1, e1) in zip(plan, plan[1:]):
        assert e0 - s1 == K and e1 - s1 <= N  # consecutive chunks share exactly K frames
    assert all(e - s <= N for s, e in plan) and all(e - s >= min(T, K + 1) for s, e in plan)
    own = chunked.owned_ranges(plan, K)
    assert [a for a, _ in own][1:] == [b for _, b in own][:-1] and own[0][0] == 0 and own[-1][1] == T
    owner = chunked.frame_owners(plan, K)
    for i in range(T):
        s, e = plan[owner[i]]
        assert s <= i < e
        if i < T - 1:
            assert i + 1 < e  # the forward pair i -> i+1 lies in the owner
        if i > 0:
            assert i - 1 >= s  # and the backward pair i -> i-1


def test_overlap_frames_are_split_at_their_middle():
    plan = chunked.plan_chunks(10, 6, 2)
    assert plan == [(0, 6), (4, 10)]
    assert chunked.frame_owners(plan, 2).tolist() == [0] * 5 + [1] * 5  # frame 4 to chunk 0, 5 to chunk 1
    plan = chunked.plan_chunks(12, 6, 3)
    assert plan == [(0, 6), (3, 9), (6, 12)]
    assert chunked.owned_ranges(plan, 3) == [(0, 4), (4, 7), (7, 12)]


@pytest.mark.parametrize(
    "N,K,needle",
    [
        (2, 1, "--chunk"),
        (6, 1, "--overlap"),
        (6, 6, "--overlap"),
        (6, 9, "--overlap"),
        (6.5, 2, "--chunk"),
        (True, 2, "--chunk"),
    ],
)
def test_bad_chunking_is_one_message(N, K, needle):
    with pytest.raises(ValueError) as e:
        chunked.check_chunking(N, K)
    assert needle in str(e.value) and "\n" not in str(e.value)


# ---- fits (grid field, 10 frames, 300 points, few steps) ---------------------------------------
@pytest.fixture(scope="module")
def rec10(tmp_path_factory):
    from capture import synthetic

    path = str(tmp_path_factory.mktemp("rec") / "rec10")
    synthetic.render(path, frames=FRAMES, width=160, height=120, fps=15.0, seed=5, objects=("box",))
    return path


POINTS, STEPS = 600, 80


def _cfg(**kw):
    from taichi_flow.fitting.loop import FitConfig

    return FitConfig(
        **{
            "preset": "tabletop",
            "field": "grid",
            "max_points": POINTS,
            "max_steps": STEPS,
            "lr": 2e-4,
            "progress": False,
            "arch": "cpu",
            **kw,
        }
    )


@pytest.fixture(scope="module")
def runs(rec10, tmp_path_factory):
    """The same recording fitted in one piece and in chunks of 6 frames with overlap 2."""
    import capture
    from taichi_flow.engine import runtime
    from taichi_flow.fitting.loop import fit

    runtime.init(arch="cpu", fp=32)
    seq = capture.open(rec10).to_sequence()
    d = tmp_path_factory.mktemp("runs")
    whole = fit(seq, _cfg(), out=str(d / "whole"))
    res = chunked.fit_chunked(seq, _cfg(), chunk=6, overlap=2, out=str(d / "chunks"))
    return str(d / "whole"), str(d / "chunks"), res, seq, whole


def test_chunked_run_folder_and_load_run(runs):
    from taichi_flow.runs.run import load_run

    _, path, res, seq, _ = runs
    assert res.plan == [(0, 6), (4, 10)] and res.steps == 2 * STEPS
    doc = json.load(open(os.path.join(path, "chunks.json")))
    assert [c["owned"] for c in doc["chunks"]] == [[0, 5], [5, 10]]
    for c in range(2):
        d = os.path.join(path, f"chunk_{c:03d}")
        assert os.path.exists(os.path.join(d, "field.npz"))
        assert not os.path.exists(os.path.join(d, "checkpoint.npz"))  # chunks are never resumed
    assert not os.path.exists(os.path.join(path, "checkpoint.npz"))
    run = load_run(path)
    assert run.num_frames == FRAMES and isinstance(run.field, ChunkedField)
    assert run.sequence.num_points == [POINTS] * FRAMES
    assert len(json.load(open(os.path.join(path, "history.json")))["step_cost"]) == 2 * STEPS


def test_flow_of_each_frame_comes_from_its_owner(runs):
    """ChunkedField at frame i (global time) equals the owning chunk's own field at its local time."""
    from taichi_flow.runs.run import load_field, load_run
    from taichi_flow.store.folder import RunFolder
    from taichi_flow.units import time_feature

    _, path, res, seq, _ = runs
    run = load_run(path)
    for i in (0, 4, 5, 9):
        c = 0 if i < 5 else 1
        s, e = res.plan[c]
        f_c, units, _ = load_field(RunFolder(os.path.join(path, f"chunk_{c:03d}")))
        x = run.units.to_model(run.sequence.points[i])
        for d in (+1.0,) if i == 0 else (-1.0,) if i == 9 else (+1.0, -1.0):
            got = run.field.evaluate(x, time_feature(i, FRAMES), d)
            want = f_c.evaluate(x, time_feature(i - s, e - s), d)
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)


def test_warm_start_reproduces_the_previous_chunk_on_the_overlap(runs):
    """The grid warm start: the new chunk's field, before any step, gives the previous chunk's
    flow on the shared frames (trilinear resampling between the two grids' origins: close, not
    exact), and zero-step fitting keeps it."""
    from taichi_flow.engine.fields import make_field
    from taichi_flow.fitting.loop import cap_points, model_frames
    from taichi_flow.runs.run import load_field
    from taichi_flow.store.folder import RunFolder
    from taichi_flow.units import time_feature

    _, path, res, seq, _ = runs
    f0, units, _ = load_field(RunFolder(os.path.join(path, "chunk_000")))
    prev = RunFolder(os.path.join(path, "chunk_000")).read_field()
    sub = cap_points(seq, POINTS, 0)[4:10]
    cfg = _cfg()
    f1 = make_field(cfg.field_config(), frames=model_frames(sub, units, False))
    f1.load_params(chunked.grid_warm_params(prev, 0, f1, 4))
    for g in (4, 5):
        x = units.to_model(sub.points[g - 4])
        a = f0.evaluate(x, time_feature(g, 6), +1.0)
        b = f1.evaluate(x, time_feature(g - 4, 6), +1.0)
        scale = np.abs(a).mean()
        assert scale > 1e-4  # the previous chunk learnt some flow here
        assert np.abs(a - b).mean() < 0.2 * scale, (np.abs(a - b).mean(), scale)


def _gt_tracks(rec):
    from capture.groundtruth import load_gt

    G = load_gt(rec).tracks
    sel = np.asarray(G["query_frame"]) == 0
    return G["points"][:, sel].astype(np.float64)


def test_track_across_a_boundary_matches_the_single_chunk_fit(runs, rec10):
    """Tracks from frame 0 through the boundary (chunk 1 owns frames 5..9) to frame 9, against
    the renderer's exact tracks: the chunked fit's error is within 1.5x the one-piece fit's
    + 2 mm at every frame (measured, 80 steps: 31.6 vs 23.0 mm at the boundary, 31.7 vs 32.2
    mm at frame 9, where the moving tracks moved 86 mm), and the step across the boundary is no
    jump (measured: 4.0 mm for 4 -> 5 between 4.3 and 10.0 mm; chunk 1 learnt the box's speed
    better, so the speed changes there, not the position)."""
    from taichi_flow.runs.run import load_run
    from taichi_flow.analysis.tracks import track

    whole_path, path, res, seq, _ = runs
    G = _gt_tracks(rec10)
    moving = np.linalg.norm(G[-1] - G[0], axis=1) > 0.01
    assert moving.sum() > 20
    G = G[:, moving]
    rw, rc = load_run(whole_path), load_run(path)
    tc = track(rc.field, rc.units, FRAMES, G[0], 0)
    tw = track(rw.field, rw.units, FRAMES, G[0], 0)
    ec = np.linalg.norm(tc - G, axis=2).mean(1)  # (T,) metres
    ew = np.linalg.norm(tw - G, axis=2).mean(1)
    moved = np.linalg.norm(G - G[0], axis=2).mean(1)
    assert ew[-1] < 0.7 * moved[-1], (ew, moved)  # the one-piece fit learnt the motion
    assert np.all(ec <= 1.5 * ew + 0.002), (ec, ew)
    steps = np.linalg.norm(np.diff(tc, axis=0), axis=2).mean(1)  # (T-1,) mean motion per frame
    assert steps[4] <= 2 * max(steps[3], steps[5]) + 1e-3, steps  # 4 -> 5: chunk 0's last step
    # backward tracks from the last frame cross the boundary too
    tb = track(rc.field, rc.units, FRAMES, rc.sequence.points[9][:50].astype(np.float64), 9)
    assert np.isfinite(tb).all()


def test_chunks_resampled_from_one_field_track_like_it(runs, tmp_path):
    """The chunk mechanism alone (ownership, the global-to-local time mapping, the grid warm
    start): chunks whose fields are the one-piece fit's field resampled onto their own grids
    (``grid_warm_params``, no steps) track like that field. The difference is the trilinear
    resampling between the grids' origins: measured 1-2 % of the motion; bound 15 % + 1 mm."""
    from capture.files import atomic_savez
    from taichi_flow.runs.run import load_field, load_run
    from taichi_flow.store.folder import RunFolder
    from taichi_flow.analysis.tracks import track

    whole_path, _, _, seq, _ = runs
    out = str(tmp_path / "resampled")
    chunked.fit_chunked(seq, _cfg(max_steps=0), chunk=6, overlap=2, out=out)
    whole = RunFolder(whole_path).read_field()
    for c, (s, e) in enumerate(chunked.plan_chunks(FRAMES, 6, 2)):
        d = RunFolder(os.path.join(out, f"chunk_{c:03d}"))
        f, _, _ = load_field(d)
        params = chunked.grid_warm_params(whole, 0, f, s)
        with np.load(d.file("field.npz")) as z:
            arrays = {k: z[k] for k in z.files}
        arrays["params"] = params.astype(arrays["params"].dtype)
        atomic_savez(d.file("field.npz"), arrays)
    rw, rc = load_run(whole_path), load_run(out)
    q = rw.sequence.points[0].astype(np.float64)
    tw = track(rw.field, rw.units, FRAMES, q, 0)
    tc = track(rc.field, rc.units, FRAMES, q, 0)
    moved = np.linalg.norm(tw - tw[0], axis=2).mean(1)
    diff = np.linalg.norm(tc - tw, axis=2).mean(1)
    assert moved[-1] > 0.005
    assert np.all(diff <= 0.15 * moved + 0.001), (diff, moved)


def test_cli_bad_chunk_values_exit_2(rec10, tmp_path, capsys):
    from taichi_flow.app import cli

    for argv, needle in (
        (["--chunk", "2"], "--chunk"),
        (["--chunk", "6", "--overlap", "6"], "--overlap"),
        (["--chunk", "6", "--overlap", "1"], "--overlap"),
        (["--overlap", "2"], "--chunk"),
        (["--chunk", "6"], "--chunk 6 is too short"),
    ):  # the default overlap (8) needs 9 frames
        code = cli.main(["fit", rec10, "--out", str(tmp_path / "r"), "--field", "grid", *argv])
        err = capsys.readouterr().err.strip()
        assert code == 2 and needle in err and "Traceback" not in err and len(err.splitlines()) == 1, err
        assert not os.path.exists(tmp_path / "r" / "config.json")
