"""`taichi-flow live REC.db3`: a recording the RealSense SDK itself wrote, played through
pyrealsense2 as if it were the camera (skipped where pyrealsense2 does not install).

The recording is written by the SDK's own recorder from its software device, fed the depth of a
rendered recording with ground truth; the live run's points are checked against the depth
back-projected through the recorded intrinsics, and its flow against the ground truth."""

import json
import os

import numpy as np
import pytest

import capture
from capture.groundtruth import load_gt

from taichi_flow.app.cli import main
from taichi_flow.scoring.metrics import FlowScorer

rs = pytest.importorskip("pyrealsense2")

UNITS = 0.001  # metres per depth unit, as a D400 camera records


def _write_sdk_recording(path, rec, frames, fps):
    """``frames`` depth frames of ``rec`` into ``path`` (.db3) through the SDK's recorder."""
    K = rec.intrinsics.K
    h, w = rec[0].depth.shape
    dev = rs.software_device()
    sensor = dev.add_sensor("Depth")
    intr = rs.intrinsics()
    intr.width, intr.height = w, h
    intr.fx, intr.fy, intr.ppx, intr.ppy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    intr.model, intr.coeffs = rs.distortion.none, [0.0] * 5
    vs = rs.video_stream()
    vs.type, vs.index, vs.uid, vs.width, vs.height = rs.stream.depth, 0, 0, w, h
    vs.fps, vs.bpp, vs.fmt, vs.intrinsics = int(fps), 2, rs.format.z16, intr
    prof = sensor.add_video_stream(vs)
    sensor.add_read_only_option(rs.option.depth_units, UNITS)
    recorder = rs.recorder(str(path), dev)
    q = rs.frame_queue()
    sensor.open(prof)
    sensor.start(q)
    depths = []
    for k in range(frames):
        d = np.round(rec[k].depth / UNITS).astype(np.uint16)
        depths.append(d.astype(np.float32) * np.float32(UNITS))
        f = rs.software_video_frame()
        f.pixels, f.stride, f.bpp = d, 2 * w, 2
        f.timestamp, f.domain, f.frame_number = k * 1000.0 / fps, rs.timestamp_domain.hardware_clock, k
        f.profile = prof.as_video_stream_profile()
        sensor.on_video_frame(f)
        q.wait_for_frame()
    sensor.stop()
    sensor.close()
    del recorder  # closes the file
    return depths


@pytest.fixture(scope="module")
def sdk_recording(tmp_path_factory):
    from capture import synthetic

    d = tmp_path_factory.mktemp("rs")
    rec_path = synthetic.render(str(d / "rec"), frames=6, width=160, height=120)
    rec = capture.open(rec_path)
    path = d / "camera.db3"
    depths = _write_sdk_recording(path, rec, 6, fps=15)
    return str(path), rec_path, rec.intrinsics.K, depths


def test_live_plays_an_sdk_recording_as_the_camera(sdk_recording, tmp_path):
    path, rec_path, K, depths = sdk_recording
    run = str(tmp_path / "run")
    # every waiting frame in an update (the stream drops none) and 20 steps an update at least
    rc = main(["live", path, "--out", run, "--tracks", "16", "--max-update", "0", "--min-steps", "20"])
    assert rc == 0
    doc = json.load(open(os.path.join(run, "live.json")))
    frames = doc["frames"]
    assert len(frames) + doc["dropped"] == 6 and len(frames) >= 3, doc
    gt = load_gt(rec_path)
    sc = FlowScorer(fps=gt.fps, objects=gt.objects)
    zero = FlowScorer(fps=gt.fps, objects=gt.objects)
    with np.load(os.path.join(run, "flow.npz")) as z:
        for a, b in zip(frames, frames[1:]):
            pts, px = z[f"points_{a:06d}"], z[f"pixels_{a:06d}"]
            # the points are the recorded depth back-projected through the recorded intrinsics
            r, c = px[:, 0], px[:, 1]
            zz = depths[a][r, c]
            want = np.c_[(c - K[0, 2]) * zz / K[0, 0], (r - K[1, 2]) * zz / K[1, 1], zz]
            np.testing.assert_allclose(pts, want, atol=2e-3)
            if b == a + 1:
                g, lab = gt.sample(a, px)
                sc.add(z[f"flow_{a:06d}"], g, lab, a)
                zero.add(np.zeros_like(g), g, lab, a)
    assert any(b == a + 1 for a, b in zip(frames, frames[1:])), frames
    assert sc.result()["epe_dynamic"] < 0.5 * zero.result()["epe_dynamic"]


def test_live_names_a_file_the_sdk_cannot_play(tmp_path, capsys):
    bad = tmp_path / "not-a-recording.db3"
    bad.write_bytes(b"this is no recording")
    rc = main(["live", str(bad), "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "not-a-recording.db3" in err[0], err
    assert not os.path.exists(tmp_path / "run")


def test_live_names_a_missing_sdk_recording(tmp_path, capsys):
    rc = main(["live", str(tmp_path / "gone.bag"), "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "gone.bag" in err[0] and "no such file" in err[0], err
