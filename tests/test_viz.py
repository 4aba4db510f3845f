"""The .rrd written by viz opens with Rerun's own reader and holds the expected entities and frames."""

import argparse
import os
from types import SimpleNamespace

import numpy as np
import pytest

from taichi_flow import Sequence
from taichi_flow.viz.recording import add_rerun_args, open_viewer, write_recording

H, W, T = 12, 16, 4
K = np.array([[20.0, 0, 7.5], [0, 20.0, 5.5], [0, 0, 1]])


def _read(path):
    """entity -> {component column: {frame: row value}} from Rerun's RrdReader (static under -1)."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    out = {}
    for ch in reader.stream().to_chunks():
        rb = ch.to_record_batch()
        frames = rb.column("frame").to_pylist() if "frame" in rb.schema.names else None
        steps = next((rb.column(t).to_pylist() for t in ("epoch", "step") if t in rb.schema.names), None)
        idx = frames or steps or [-1] * rb.num_rows
        ent = out.setdefault(ch.entity_path, {})
        for name in rb.schema.names:
            if ":" in name:
                col = rb.column(name).to_pylist()
                ent.setdefault(name, {}).update({f: v for f, v in zip(idx, col) if v is not None})
    return reader, out


class _Frames:
    """In-memory RGB-D frames with the attributes of a capture Recording that viz reads."""

    def __init__(self, frames, K, times):
        self.frames, self.intrinsics, self.times = frames, SimpleNamespace(K=K), times

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, i):
        return self.frames[i]


def _scene(poses=True):
    rng = np.random.default_rng(0)
    n = [60, 55, 70, 64]
    pts = [rng.uniform([-0.2, -0.2, 0.8], [0.2, 0.2, 1.2], (k, 3)).astype(np.float32) for k in n]
    cols = [rng.integers(0, 255, (k, 3)).astype(np.uint8) for k in n]
    pix = [np.stack([rng.integers(0, H, k), rng.integers(0, W, k)], 1).astype(np.int32) for k in n]
    P = None
    if poses:
        P = np.tile(np.eye(4), (T, 1, 1))
        P[:, 0, 3] = np.arange(T) * 0.05  # the camera slides along x
    seq = Sequence(
        points=pts, times=np.arange(T) / 15.0, colors=cols, pixels=pix, intrinsics=K, image_size=(H, W), poses=P
    )
    flow = {f"points_{i:06d}": pts[i] for i in range(T)}
    flow.update({f"flow_{i:06d}": rng.normal(0, 0.01, (n[i], 3)).astype(np.float32) for i in range(T - 1)})
    Q = 9
    tracks = {
        "points": rng.normal(0, 0.1, (T, Q, 3)).astype(np.float32) + [0, 0, 1],
        "visible": rng.random((T, Q)) > 0.3,
        "query_frame": np.zeros(Q, np.int32),
    }
    frames = [
        SimpleNamespace(
            index=i,
            color=rng.integers(0, 255, (H, W, 3)).astype(np.uint8),
            depth=rng.uniform(0.5, 1.5, (H, W)).astype(np.float32),
        )
        for i in range(T)
    ]
    recording = _Frames(frames, K, seq.times.copy())
    labels = [np.where(p[:, 0] > 0, 2, 0).astype(np.int16) for p in pts]
    history = {
        "epoch_cost": [3.0, 2.0, 1.5, 1.2, 1.1],
        "step_cost": list(np.linspace(4, 1, 20)),
        "stop_reason": "epochs",
    }
    return seq, flow, tracks, recording, labels, history, frames


def test_recording_holds_entities_and_frames(tmp_path):
    import cv2
    import rerun as rr

    seq, flow, tracks, recording, labels, history, frames = _scene()
    metrics = {"flow": {"epe": 0.004, "per_frame": {"0": 0.003, "1": 0.005, "2": 0.004}}}
    path = write_recording(
        tmp_path / "out" / "recording.rrd",
        seq,
        flow=flow,
        tracks=tracks,
        history=history,
        recording=recording,
        labels=labels,
        class_names={0: "table", 2: "box"},
        metrics=metrics,
        max_arrows=10,
        trail=2,
        min_speed=0.01,
    )
    assert path.endswith("recording.rrd") and os.listdir(tmp_path / "out") == ["recording.rrd"]
    assert rr.get_global_data_recording() is None  # nothing global leaked
    reader, ents = _read(path)
    assert reader.recordings()[0].application_id == "taichi-flow"
    assert reader.blueprints(), "a default blueprint is stored"
    want = {
        "/world/points",
        "/world/labels",
        "/world/flow",
        "/world/tracks",
        "/world/camera",
        "/world/camera/image",
        "/world/camera/image/rgb",
        "/world/camera/image/depth",
        "/training/epoch_cost",
        "/training/step_cost",
        "/training/cost",
        "/world",
        "/about",
        "/plots/frame/epe_mm",
        "/plots/frame/moving_pct",
        "/plots/frame/mean_speed_mm",
        "/plots/frame/visible_tracks_pct",
    }
    assert want <= set(ents)
    # Points: one row per frame, in the common frame (pose applied), coloured by RGB.
    pos = ents["/world/points"]["Points3D:positions"]
    assert sorted(pos) == list(range(T))
    for i in range(T):
        np.testing.assert_allclose(np.array(pos[i]), seq.to_common(i), atol=1e-6)
        assert len(ents["/world/points"]["Points3D:colors"][i]) == len(seq.points[i])
    # Flow: frames 0..T-2 only, the moving points only (>= 1 cm/frame), sub-sampled to max_arrows,
    # drawn arrow_gain times as long as the flow (the gain the about panel states).
    vec = ents["/world/flow"]["Arrows3D:vectors"]
    org = ents["/world/flow"]["Arrows3D:origins"]
    assert sorted(vec) == list(range(T - 1))
    from taichi_flow.viz.recording import _speed_scale, arrow_gain

    gain = arrow_gain(seq, _speed_scale(flow, T, 0.01))
    assert gain >= 1
    for i in range(T - 1):
        f = flow[f"flow_{i:06d}"]
        speed = np.linalg.norm(f, axis=1)
        assert len(vec[i]) == min(10, int((speed >= 0.01).sum()))
        # each arrow is a moving point's flow (the pose's rotation is the identity), times the gain
        o = np.array(org[i]) - seq.poses[i, :3, 3]
        j = [int(np.argmin(np.linalg.norm(seq.points[i] - x, axis=1))) for x in o]
        np.testing.assert_allclose(np.array(vec[i]), f[j] * gain, rtol=1e-5, atol=1e-7)
    # Per-frame plots on the frame timeline: EPE in mm, % moving (NumPy's count), visible tracks.
    epe = ents["/plots/frame/epe_mm"]["Scalars:scalars"]
    assert {f: v[0] for f, v in epe.items()} == pytest.approx({0: 3.0, 1: 5.0, 2: 4.0})
    mov = ents["/plots/frame/moving_pct"]["Scalars:scalars"]
    for i in range(T - 1):
        speed = np.linalg.norm(flow[f"flow_{i:06d}"], axis=1)
        assert mov[i][0] == pytest.approx(100 * np.mean(speed >= 0.01))
    vis = ents["/plots/frame/visible_tracks_pct"]["Scalars:scalars"]
    assert [vis[i][0] for i in range(T)] == pytest.approx(list(100 * tracks["visible"].mean(1)))
    # Tracks: one entity, a strip per track visible at the frame (hidden ones are not drawn), each
    # as long as the trail allows and ending at the track's point.
    strips = ents["/world/tracks"]["LineStrips3D:strips"]
    assert sorted(strips) == list(range(T))
    for i in range(T):
        seen = np.nonzero(tracks["visible"][i])[0]
        assert len(strips[i]) == len(seen) < 9 and all(len(s) == min(i, 2) + 1 for s in strips[i])
        np.testing.assert_allclose(
            np.array([s[-1] for s in strips[i]]), tracks["points"][i, seen] + seq.poses[i, :3, 3], atol=1e-6
        )
    # Labels: class ids per point, with an annotation context naming them.
    ids = ents["/world/labels"]["Points3D:class_ids"]
    np.testing.assert_array_equal(ids[1], labels[1])
    ctx = ents["/world"]["AnnotationContext:context"][-1][0]
    assert {c["class_id"]: c["class_description"]["info"]["label"] for c in ctx} == {0: "table", 2: "box"}
    # Camera: a static pinhole; the pose per frame (the camera moves); JPEG colour, uint16 mm depth.
    assert list(ents["/world/camera/image"]["Pinhole:image_from_camera"]) == [-1]
    assert sorted(ents["/world/camera"]["Transform3D:translation"]) == list(range(T))
    blobs = ents["/world/camera/image/rgb"]["EncodedImage:blob"]
    assert sorted(blobs) == list(range(T))
    dec = cv2.imdecode(np.frombuffer(bytes(blobs[1][0]), np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    assert dec.shape == frames[1].color.shape  # a JPEG of the colour image (random noise: lossy)
    assert np.abs(dec.astype(int) - frames[1].color).mean() < 60
    dep = ents["/world/camera/image/depth"]
    assert sorted(dep["DepthImage:buffer"]) == list(range(T))
    assert dep["DepthImage:meter"][0] == [pytest.approx(1000.0)]
    buf = np.frombuffer(bytes(dep["DepthImage:buffer"][2][0]), np.uint16).reshape(H, W)
    np.testing.assert_array_equal(buf, np.rint(frames[2].depth * 1000).astype(np.uint16))
    # Training costs: scalars on their own timelines and a static bar chart of the epoch costs.
    cost = ents["/training/epoch_cost"]["Scalars:scalars"]
    assert [cost[e][0] for e in sorted(cost)] == history["epoch_cost"]
    assert len(ents["/training/step_cost"]["Scalars:scalars"]) == 20
    bars = ents["/training/cost"]["BarChart:values"]
    assert list(bars) == [-1]
    # Depth: a colour map and a colour bar image beside the image (static)
    assert "DepthImage:colormap" in ents["/world/camera/image/depth"]
    assert list(ents["/world/camera/image/depth_scale"]["Image:buffer"]) == [-1]
    # The description names the threshold and the objects.
    text = ents["/about"]["TextDocument:text"][-1][0]
    assert "10 mm/frame" in text and "box" in text and "stopped by epochs" in text


def test_lossless_and_dense(tmp_path):
    from capture.geometry import backproject_depth

    seq, flow, tracks, recording, labels, history, frames = _scene()
    path = write_recording(tmp_path / "l.rrd", seq, recording=recording, lossless=True, dense=2)
    _, ents = _read(path)
    rgb = ents["/world/camera/image/rgb"]["Image:buffer"]
    np.testing.assert_array_equal(np.frombuffer(bytes(rgb[3][0]), np.uint8).reshape(H, W, 3), frames[3].color)
    d = np.frombuffer(bytes(ents["/world/camera/image/depth"]["DepthImage:buffer"][3][0]), np.float32)
    np.testing.assert_array_equal(d.reshape(H, W), frames[3].depth)
    # The display cloud: every 2nd pixel in rows and columns, back-projected, in the common frame.
    mask = np.zeros((H, W), bool)
    mask[::2, ::2] = True
    pts, px = backproject_depth(frames[1].depth, K, mask)
    np.testing.assert_allclose(
        np.array(ents["/world/dense"]["Points3D:positions"][1]), pts + seq.poses[1, :3, 3], atol=1e-5
    )
    np.testing.assert_array_equal(
        np.array(ents["/world/dense"]["Points3D:colors"][1]) >> 8 & 0xFF, frames[1].color[px[:, 0], px[:, 1], 2]
    )
    with pytest.raises(ValueError, match="dense"):
        write_recording(tmp_path / "x.rrd", seq, dense=-1)


def test_point_cloud_only_recording(tmp_path):
    # LiDAR-like input: no intrinsics, no colours, no poses: points and flow only.
    seq, flow, *_ = _scene(poses=False)
    seq = Sequence(points=seq.points, times=seq.times)
    path = write_recording(tmp_path / "pc.rrd", seq, flow=flow, min_speed=0.0)
    _, ents = _read(path)
    assert "/world/camera" not in ents and "/world/tracks" not in ents
    assert sorted(ents["/world/points"]["Points3D:positions"]) == list(range(T))
    assert all(len(v) == len(seq.points[i]) for i, v in ents["/world/flow"]["Arrows3D:vectors"].items())


def test_bad_inputs_and_failed_write_leave_nothing(tmp_path):
    seq, flow, tracks, recording, labels, history, _ = _scene()
    with pytest.raises(ValueError, match="labels"):
        write_recording(tmp_path / "a.rrd", seq, labels=labels[:2])
    with pytest.raises(ValueError, match="tracks"):
        write_recording(tmp_path / "a.rrd", seq, tracks={"points": tracks["points"][:2]})
    bad = dict(flow, flow_000001=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="flow_000001"):
        write_recording(tmp_path / "a.rrd", seq, flow=bad)
    assert os.listdir(tmp_path) == []


def test_real_rgbd_recording(tmp_path):
    from conftest import shared_data

    capture = pytest.importorskip("capture")
    if not hasattr(capture, "open"):
        pytest.skip("capture.open is not written yet")
    rec = capture.open(shared_data("open3d_rgbd"))
    seq = rec.to_sequence(max_points=2000, frames=slice(1, 4))
    path = write_recording(tmp_path / "r.rrd", seq, recording=rec)
    _, ents = _read(path)
    assert sorted(ents["/world/camera/image/depth"]["DepthImage:format"]) == [0, 1, 2]
    # Sequence frame 0 is recording frame 1: the logged depth is that frame's, in millimetres.
    fmt = ents["/world/camera/image/depth"]["DepthImage:format"][0][0]
    buf = np.frombuffer(bytes(ents["/world/camera/image/depth"]["DepthImage:buffer"][0][0]), np.uint16)
    np.testing.assert_allclose(buf.reshape(fmt["height"], fmt["width"]) / 1000.0, rec[1].depth, atol=0.0005)
    # Points are drawn with the recording's poses: in the world frame.
    np.testing.assert_allclose(np.array(ents["/world/points"]["Points3D:positions"][2]), seq.to_common(2), atol=1e-5)


def test_rerun_args_and_viewer_without_display(tmp_path, monkeypatch):
    p = add_rerun_args(argparse.ArgumentParser())
    args = p.parse_args(["--headless"])
    assert args.headless
    with pytest.raises(FileNotFoundError, match="no such recording"):
        open_viewer(tmp_path / "missing.rrd")
    f = tmp_path / "x.rrd"
    f.write_bytes(b"")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(RuntimeError, match="no display"):
        open_viewer(f)


def test_removed_table_is_drawn_dimmed_from_the_recording(tmp_path):
    """With the table plane removed by the front end, ``world/removed`` holds that plane's pixels
    (here: every pixel at the table's depth, 1 m; not the 0.7 m block on it), back-projected from
    the recording's depth, in the image's colours times REMOVED_DIM, in the common frame."""
    from capture.geometry import backproject_depth
    from taichi_flow.viz.recording import REMOVED_DIM

    seq, flow, tracks, recording, labels, history, frames = _scene()
    for f in frames:
        f.depth = np.full((H, W), 1.0, np.float32)
        f.depth[4:8, 5:10] = 0.7  # an object on the table
    table = np.ones((H, W), bool)
    table[4:8, 5:10] = False
    seq.meta["preprocessing"] = {"remove_plane": True, "plane_distance": 0.01, "seed": 0, "depth_range": [0.1, 3.0]}
    path = write_recording(tmp_path / "t.rrd", seq, recording=recording)
    _, ents = _read(path)
    pos, col = ents["/world/removed"]["Points3D:positions"], ents["/world/removed"]["Points3D:colors"]
    assert sorted(pos) == list(range(T))
    for i in (0, 3):
        want, px = backproject_depth(frames[i].depth, K, table)
        got = np.array(pos[i]) - seq.poses[i, :3, 3]
        order = lambda a: a[np.lexsort(np.round(a, 5).T)]
        np.testing.assert_allclose(order(got), order(want), atol=1e-5)
        c = np.array(col[i], np.uint32)
        dimmed = (frames[i].color[px[:, 0], px[:, 1]].astype(np.float64) * REMOVED_DIM).astype(np.uint8)
        np.testing.assert_array_equal(np.sort(c >> 24), np.sort(dimmed[:, 0]))  # red, packed RGBA
    # without plane removal there is nothing to show
    seq.meta["preprocessing"]["remove_plane"] = False
    _, ents = _read(write_recording(tmp_path / "u.rrd", seq, recording=recording))
    assert "/world/removed" not in ents


def test_arrow_gain_makes_the_fast_arrows_visible():
    """A 1-2-5 factor >= 1, so that the top speed's arrow is at least 5 % of the scene's extent
    (and no more factor than that needs)."""
    from taichi_flow.viz.recording import arrow_gain

    pts = np.random.default_rng(1).uniform(0, 1.0, (2000, 3)).astype(np.float32)  # ~0.9 m between the 5 and 95 % points
    seq = Sequence(points=[pts, pts], times=np.arange(2) / 15.0)
    ext = float(np.max(np.percentile(pts, 95, 0) - np.percentile(pts, 5, 0)))
    for top in (0.002, 0.01, 0.03, 0.2):
        g = arrow_gain(seq, top)
        assert g in (1, 2, 5, 10, 20, 50)
        assert g * top >= 0.05 * ext or g == 50
        smaller = [x for x in (1, 2, 5, 10, 20, 50) if x < g]
        assert not smaller or smaller[-1] * top < 0.05 * ext
    assert arrow_gain(seq, 0.2) == 1  # arrows already long enough are drawn as they are
