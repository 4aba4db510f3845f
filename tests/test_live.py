"""taichi_flow.Stream and `taichi-flow live`: a played recording, a folder being written, Ctrl-C,
no camera, and the live flow's error against the recording's ground truth beside an offline fit's."""

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

import capture
from capture.groundtruth import load_gt

from taichi_flow.app.cli import main
from taichi_flow.scoring.metrics import FlowScorer


@pytest.fixture(scope="module")
def rec8(tmp_path_factory):
    from capture import synthetic

    return synthetic.render(str(tmp_path_factory.mktemp("live") / "rec"), frames=8, width=160, height=120)


def _flow_keys(path):
    with np.load(path) as z:
        return {k: z[k].shape for k in z.keys()}


def _score(pairs, gt):
    """Dynamic EPE (m) of [(frame j, pixels (N, 2), flow (N, 3))] against the recording's gt flow j -> j+1."""
    sc = FlowScorer(fps=gt.fps, objects=gt.objects)
    for j, px, f in pairs:
        g, lab = gt.sample(j, px)
        sc.add(f, g, lab, j)
    return sc.result()["epe_dynamic"]


def _check_run(run, frames_expected=None):
    doc = json.load(open(os.path.join(run, "live.json")))
    fr = doc["frames"]
    keys = _flow_keys(os.path.join(run, "flow.npz"))
    for a, b in zip(fr, fr[1:]):
        n = keys[f"points_{a:06d}"][0]
        assert keys[f"flow_{a:06d}"] == (n, 3) and keys[f"pixels_{a:06d}"] == (n, 2)
        assert keys[f"flow_back_{b:06d}"] == (keys[f"points_{b:06d}"][0], 3)
    assert f"flow_{fr[-1]:06d}" not in keys  # the newest frame: no next frame yet
    if frames_expected is not None:
        assert len(fr) + doc["dropped"] == frames_expected
    return doc


def test_stream_follows_a_recording_and_beats_zero_flow(rec8):
    """The Stream's flow of each new pair, scored against gt: far below zero flow's error and
    within a loose bound of an offline fit of the same frames (its own error, same scorer), both
    without a guide (the colour flow's guide: tests/test_stream_guide.py)."""
    from taichi_flow import Stream
    from taichi_flow.analysis.query import sequence_flow
    from taichi_flow.fitting.loop import FitConfig, fit

    rec, gt = capture.open(rec8), load_gt(rec8)
    s = Stream(
        window=5, budget=0.0, min_steps=20, intrinsics=rec.intrinsics.K, config=FitConfig(max_points=3000), guide="off"
    )
    pairs, zero, prev_px = [], [], None
    for k in range(len(rec)):
        r = s.push(rec[k])
        if k == 0:
            assert r is None
            prev_px = s._win[-1].pixels
            continue
        assert r.index == k and r.prev_index == k - 1 and r.dropped == 0 and r.steps == 20
        assert r.prev_flow.shape == (len(prev_px), 3) and r.flow_back.shape == r.points.shape
        assert r.tracks.shape == (256, 3) and np.isfinite(r.tracks).all()
        pairs.append((k - 1, prev_px, r.prev_flow))
        zero.append((k - 1, prev_px, np.zeros_like(r.prev_flow)))
        prev_px = r.pixels
    tr = s.tracks()
    assert tr["points"].shape == (8, 256, 3) and list(tr["frames"]) == list(range(8))
    # confidence as the offline tracks.npz has it: 1 at the query frame, then each step's multiplied
    c = tr["confidence"]
    assert c.shape == (8, 256) and c.dtype == np.float32 and np.all((c >= 0) & (c <= 1))
    np.testing.assert_array_equal(c[0], 1)
    assert np.all(c[1:] <= c[:-1]) and c[-1].mean() < 1
    # visible / occluded against each frame's depth image, by a NumPy oracle: the nearest pixel's
    # depth d within 2 cm of the point's z (visible), more than 2 cm nearer than z (occluded)
    K = rec.intrinsics.K
    for i in range(8):
        p, d = tr["points"][i].astype(np.float64), np.asarray(rec[i].depth, np.float64)
        row = np.floor(K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2] + 0.5).astype(int)
        col = np.floor(K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2] + 0.5).astype(int)
        inside = (p[:, 2] > 0) & (row >= 0) & (row < d.shape[0]) & (col >= 0) & (col < d.shape[1])
        obs = np.where(inside, d[np.clip(row, 0, d.shape[0] - 1), np.clip(col, 0, d.shape[1] - 1)], 0)
        ret = inside & (obs > 0)
        np.testing.assert_array_equal(tr["visible"][i], ret & (np.abs(obs - p[:, 2]) <= 0.02))
        np.testing.assert_array_equal(tr["occluded"][i], ret & (p[:, 2] - obs > 0.02))
    assert tr["visible"].mean() > 0.9
    live, none = _score(pairs, gt), _score(zero, gt)
    seq = rec.to_sequence(max_points=3000)
    res = fit(seq, FitConfig(progress=False, max_points=3000, guide="off", max_steps=150))
    fl = sequence_flow(res.field, res.units, res.sequence)
    offline = _score([(j, fl[f"pixels_{j:06d}"], fl[f"flow_{j:06d}"]) for j in range(len(seq) - 1)], gt)
    assert live < 0.5 * none, (live, none)
    assert live <= 2.0 * offline + 0.002, (live, offline)


