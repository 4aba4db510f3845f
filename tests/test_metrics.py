"""Metrics against hand-computed numbers and identities (perfect 0, zero flow 1.0, negated 2.0)."""

import json
import math

import numpy as np
import pytest

from capture.groundtruth import load_gt
from taichi_flow.scoring import metrics as M


def _scene(seed=0, n=4000):
    """Random flow with a static background (0) and three movers spanning many speed buckets."""
    rng = np.random.default_rng(seed)
    label = rng.integers(0, 4, n).astype(np.int16)
    gt = rng.normal(size=(n, 3)) * rng.uniform(0.0, 0.06, (n, 1))
    gt[label == 0] = 0.0
    return gt.astype(np.float32), label


def test_perfect_flow_scores_zero():
    gt, label = _scene()
    m = M.score_flow(gt.copy(), gt, label, fps=30)
    assert m["epe"] == 0 and m["epe_median"] == 0 and m["acc_strict"] == 1 and m["acc_relaxed"] == 1
    assert m["threeway"]["threeway"] == 0 and m["dynamic_normalized_epe"] == 0
    assert all(o["epe"] == 0 for o in m["per_object"].values())


def test_zero_flow_normalised_one_and_negated_two():
    gt, label = _scene()
    z = M.score_flow(np.zeros_like(gt), gt, label, fps=30)
    neg = M.score_flow(-gt, gt, label, fps=30)
    assert z["dynamic_normalized_epe"] == pytest.approx(1.0, abs=1e-6)
    assert neg["dynamic_normalized_epe"] == pytest.approx(2.0, abs=1e-6)
    for name in ("1", "2", "3"):
        assert z["buckets"]["classes"][name]["dynamic_normalized"] == pytest.approx(1.0, abs=1e-6)
        assert neg["per_object"][name]["dynamic_normalized"] == pytest.approx(2.0, abs=1e-6)
    # background is static: it has no dynamic bucket, so it does not enter the class mean
    assert math.isnan(z["buckets"]["classes"]["0"]["dynamic_normalized"])
    # buckets > 0 exist in numbers: 25 of width 4 mm plus the open one
    assert len(z["buckets"]["edges"]) == 27 and z["buckets"]["edges"][-1] == math.inf


def _hand_case():
    # columns: label, gt, pred -> err, |gt|  (m / frame)
    rows = [
        (0, (0, 0, 0), (0.001, 0, 0)),  # err .001  speed 0     BS
        (0, (0, 0, 0), (0, 0.003, 0)),  # err .003  speed 0     BS
        (1, (0.015, 0, 0), (0.015, 0.002, 0)),  # err .002  speed .015  FS, bucket 1
        (1, (0.04, 0, 0), (0.03, 0, 0)),  # err .010  speed .04   FD, bucket 3
        (1, (0, 0.05, 0), (0, 0.05, 0.004)),  # err .004  speed .05   FD, bucket 3
        (2, (0, 0, 0), (0, 0, 0.002)),  # err .002  speed 0     BS (a static object)
        (3, (0.025, 0, 0), (0, 0, 0)),  # err .025  speed .025  FS, bucket 2
        (1, (0.5, 0, 0), (0.52, 0, 0)),  # err .020  speed .5    FD, bucket 3 (open); rel .04
        (-1, (0.1, 0, 0), (0, 0, 0)),  # no return: ignored
        (1, (np.nan, np.nan, np.nan), (0, 0, 0)),  # no GT: ignored
    ]
    label = np.array([r[0] for r in rows], np.int16)
    gt = np.array([r[1] for r in rows], np.float32)
    pred = np.array([r[2] for r in rows], np.float32)
    objects = {"names": {"0": "table", "1": "box", "2": "leg", "3": "ball"}, "static": ["leg"], "fps": 10}
    return pred, gt, label, objects


