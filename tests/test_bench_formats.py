"""Benchmarks' own files: TAPVid-3D npz (scoring, export), DeepDeform .sflow/.oflow (reading,
scoring), format detection, and the PLY export's flow attributes read back by Open3D."""

import os
import struct

import numpy as np
import pytest

from taichi_flow.scoring import bench_formats as B


# ---- TAPVid-3D metrics on arrays whose answer is worked out by hand -------------------------


def _plane_tracks(T=5, Q=4, z=2.0, seed=0):
    rng = np.random.default_rng(seed)
    g = np.zeros((T, Q, 3))
    g[..., :2] = rng.uniform(-0.5, 0.5, (T, Q, 2))
    g[..., 2] = z
    return g


def test_tapvid3d_perfect_tracks_score_one_and_median_scaling_removes_scale():
    g = _plane_tracks(T=6, Q=9)
    g[..., 2] = np.random.default_rng(1).uniform(1, 3, g.shape[:2])
    occ = np.random.default_rng(2).random(g.shape[:2]) < 0.3
    intr = np.array([200.0, 220.0, 128.0, 100.0])
    m = B.tapvid3d_metrics(occ, g, occ, g, intr, "median")
    assert m["average_jaccard"] == 1 and m["average_pts_within_thresh"] == 1 and m["occlusion_accuracy"] == 1
    m2 = B.tapvid3d_metrics(occ, g, occ, 2 * g, intr, "median")  # twice too far, every point
    assert m2["scale_factor"] == pytest.approx(0.5)
    assert m2["average_jaccard"] == pytest.approx(1) and m2["average_pts_within_thresh"] == pytest.approx(1)
    m3 = B.tapvid3d_metrics(occ, g, occ, 2 * g, intr, "none")
    assert m3["average_pts_within_thresh"] == 0  # 1 to 3 m off, beyond every threshold


def test_tapvid3d_known_offsets_give_the_hand_computed_scores():
    # fx = fy = 256 px at the evaluation resolution, every point at z = 2 m: one pixel is 2/256 m.
    T, Q, px = 5, 4, 2.0 / 256
    g = _plane_tracks(T, Q)
    err_px = np.array([0.0, 3.0, 3.0, 20.0])  # track j is off by err_px[j] pixels along x, every frame
    p = g.copy()
    p[..., 0] += err_px * px
    gt_occ = np.zeros((T, Q), bool)
    gt_occ[3:, 0] = True  # track 0 hidden on frames 3, 4; predicted visible everywhere
    intr, s = B.eval_intrinsics([512.0, 512.0, 256.0, 256.0], (512, 640))  # smallest side 512 -> 256
    assert s == 0.5 and list(intr) == [256, 256, 128, 128]
    m = B.tapvid3d_metrics(gt_occ, g, np.zeros((T, Q), bool), p, intr, "none")
    # 18 visible ground-truth points; within 1, 2 px: track 0's 3 visible; within 4, 8, 16 px: + tracks 1, 2
    assert [m[f"pts_within_{d}"] for d in (1, 2, 4, 8, 16)] == pytest.approx([3 / 18, 3 / 18] + [13 / 18] * 3)
    assert m["average_pts_within_thresh"] == pytest.approx(45 / 90)
    # Jaccard = TP / (visible + FP); FP = predicted visible and (hidden or not within): 2 + 15, then 2 + 5
    assert m["jaccard_1"] == pytest.approx(3 / 35) and m["jaccard_16"] == pytest.approx(13 / 25)
    assert m["average_jaccard"] == pytest.approx((2 * 3 / 35 + 3 * 13 / 25) / 5)
    assert m["occlusion_accuracy"] == pytest.approx(18 / 20)


def test_tapvid3d_file_checks(tmp_path):
    f = str(tmp_path / "v.npz")
    np.savez(f, tracks_XYZ=np.zeros((3, 2, 3), np.float32), visibility=np.ones((3, 2), bool))
    with pytest.raises(B.BenchmarkFileError, match=r"v\.npz: not a TAPVid-3D file: no queries_xyt, fx_fy_cx_cy"):
        B.load_tapvid3d(f)
    np.savez(
        f,
        tracks_XYZ=np.zeros((3, 2, 3), np.float32),
        visibility=np.ones((3, 2), bool),
        queries_xyt=np.array([[1, 1, 0], [1, 1, 7]], np.float32),
        fx_fy_cx_cy=np.ones(4, np.float32),
    )
    with pytest.raises(B.BenchmarkFileError, match="query frames outside 0..2"):
        B.load_tapvid3d(f)