def test_stream_track_step_confidence_is_its_windows(rec8):
    """Each track step's confidence is analysis/confidence.py's for that step with its window's
    field, computed here from scratch while the field is there: the field's own flow at the
    tracks (the step taken), the signals against the new frame's fitted points at the stream's
    last truncation radius, the tabletop's 1 cm; tracks() multiplies them along the track."""
    from taichi_flow import Stream
    from taichi_flow.analysis import confidence as C
    from taichi_flow.analysis.query import flow_at
    from taichi_flow.fitting.loop import FitConfig

    steps = []

    class Spy(Stream):
        def _track_step(self, field, T, frame, points, flow, next_points):
            got = super()._track_step(field, T, frame, points, flow, next_points)
            np.testing.assert_allclose(flow_at(field, self.units, T, frame, points), flow, atol=1e-6)
            radius = self.info["radii_m"][-1]
            sig = C.pair_signals(field, self.units, T, frame, points, next_points, radius=radius)
            steps.append((got, C.confidence(sig, 0.01), next_points))
            return got

    rec = capture.open(rec8)
    s = Spy(
        window=3, budget=0.0, min_steps=5, intrinsics=rec.intrinsics.K, config=FitConfig(max_points=1000), tracks=32
    )
    results = [s.push(rec[k]) for k in range(4)]
    assert s.info["preset"] == "tabletop" and len(steps) == 3
    for (got, want, nxt), r in zip(steps, results[1:]):
        np.testing.assert_array_equal(nxt, r.points)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    c = s.tracks()["confidence"]
    # each step's within 1e-5 of its oracle (above): their product within the sum of those
    np.testing.assert_allclose(c, np.cumprod([np.ones(32)] + [w for _, w, _ in steps], axis=0), rtol=5e-5)
    assert c[-1].min() < 1


def test_live_plays_a_recording(rec8, tmp_path):
    run = str(tmp_path / "run")
    rrd = str(tmp_path / "live.rrd")
    rc = main(
        ["-q", "live", "--play", rec8, "--fps", "15", "--out", run, "--no-viewer", "--rrd", rrd, "--tracks", "32"]
    )
    assert rc == 0
    doc = _check_run(run, frames_expected=8)
    assert doc["complete"] and not doc["interrupted"] and doc["window"] == 5
    assert all(x is None or x > 0 for x in doc["latency_s"])
    with np.load(os.path.join(run, "tracks.npz")) as z:
        T = len(doc["frames"])
        assert z["points"].shape == (T, 32, 3)
        assert z["confidence"].shape == z["visible"].shape == z["occluded"].shape == (T, 32)
        assert np.all(z["confidence"][0] == 1) and np.all(z["confidence"][1:] <= z["confidence"][:-1])
        assert not np.any(z["visible"] & z["occluded"]) and z["visible"].any()
    assert not os.path.exists(os.path.join(run, ".taichi-flow-live"))
    assert os.path.getsize(rrd) > 0
    assert main(["-q", "live", "--play", rec8, "--out", run]) == 2  # not empty without --overwrite