def test_hand_labelled_example():
    pred, gt, label, objects = _hand_case()
    # 0.3 m/s at 10 fps = 0.03 m/frame dynamic; buckets 0, .01, .02, .03, inf
    m = M.score_flow(
        pred, gt, label, fps=10, objects=objects, dynamic_speed=0.3, relaxed=0.011, bucket_width=0.01, num_buckets=3
    )
    assert m["num_points"] == 8
    assert m["epe"] == pytest.approx(0.067 / 8, abs=1e-7)
    assert m["epe_median"] == pytest.approx(0.0035, abs=1e-7)
    assert m["acc_strict"] == pytest.approx(6 / 8)  # 5 below 5 mm + one by relative error (4 %)
    assert m["acc_relaxed"] == pytest.approx(7 / 8)  # + the 10 mm error below 11 mm
    t = m["threeway"]
    assert t["BS"] == pytest.approx(0.002, abs=1e-7)
    assert t["FS"] == pytest.approx(0.0135, abs=1e-7)
    assert t["FD"] == pytest.approx(0.034 / 3, abs=1e-7)
    assert t["threeway"] == pytest.approx((0.002 + 0.0135 + 0.034 / 3) / 3, abs=1e-7)
    assert t["counts"] == {"BS": 3, "FS": 2, "FD": 3}
    box = m["buckets"]["classes"]["box"]
    assert [b["count"] for b in box["buckets"]] == [0, 1, 0, 3]
    b3 = (0.034 / 3) / (0.59 / 3)
    assert box["buckets"][3]["normalized"] == pytest.approx(b3, rel=1e-5)
    assert box["dynamic_normalized"] == pytest.approx((0.002 / 0.015 + b3) / 2, rel=1e-5)
    assert m["buckets"]["classes"]["ball"]["dynamic_normalized"] == pytest.approx(1.0, rel=1e-5)
    assert m["dynamic_normalized_epe"] == pytest.approx(((0.002 / 0.015 + b3) / 2 + 1.0) / 2, rel=1e-5)
    assert m["buckets"]["classes"]["table"]["static_epe"] == pytest.approx(0.002, abs=1e-7)
    # the reference's keys: moving = |gt| >= 2 mm/frame
    assert m["epe_dynamic"] == pytest.approx(0.061 / 5, abs=1e-7)
    assert m["epe_static"] == pytest.approx(0.002, abs=1e-7)
    assert m["rel_dynamic"] == pytest.approx((0.002 / 0.015 + 0.25 + 0.08 + 1.0 + 0.04) / 5, rel=1e-5)
    po = m["per_object"]
    assert po["2"]["name"] == "leg" and not po["2"]["foreground"] and po["1"]["foreground"]
    assert po["1"]["epe_dynamic"] == pytest.approx(0.034 / 3, abs=1e-7) and po["1"]["dynamic_count"] == 3
    assert "box" in M.format_table(m) and "threeway" in M.format_table(m)


def test_lists_pool_frames_and_report_per_frame():
    pred, gt, label, objects = _hand_case()
    a = M.score_flow([pred[:4], pred[4:]], [gt[:4], gt[4:]], [label[:4], label[4:]], fps=10, objects=objects)
    b = M.score_flow(pred, gt, label, fps=10, objects=objects)
    assert a["epe"] == pytest.approx(b["epe"])
    assert (
        a["threeway"]["threeway"] == pytest.approx(b["threeway"]["threeway"])
        and a["threeway"]["counts"] == b["threeway"]["counts"]
    )
    assert a["per_frame"]["0"] == pytest.approx(0.016 / 4) and "per_frame" not in b


def test_lidar_preset_and_bad_input():
    pred, gt, label, _ = _hand_case()
    m = M.score_flow(pred, gt, label, fps=10, preset="lidar")
    assert m["dynamic_threshold_m_per_frame"] == pytest.approx(0.05) and m["strict_m"] == 0.05
    assert len(m["buckets"]["edges"]) == 52  # 50 x 0.04 + [2.0, inf): 51 buckets
    with pytest.raises(ValueError, match="preset"):
        M.score_flow(pred, gt, label, fps=10, preset="nope")
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        M.score_flow(pred[:3], gt, label, fps=10)
    bad = pred.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        M.score_flow(bad, gt, label, fps=10)


def test_tracks_hand_case():
    T, Q = 3, 2
    gt = np.zeros((T, Q, 3), np.float32)
    pred = gt.copy()
    pred[1, 0, 0] = 0.0015
    pred[2, 0, 1] = 0.03
    pred[0, 1, 2] = 0.005
    pred[2, 1, 0] = 9.0  # invisible: not scored
    pred[0, 0, 0] = 9.0  # query frame of track 0: not scored
    vis = np.ones((T, Q), bool)
    vis[2, 1] = False
    m = M.score_tracks(pred, gt, vis, np.array([0, 1]))
    # scored errors .0015, .03, .005; thresholds 1, 2, 4, 8, 16 mm -> 0, 1/3, 1/3, 2/3, 2/3
    assert m["track_apd"] == pytest.approx(0.4)
    assert m["track_median_error"] == pytest.approx(0.005, abs=1e-7)
    assert m["track_within_2cm_last"] == 0.0 and m["track_points_scored"] == 3
    m10 = M.score_tracks(pred, gt, vis, np.array([0, 1]), base=0.01)  # 1..16 cm: .0015, .005 in; .03 in at 4 cm
    assert m10["track_apd"] == pytest.approx((2 / 3 + 2 / 3 + 1 + 1 + 1) / 5)
    nanpred = pred.copy()
    nanpred[1, 0] = np.nan  # a lost track is a miss, not skipped
    assert M.score_tracks(nanpred, gt, vis, np.array([0, 1]))["track_apd"] == pytest.approx(
        (0 + 0 + 0 + 1 / 3 + 1 / 3) / 5
    )