# ---- DeepDeform flow images -------------------------------------------------------------------


def _write_raw(path, flow):
    """The layout as DeepDeform's utils.save_flow writes it, written here with struct (independent
    of bench_formats.write_flow_file): uint32 width, height, channels, then float32 [C, H, W]."""
    c, h, w = flow.shape
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "wb") as f:
        f.write(struct.pack("III", w, h, c))
        f.write(struct.pack("f" * flow.size, *flow.astype(np.float32).ravel()))


def test_flow_files_read_and_write_the_binary_layout(tmp_path):
    flow = np.arange(2 * 3 * 5, dtype=np.float32).reshape(2, 3, 5)
    flow[1, 2, 4] = np.nan
    p = str(tmp_path / "a.oflow")
    _write_raw(p, flow)
    got = B.read_flow_file(p, 2)
    assert got.shape == (2, 3, 5) and np.array_equal(got, flow, equal_nan=True)
    q = str(tmp_path / "b.sflow")
    B.write_flow_file(q, np.ones((3, 4, 2)))
    with open(q, "rb") as f:
        raw = f.read()
    assert struct.unpack("III", raw[:12]) == (2, 4, 3) and len(raw) == 12 + 4 * 24
    with pytest.raises(B.BenchmarkFileError, match=r"b\.sflow: 3 channels, a \.oflow has 2"):
        B.read_flow_file(q, 2)
    with open(q, "wb") as f:
        f.write(raw[:-4])
    with pytest.raises(B.BenchmarkFileError, match=r"b\.sflow: holds 104 bytes; its header \(2 x 4 x 3\) needs 108"):
        B.read_flow_file(q)


def test_deepdeform_pairs_and_format_detection(tmp_path):
    seq = tmp_path / "seq000"
    _write_raw(str(seq / "scene_flow" / "shirt_000000_000002.sflow"), np.zeros((3, 2, 2)))
    _write_raw(str(seq / "optical_flow" / "shirt_000000_000002.oflow"), np.zeros((2, 2, 2)))
    _write_raw(str(seq / "optical_flow" / "000001_000003.oflow"), np.zeros((2, 2, 2)))
    os.makedirs(seq / "mask")
    (seq / "mask" / "000000.png").write_bytes(b"")
    pairs = B.deepdeform_pairs(str(seq))
    assert [(p["object"], p["source"], p["target"], bool(p["sflow"]), bool(p["oflow"])) for p in pairs] == [
        ("", 1, 3, False, True),
        ("shirt", 0, 2, True, True),
    ]
    assert pairs[1]["mask"].endswith(os.path.join("mask", "000000.png")) and pairs[0]["mask"] is None
    assert B.detect_format(str(seq)) == "deepdeform"
    os.makedirs(seq / "gt")
    with pytest.raises(B.BenchmarkFileError, match="more than one format.*deepdeform, ours"):
        B.detect_format(str(seq))
    npz = str(tmp_path / "v.npz")
    np.savez(npz, tracks_XYZ=np.zeros((1, 1, 3)))
    assert B.detect_format(npz) == "tapvid3d"
    with pytest.raises(B.BenchmarkFileError, match="no ground truth found"):
        B.detect_format(str(tmp_path / "seq000" / "mask"))


# ---- a fitted run scored against files in those formats ---------------------------------------


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    pytest.importorskip("open3d", reason="the synthetic renderer needs Open3D")
    from capture import synthetic
    from taichi_flow.app.cli import main

    root = tmp_path_factory.mktemp("bench")
    rec = str(root / "rec")
    synthetic.render(rec, frames=4, width=96, height=72, fps=15.0, seed=3)
    run = str(root / "run")
    assert main(["-q", "fit", rec, "--out", run, "--max-steps", "10", "--no-rrd"]) == 0
    return rec, run, root


def _queries(rec, frames=(0, 2), step=9):
    """Query pixels on a grid of the given frames, lifted with their depth: (points, pixels, frame)."""
    import capture
    from taichi_flow.analysis.tracks import grid_points

    r = capture.open(rec)
    out = [(*grid_points(r[f].depth, r.intrinsics.K, step=step), f) for f in frames]
    pts = np.concatenate([o[0] for o in out])
    pix = np.concatenate([o[1] for o in out])
    qf = np.concatenate([np.full(len(o[0]), o[2]) for o in out])
    return pts.astype(np.float32), pix, qf, r