def test_live_watches_a_folder_being_written(rec8, tmp_path):
    """Another program writes the recording into a folder frame by frame (atomic renames)."""
    src, dst, run = rec8, str(tmp_path / "incoming"), str(tmp_path / "run")
    os.makedirs(os.path.join(dst, "depth"))

    def writer():
        for name in ("camera_intrinsic.json", "meta.json"):
            shutil.copy(os.path.join(src, name), os.path.join(dst, name))
        for name in sorted(os.listdir(os.path.join(src, "depth"))):
            tmp = os.path.join(dst, "depth", ".part-" + name)
            shutil.copy(os.path.join(src, "depth", name), tmp)
            os.replace(tmp, os.path.join(dst, "depth", name))
            time.sleep(0.2)

    th = threading.Thread(target=writer)
    th.start()
    rc = main(["-q", "live", dst, "--out", run, "--idle", "4", "--tracks", "0"])
    th.join()
    assert rc == 0
    doc = _check_run(run, frames_expected=8)
    assert not os.path.exists(os.path.join(run, "tracks.npz"))
    assert doc["frames"] == sorted(doc["frames"]) and doc["frames"][-1] == 7  # a burst drops the oldest


def test_live_sigint_keeps_a_readable_flow(rec8, tmp_path):
    run = str(tmp_path / "run")
    env = {**os.environ, "TAICHI_FLOW_THREADS": "1"}
    cmd = [sys.executable, "-m", "taichi_flow.app.cli", "-q", "live", "--play", rec8, "--fps", "1", "--out", run]
    p = subprocess.Popen(cmd + ["--save-every", "0.5"], env=env, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:
            try:
                if len(json.load(open(os.path.join(run, "live.json")))["frames"]) >= 2:
                    break
            except (OSError, ValueError, KeyError):
                pass
            assert p.poll() is None, p.stderr.read()
            time.sleep(0.2)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    assert "stopped (Ctrl-C)" in err
    doc = _check_run(run)
    assert doc["interrupted"] and doc["complete"] and len(doc["frames"]) < 8


def test_live_without_a_camera_says_so_in_one_line(tmp_path, capsys):
    try:
        import pyrealsense2 as rs

        if len(rs.context().query_devices()):
            pytest.skip("a RealSense camera is connected")
    except ImportError:
        pass
    rc = main(["live", "realsense", "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "RealSense" in err[0], err
    assert not os.path.exists(tmp_path / "run")


def test_live_viewer_without_a_display_says_so_in_one_line(rec8, tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    rc = main(["live", "--play", rec8, "--out", str(tmp_path / "run"), "--viewer"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--no-viewer" in err[0], err
    assert not os.path.exists(tmp_path / "run")


# ---- batches: the frames that arrived during an update join the window at once ----------------
def test_stream_takes_a_burst_in_one_update_and_drops_nothing(rec8):
    """Six frames offered while nothing refines are one update: every one of them gets its flow
    (none dropped), the window holds all six and the frame before them for that update, then
    shrinks back; the batch's flows (30 steps over its 3 objective windows), scored against gt,
    are well below zero flow's error and no worse than the same frames pushed one by one with
    the same number of steps."""
    from taichi_flow import Stream
    from taichi_flow.fitting.loop import FitConfig

    rec, gt = capture.open(rec8), load_gt(rec8)
    s = Stream(
        window=3,
        budget=0.0,
        min_steps=5,
        intrinsics=rec.intrinsics.K,
        config=FitConfig(max_points=1000),
        tracks=16,
        max_update=None,
    )
    sizes = []
    field = s._field
    s._field = lambda win, start: (sizes.append(len(win)), field(win, start))[1]
    assert s.push(rec[0]) is None and s.push(rec[1]).index == 1
    for k in range(2, 8):
        s.offer(rec[k])
    s.min_steps = 30
    res = s.update()
    assert [r.index for r in res] == list(range(2, 8)) and [r.prev_index for r in res] == list(range(1, 7))
    assert s.dropped == 0 and all(r.dropped == 0 for r in res) and s.updates == 2
    assert sizes == [2, 7] and len(s._win) == 3
    assert s.tracks()["points"].shape == (8, 16, 3)
    pairs = [(r.prev_index, r.prev_pixels, r.prev_flow) for r in res]
    zero = [(j, p, np.zeros_like(f)) for j, p, f in pairs]
    # the same frames pushed one by one with the same steps in all (5 a push)
    one = Stream(window=3, budget=0.0, min_steps=5, intrinsics=rec.intrinsics.K, config=FitConfig(max_points=1000))
    one.push(rec[0])
    one.push(rec[1])
    each = [one.push(rec[k]) for k in range(2, 8)]
    assert one.steps == s.steps == 5 + 30
    batch, pushed = _score(pairs, gt), _score([(r.prev_index, r.prev_pixels, r.prev_flow) for r in each], gt)
    assert batch < 0.7 * _score(zero, gt) and batch <= pushed, (batch, pushed)


def test_stream_update_takes_what_it_can_refine_in_max_update(rec8):
    """Once an update's costs are measured, an update takes at most the newest frames it can
    refine within max_update seconds; the older waiting ones are dropped and counted."""
    from taichi_flow import Stream
    from taichi_flow.fitting.loop import FitConfig

    rec = capture.open(rec8)
    s = Stream(window=3, budget=0.0, min_steps=1, intrinsics=rec.intrinsics.K, config=FitConfig(max_points=500))
    s.push(rec[0])
    s.push(rec[1])
    s.max_update = 1e-6  # less than any update: one frame at a time
    for k in range(2, 7):
        s.offer(rec[k])
    res = s.update()
    assert [r.index for r in res] == [6] and s.dropped == 4 and res[0].dropped == 4
    s.max_update = None
    for k in range(7, 8):
        s.offer(rec[k])
    assert [r.index for r in s.update()] == [7] and s.dropped == 4


def test_window_order_steps_every_new_pair_first():
    """Each new pair (j, j + 1), j >= first_pair, lies in one of the first windows stepped; the
    order visits every window once."""
    from taichi_flow.fitting.stream import window_order

    for T in range(2, 20):
        W = min(5, T)
        nw = T - W + 1
        for first_pair in range(0, T - 1):
            order = window_order(nw, W, first_pair)
            assert sorted(order) == list(range(nw))
            cover = window_order(nw, W, first_pair, cover=True)
            assert order[: len(cover)] == cover
            for j in range(first_pair, T - 1):
                assert any(a <= j and j + 1 <= a + W - 1 for a in cover), (T, first_pair, j, cover)
            assert len(cover) <= -(-(T - 1 - first_pair) // max(W - 1, 1)) + 1


def test_stream_field_is_the_grid_fields_own_build(rec8):
    """The window's field, assembled from per-frame pieces: its vertices are the corners of the
    cells that frames k - reach .. k + reach occupy on the stream's origin (computed here from the
    points), and its cell table, hash and neighbour table are what GridField builds itself from
    those vertices; its warm start is chunked.grid_warm_params' (which interpolates)."""
    from taichi_flow import Stream
    from taichi_flow.engine.fields.grid import GridField
    from taichi_flow.engine.fields.grid_layout import CORNERS
    from taichi_flow.fitting.chunked import grid_warm_params
    from taichi_flow.fitting.loop import FitConfig

    rec = capture.open(rec8)
    s = Stream(
        window=4,
        budget=0.0,
        min_steps=2,
        intrinsics=rec.intrinsics.K,
        config=FitConfig(max_points=800),
        max_update=None,
    )
    checked = []
    field_fn, warm_fn = s._field, s._warm_params

    def field(win, start):
        f, gk = field_fn(win, start)
        reach, L = f.options["reach"], f.L
        assert f.options["margin"] == 0
        for k in range(len(win)):
            for lv, h in enumerate(f.cells):
                pts = np.concatenate([win[j].model for j in range(max(0, k - reach), min(len(win), k + reach + 1))])
                occ = np.unique(np.floor((pts - s._origin) / h).astype(np.int64), axis=0)
                want = np.unique((occ[:, None, :] + CORNERS[None]).reshape(-1, 3), axis=0)
                got = f.vertex_ijk[f.vertex_fl == k * L + lv]
                np.testing.assert_array_equal(got, want)
        ref = GridField(f.T, f.origin, f.vertex_ijk, f.vertex_fl, f.n_ref, **f.options)
        for a in ("_cellv", "_nbr", "_keys", "_vals"):
            np.testing.assert_array_equal(getattr(f, a).to_numpy(), getattr(ref, a).to_numpy())
        checked.append(len(win))
        return f, gk

    def warm(f, gk, start):
        got = warm_fn(f, gk, start)
        p = s._prev
        if p is not None:
            st = {"vertex_ijk": p["ijk"], "vertex_fl": p["fl"], "origin": p["origin"]}
            prev = {"params": p["params"].reshape(-1), "state": st, "field_config": {"num_frames": p["T"]}}
            want = grid_warm_params(prev, p["start"], f, start)
            assert np.abs(want).max() > 0
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
        return got

    s._field, s._warm_params = field, warm
    for k in range(6):
        s.push(rec[k])
    s.offer(rec[6])
    s.offer(rec[7])
    s.update()
    assert checked == [2, 3, 4, 4, 4, 4]