def test_tracks_match_reference_definition():
    """With every query at frame 0 the numbers are the PyTorch reference's evaluate_tracks."""
    rng = np.random.default_rng(3)
    gt = rng.normal(size=(6, 50, 3)).astype(np.float32)
    pred = gt + rng.normal(scale=0.01, size=gt.shape)
    vis = rng.random((6, 50)) > 0.2
    m = M.score_tracks(pred, gt, vis, np.zeros(50, int))
    err = np.linalg.norm(pred - gt, axis=-1)
    v = vis.copy()
    v[0] = False
    ev = err[v]
    assert m["track_median_error"] == pytest.approx(np.median(ev))
    assert m["track_apd"] == pytest.approx(np.mean([(ev < t).mean() for t in (0.001, 0.002, 0.004, 0.008, 0.016)]))
    assert m["track_within_2cm_last"] == pytest.approx((err[-1][v[-1]] < 0.02).mean())


def _write_gt(root, n=2, H=4, W=5, tracks=True):
    g = root / "gt"
    g.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(n):
        f = rng.normal(size=(H, W, 3)).astype(np.float32)
        f[0, 0] = np.nan
        np.save(g / f"flow_{i:06d}.npy", f)
        lab = rng.integers(-1, 3, (H, W)).astype(np.int16)
        np.save(g / f"label_{i:06d}.npy", lab)
    np.save(g / f"label_{n:06d}.npy", np.zeros((H, W), np.int16))  # the last frame has labels, no flow
    (g / "objects.json").write_text(
        json.dumps(
            {"names": {"0": "table", "1": "box", "2": "cloth"}, "fps": 15, "static": [], "deformable": ["cloth"]}
        )
    )
    if tracks:
        np.savez(
            g / "tracks.npz",
            points=np.zeros((n + 1, 7, 3), np.float32),
            visible=np.ones((n + 1, 7), bool),
            label=np.ones(7, np.int64),
            query_frame=np.zeros(7, np.int64),
        )
    return g


def test_load_gt_reads_layout(tmp_path):
    g = _write_gt(tmp_path)
    gt = load_gt(str(tmp_path))
    assert len(gt) == 2 and gt.fps == 15.0 and gt.objects["deformable"] == ["cloth"]
    assert gt.flow(0).shape == (4, 5, 3) and gt.flow(0).dtype == np.float32 and np.isnan(gt.flow(0)[0, 0]).all()
    assert gt.label(1).dtype == np.int16
    np.testing.assert_array_equal(gt.label(1), np.load(g / "label_000001.npy"))
    assert gt.tracks["points"].shape == (3, 7, 3) and gt.tracks["visible"].all()
    f, lab = gt.sample(1, np.array([[1, 2], [3, 4]]))
    np.testing.assert_array_equal(f, gt.flow(1)[[1, 3], [2, 4]])
    # scoring a run's flow.npz at its pixels: perfect prediction -> 0
    pix = np.array([[r, c] for r in range(4) for c in range(5)], np.int32)
    flow = {f"flow_{i:06d}": np.nan_to_num(gt.flow(i).reshape(-1, 3)) for i in range(2)}
    flow.update({f"pixels_{i:06d}": pix for i in range(2)})
    m = M.score_flow_npz(flow, gt)
    assert m["epe"] == 0 and m["fps"] == 15.0
    assert load_gt(str(g)).fps == 15.0  # the gt folder itself works too


def test_load_gt_errors_name_the_file(tmp_path):
    with pytest.raises(ValueError, match="ground-truth folder"):
        load_gt(str(tmp_path))
    g = _write_gt(tmp_path / "a")
    (g / "label_000001.npy").unlink()
    with pytest.raises(ValueError, match="label_000001.npy"):
        load_gt(str(tmp_path / "a"))
    g = _write_gt(tmp_path / "b")
    np.save(g / "flow_000001.npy", np.zeros((4, 5), np.float32))
    with pytest.raises(ValueError, match="flow_000001.npy"):
        load_gt(str(tmp_path / "b"))
    g = _write_gt(tmp_path / "c")
    (g / "objects.json").write_text("{not json")
    with pytest.raises(ValueError, match="objects.json"):
        load_gt(str(tmp_path / "c"))
    g = _write_gt(tmp_path / "d", tracks=False)
    np.savez(g / "tracks.npz", points=np.zeros((3, 7, 3)))
    with pytest.raises(ValueError, match="tracks.npz.*visible"):
        load_gt(str(tmp_path / "d"))
    g = _write_gt(tmp_path / "e")
    (g / "flow_000000.npy").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="flow_000000.npy"):
        load_gt(str(tmp_path / "e"))


def test_write_metrics_strict_json(tmp_path):
    pred, gt, label, objects = _hand_case()
    m = M.score_flow(pred, gt, label, fps=10, objects=objects)
    p = tmp_path / "metrics.json"
    M.write_metrics(str(p), m)
    back = json.loads(p.read_text())  # NaN would have made this non-standard JSON
    assert back["epe"] == pytest.approx(m["epe"])
    assert back["buckets"]["classes"]["table"]["dynamic_normalized"] is None
    assert back["buckets"]["edges"][-1] is None  # inf -> null