@pytest.mark.slow
def test_tapvid3d_eval_of_a_run_against_its_own_and_shifted_tracks(fitted, tmp_path):
    import cv2
    from taichi_flow.app.cli import main
    from taichi_flow.runs.run import load_run
    from taichi_flow.analysis.tracks import visibility

    rec, run_dir, _ = fitted
    pts, pix, qf, r = _queries(rec)
    run = load_run(run_dir)
    tr = run.track(pts, qf)  # what the run predicts from these 3-D queries
    vis = visibility(tr, lambda i: r[i].depth, r.intrinsics.K)
    K = r.intrinsics.K
    base = dict(
        queries_xyt=np.stack([pix[:, 1], pix[:, 0], qf], 1).astype(np.float32),
        fx_fy_cx_cy=np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], np.float32),
    )
    gt = str(tmp_path / "own.npz")
    np.savez(gt, tracks_XYZ=tr, visibility=vis, **base)
    assert main(["eval", run_dir, "--gt", gt]) == 0  # detected as TAPVid-3D
    import json

    with open(os.path.join(run_dir, "metrics.json")) as f:
        m = json.load(f)
    assert m["format"] == "tapvid3d" and m["num_queries"] == len(pts)
    for sec in (m, m["metric"]):
        assert sec["average_jaccard"] == 1 and sec["average_pts_within_thresh"] == 1 and sec["occlusion_accuracy"] == 1

    # off by 3 px (at the 256 px evaluation size) along x on every frame but the query's own:
    # within 4, 8, 16 px, not 1, 2 px, except on the query frames
    hw = (72, 96)
    s = 256 / min(hw)
    f_eval = np.sqrt(K[0, 0] * K[1, 1]) * s
    shifted = tr.astype(np.float64).copy()
    off = 3.0 * shifted[..., 2] / f_eval
    at_query = np.zeros(vis.shape, bool)
    at_query[qf, np.arange(len(qf))] = True
    shifted[..., 0] += np.where(at_query, 0.0, off)
    ok, jpg = cv2.imencode(".jpg", np.zeros((*hw, 3), np.uint8))  # the released files carry the video
    images = np.empty(len(tr), object)
    images[:] = [jpg.tobytes()] * len(tr)
    gt2 = str(tmp_path / "shifted.npz")
    np.savez(gt2, tracks_XYZ=shifted.astype(np.float32), visibility=vis, images_jpeg_bytes=images, **base)
    assert main(["eval", run_dir, "--gt", gt2, "--format", "tapvid3d"]) == 0
    with open(os.path.join(run_dir, "metrics.json")) as f:
        m = json.load(f)["metric"]
    n_vis, n_q = vis.sum(), (vis & at_query).sum()
    assert 0 < n_q < n_vis
    assert [m[f"pts_within_{d}"] for d in (1, 2, 4, 8, 16)] == pytest.approx([n_q / n_vis] * 2 + [1] * 3)
    assert m["jaccard_1"] == pytest.approx(n_q / (2 * n_vis - n_q)) and m["jaccard_4"] == 1
    assert m["occlusion_accuracy"] == 1


@pytest.mark.slow
def test_tapvid3d_export_reads_back_with_the_benchmarks_loading_conventions(fitted, tmp_path, capsys):
    from taichi_flow.app.cli import main

    rec, run_dir, _ = fitted
    out = str(tmp_path / "exp")
    assert main(["export", run_dir, "--format", "tapvid3d", "--out", out]) == 0
    f = os.path.join(out, "run", "tapvid3d.npz")
    with open(f, "rb") as in_f:  # as tapnet's tapvid3d/evaluation/evaluate_model.py reads a prediction
        z = np.load(in_f, allow_pickle=True)
        xyz, vis, q, intr = z["tracks_XYZ"], z["visibility"], z["queries_xyt"], z["fx_fy_cx_cy"]
        images = z["images_jpeg_bytes"]  # as it reads a ground-truth file: the video, for its size
    with np.load(os.path.join(run_dir, "tracks.npz")) as t:
        points, visible, qf = t["points"], t["visible"], t["query_frame"]
    T, Q, _ = points.shape
    assert xyz.shape == (T, Q, 3) and xyz.dtype == np.float32 and np.array_equal(xyz, points)
    assert vis.shape == (T, Q) and vis.dtype == bool and np.array_equal(vis, visible)
    assert q.shape == (Q, 3) and q.dtype == np.float32 and intr.shape == (4,)
    import io
    from PIL import Image

    with io.BytesIO(images[0]) as b:
        hw = np.array(Image.open(b).convert("RGB")).shape[:2]
    import capture

    r = capture.open(rec)
    assert len(images) == T and hw == r.intrinsics.image_size
    with io.BytesIO(images[1]) as b:  # the recording's own colour frame, JPEG-compressed
        assert np.abs(np.array(Image.open(b).convert("RGB")).astype(int) - r[1].color).mean() < 8
    tyx = q[..., ::-1]  # evaluate_model.py passes query_points=queries_xyt[..., ::-1] (t, y, x)
    assert np.array_equal(tyx[:, 0], qf)
    # the query pixel is the query point seen through fx_fy_cx_cy
    p = points[qf, np.arange(Q)]
    assert np.allclose(intr[0] * p[:, 0] / p[:, 2] + intr[2], q[:, 0], atol=1e-3)
    assert np.allclose(intr[1] * p[:, 1] / p[:, 2] + intr[3], q[:, 1], atol=1e-3)
    # and the run scored against its own export: every visible point within every threshold
    assert main(["eval", run_dir, "--gt", f]) == 0
    assert "average_pts_within_thresh" in capsys.readouterr().out
    with open(os.path.join(run_dir, "metrics.json")) as fh:
        import json

        assert json.load(fh)["metric"]["average_pts_within_thresh"] == 1
    assert main(["export", run_dir, "--format", "tapvid3d", "--no-tracks", "--out", str(tmp_path / "x")]) == 2


@pytest.mark.slow
def test_deepdeform_eval_scores_known_flow(fitted, tmp_path):
    import json
    import cv2
    from capture.geometry import project_points
    from taichi_flow.app.cli import main
    from taichi_flow.runs.run import load_run

    rec, run_dir, _ = fitted
    import capture

    r = capture.open(rec)
    depth = np.asarray(r[0].depth, np.float32)
    K = r.intrinsics.K
    H, W = depth.shape
    rows, cols = np.nonzero(np.isfinite(depth) & (depth > 0))
    rng = np.random.default_rng(0)
    lab = np.zeros((H, W), bool)
    lab[rows, cols] = rng.random(len(rows)) < 0.5  # half the pixels labelled, the rest NaN
    mask = np.zeros((H, W), np.uint16)
    mask[:, : W // 2] = 1  # and only the left half in the object's mask
    use = lab & (mask > 0)
    rr, cc = np.nonzero(use)
    from capture.geometry import pixels_to_points

    p = pixels_to_points(rr, cc, depth[rr, cc], K)
    end = load_run(run_dir).track(p, 0)[2]
    sflow = np.full((3, H, W), np.nan, np.float32)
    sflow[:, rr, cc] = (end - p + np.array([0.01, 0, 0])).T  # the run's motion, 1 cm off
    rc = project_points(end, K)
    oflow = np.full((2, H, W), np.inf, np.float32)
    dx = np.where(np.arange(len(rr)) % 2 == 0, 3.0, 25.0)  # 3 px off on even points, 25 px on odd
    oflow[0, rr, cc] = rc[:, 1] - cc + dx
    oflow[1, rr, cc] = rc[:, 0] - rr
    seq = tmp_path / "seq"
    _write_raw(str(seq / "scene_flow" / "cloth_000000_000002.sflow"), sflow)
    _write_raw(str(seq / "optical_flow" / "cloth_000000_000002.oflow"), oflow)
    os.makedirs(seq / "mask")
    cv2.imwrite(str(seq / "mask" / "cloth_000000.png"), mask)
    _write_raw(str(seq / "scene_flow" / "cloth_000001_000009.sflow"), sflow)  # a frame the run lacks
    assert main(["eval", run_dir, "--gt", str(seq)]) == 0
    with open(os.path.join(run_dir, "metrics.json")) as f:
        m = json.load(f)
    assert m["format"] == "deepdeform" and m["count3d"] == m["count2d"] == len(rr)
    assert m["epe3d"] == pytest.approx(0.01, abs=1e-5)
    assert m["epe2d_px"] == pytest.approx(np.mean(dx), abs=1e-3)
    assert m["accuracy_20px"] == pytest.approx(np.mean(dx < 20))
    assert m["unscored_pairs"] == ["cloth_000001_000009"]


@pytest.mark.slow
def test_eval_format_errors_are_one_line(fitted, tmp_path, capsys):
    from taichi_flow.app.cli import main

    rec, run_dir, _ = fitted
    bad = tmp_path / "bad.npz"
    np.savez(bad, foo=np.zeros(3))
    assert main(["eval", run_dir, "--gt", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "bad.npz: an .npz without tracks_XYZ" in err
    assert main(["eval", run_dir, "--format", "av2"]) == 2  # the run's recording holds our gt/
    assert "holds ours ground truth, not --format av2" in capsys.readouterr().err
    assert main(["eval", run_dir, "--format", "tapvid3d"]) == 2
    assert "--format tapvid3d needs --gt PATH" in capsys.readouterr().err
    seq = tmp_path / "seq"
    _write_raw(str(seq / "scene_flow" / "a_000000_000001.sflow"), np.zeros((3, 5, 7)))  # not the images' size
    assert main(["eval", run_dir, "--gt", str(seq)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "a_000000_000001.sflow: 7x5, the depth images are 96x72" in err
    with open(seq / "scene_flow" / "a_000000_000001.sflow", "wb") as f:
        f.write(b"\0" * 10)
    assert main(["eval", run_dir, "--gt", str(seq)]) == 2
    assert "a_000000_000001.sflow: 10 bytes, shorter than the 12-byte header" in capsys.readouterr().err
    os.makedirs(seq / "gt")
    (seq / "gt" / "flow_000000.npy").write_bytes(b"")
    assert main(["eval", run_dir, "--gt", str(seq)]) == 2
    assert "more than one format (deepdeform, ours); pass --format" in capsys.readouterr().err
    _write_raw(str(seq / "scene_flow" / "a_000000_000001.sflow"), np.zeros((3, 72, 96)))
    assert main(["eval", run_dir, "--gt", str(seq), "--format", "deepdeform"]) == 0


@pytest.mark.slow
def test_ply_export_flow_attributes_read_by_open3d(fitted, tmp_path):
    o3d = pytest.importorskip("open3d")
    from taichi_flow.app.cli import main

    _, run_dir, _ = fitted
    out = str(tmp_path / "ply")
    assert main(["export", run_dir, "--format", "ply", "--out", out]) == 0
    with np.load(os.path.join(run_dir, "flow.npz")) as z:
        pts, flow = z["points_000000"], z["flow_000000"]
    pc = o3d.t.io.read_point_cloud(os.path.join(out, "run", "flow_000000.ply"))
    assert np.allclose(pc.point.positions.numpy(), pts)
    got = np.concatenate([pc.point[k].numpy().reshape(-1, 1) for k in ("flow_tx_m", "flow_ty_m", "flow_tz_m")], 1)
    assert np.allclose(got, flow, atol=1e-7)
    assert np.allclose(pc.point["speed_m"].numpy().ravel(), np.linalg.norm(flow, axis=1), atol=1e-6)
    assert pc.point["flow_is_valid"].numpy().all()


# ---- docs/your-data.md: every command of its `bash run` blocks, and its python blocks ---------


def _page_blocks(kind):
    import re

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    with open(os.path.join(root, "docs", "your-data.md")) as f:
        text = f.read()
    return [
        m.group(2) for m in re.finditer(r"^```([^\n]*)\n(.*?)^```", text, re.M | re.S) if m.group(1).strip() == kind
    ]


@pytest.mark.slow
def test_your_data_page_commands_run(tmp_path, monkeypatch, capsys):
    """The page's stand-ins: ``my_rec`` a colour/depth/intrinsics.txt folder (no Open3D JSON, no
    gt/), ``lab.bag`` a ROS 1 bag of it, ``seq000`` DeepDeform flow images and ``video.npz`` a
    TAPVid-3D file, both made from the synthetic recording's exact ground truth."""
    import shlex
    import shutil
    import capture
    from capture import synthetic
    from capture.geometry import project_points
    from capture.groundtruth import load_gt
    from rosbag_helpers import Source, write_bag
    from taichi_flow.app.cli import main

    src = synthetic.render(str(tmp_path / "src"), frames=3, width=96, height=72, fps=15.0, seed=5)
    os.makedirs(tmp_path / "my_rec")
    for d in ("color", "depth"):
        shutil.copytree(os.path.join(src, d), tmp_path / "my_rec" / d)
    r = capture.open(src)
    K = r.intrinsics.K
    K4 = np.eye(4)
    K4[:3, :3] = K
    np.savetxt(tmp_path / "my_rec" / "intrinsics.txt", K4)  # DeepDeform's 4x4 text matrix
    write_bag(str(tmp_path / "lab.bag"), Source(capture.open(str(tmp_path / "my_rec"))), "ros1")
    gt = load_gt(src)
    for j in (0, 1):  # the exact flow of frames 0 -> 1 and 1 -> 2 as DeepDeform .sflow / .oflow
        g = gt.flow(j)
        d = np.asarray(r[j].depth, np.float64)
        rows, cols = np.nonzero(np.isfinite(g).all(-1) & (d > 0))
        from capture.geometry import pixels_to_points

        p = pixels_to_points(rows, cols, d[rows, cols], K)
        rc = project_points(p + g[rows, cols], K)
        of = np.full((2, *d.shape), np.nan, np.float32)
        of[0, rows, cols], of[1, rows, cols] = rc[:, 1] - cols, rc[:, 0] - rows
        _write_raw(str(tmp_path / "seq000" / "scene_flow" / f"scene_{j:06d}_{j + 1:06d}.sflow"), np.moveaxis(g, -1, 0))
        _write_raw(str(tmp_path / "seq000" / "optical_flow" / f"scene_{j:06d}_{j + 1:06d}.oflow"), of)
    for d in ("color", "depth"):  # seq000 is a whole DeepDeform sequence folder: frames and flow images
        shutil.copytree(tmp_path / "my_rec" / d, tmp_path / "seq000" / d)
    shutil.copy(tmp_path / "my_rec" / "intrinsics.txt", tmp_path / "seq000" / "intrinsics.txt")
    with np.load(os.path.join(src, "gt", "tracks.npz")) as t:
        pts, vis, qf = t["points"], t["visible"], t["query_frame"]
    rc = project_points(pts[qf, np.arange(len(qf))], K)
    np.savez(
        tmp_path / "video.npz",
        tracks_XYZ=pts.astype(np.float32),
        visibility=vis,
        queries_xyt=np.stack([rc[:, 1], rc[:, 0], qf], 1).astype(np.float32),
        fx_fy_cx_cy=np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], np.float32),
    )
    monkeypatch.chdir(tmp_path)
    ran = 0
    for block in _page_blocks("bash run"):
        for line in block.replace("\\\n", " ").splitlines():
            argv = shlex.split(line, comments=True)
            if not argv:
                continue
            assert argv[0] == "taichi-flow", line
            argv = argv[1:] + (["--max-steps", "10", "--no-rrd"] if argv[1] == "fit" else [])
            assert main(argv) == 0, f"docs/your-data.md: `{line.strip()}` failed:\n{capsys.readouterr().err}"
            ran += 1
            if argv[0] == "eval":
                import json

                with open(os.path.join(argv[1], "metrics.json")) as f:
                    m = json.load(f)
                assert m["format"] == ("deepdeform" if "seq000" in " ".join(argv) else "tapvid3d")
                if m["format"] == "deepdeform":  # the synthetic's exact flow, scored
                    assert m["count3d"] > 100 and np.isfinite(m["epe3d"]) and not m.get("unscored_pairs")
                else:
                    assert m["num_queries"] == len(qf) and 0 <= m["average_jaccard"] <= 1
    assert ran == 13
    out = capsys.readouterr().out
    assert "intrinsics.txt" in out  # info names where the intrinsics came from
    for block in _page_blocks("python"):
        exec(compile(block, "docs/your-data.md (python block)", "exec"), {"__name__": "__doc_block__"})


@pytest.mark.slow
def test_your_data_page_av2_commands_run(tmp_path, monkeypatch, capsys):
    """The page's Argoverse 2 lines, on the real pair of ../shared/data (LOG_DIR)."""
    import json
    import shlex

    pytest.importorskip("pyarrow")
    from conftest import shared_data
    from taichi_flow.app.cli import main

    log = shared_data("av2_pair", "7fab2350-7eaf-3b7e-a39d-6937a4c1bede")
    monkeypatch.chdir(tmp_path)
    (block,) = _page_blocks("bash run-av2")
    ran = 0
    for line in block.splitlines():
        argv = [log if w == "LOG_DIR" else w for w in shlex.split(line, comments=True)]
        if not argv:
            continue
        assert argv[0] == "taichi-flow", line
        argv = argv[1:] + (["--max-steps", "10", "--no-rrd"] if argv[1] == "fit" else [])
        assert main(argv) == 0, f"docs/your-data.md: `{line.strip()}` failed:\n{capsys.readouterr().err}"
        ran += 1
    assert ran == 2
    with open(os.path.join("runs", "av2", "metrics.json")) as f:
        m = json.load(f)
    assert "Argoverse 2" in m["protocol"] and m["official"]["num_points"] > 1000
