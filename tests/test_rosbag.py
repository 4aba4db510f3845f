"""ROS 1 / ROS 2 (sqlite3, MCAP) bags written by rosbags' own writers from a synthetic recording,
read back through ``capture.open``: depth, colour, intrinsics and times must match exactly."""

import os

import numpy as np
import pytest

import capture
from capture.readers.rosbag import RosbagRecording, decode_rvl

from rosbag_helpers import LATENCY_NS, T0, bare_storage_file, encode_rvl, synthetic_source, write_bag

FORMATS = ("ros1", "sqlite3", "mcap")


@pytest.fixture(scope="module")
def src(tmp_path_factory):
    return synthetic_source(tmp_path_factory)


def bag_path(tmp_path, fmt, name="rec"):
    return tmp_path / (name + ".bag" if fmt == "ros1" else name)


def assert_matches_source(rec, src, frames=None, color=True):
    frames = range(len(src.times)) if frames is None else frames
    assert len(rec) == len(frames)
    for k, i in enumerate(frames):
        f = rec[k]
        np.testing.assert_array_equal(f.depth, src.depth_m[i])
        assert f.depth.dtype == np.float32
        if color:
            np.testing.assert_array_equal(f.color, src.rgb[i])
        else:
            assert f.color is None
    np.testing.assert_array_equal(rec.intrinsics.K, src.K)
    assert rec.intrinsics.image_size == (src.H, src.W)
    st = src.stamps[list(frames)]
    np.testing.assert_array_equal(rec.stamps_ns, st)
    np.testing.assert_array_equal(rec.times, (st - st[0]) / 1e9)


@pytest.mark.parametrize("fmt", FORMATS)
def test_bag_reads_back_exactly(tmp_path, src, fmt):
    path = write_bag(bag_path(tmp_path, fmt), src, fmt)
    rec = capture.open(path)
    assert isinstance(rec, RosbagRecording) and rec.kind == "rosbag" and rec.is_rgbd
    assert (rec.depth_topic, rec.color_topic, rec.info_topic) == (
        "/camera/depth/image_raw",
        "/camera/color/image_raw",
        "/camera/depth/camera_info",
    )
    assert_matches_source(rec, src)
    # header stamps, not receive times (those lag by LATENCY_NS + i ms)
    assert rec.start_time == T0 / 1e9 and LATENCY_NS > 0
    assert rec.fps == pytest.approx(15.0, rel=1e-6) and rec.depth_scale == 1000.0
    assert rec.distortion == {"model": "plumb_bob", "coefficients": [0.01, -0.02, 0.0, 0.0, 0.003]}
    seq = rec.to_sequence(voxel_size=None)
    assert len(seq) == 4 and seq.colors is not None and seq.meta["kind"] == "rosbag"
    rec.close()


@pytest.mark.parametrize("fmt,ext", [("mcap", ".mcap"), ("sqlite3", ".db3")])
def test_bare_storage_files(tmp_path, src, fmt, ext):
    folder = write_bag(tmp_path / "rec", src, fmt)
    bare = bare_storage_file(folder, ext)
    with capture.open(bare) as rec:
        assert rec.kind == "rosbag"
        assert_matches_source(rec, src)


@pytest.mark.parametrize(
    "fmt,depth,kw",
    [
        ("ros1", "mono16", dict(big_endian=True, pad=6)),
        ("sqlite3", "32FC1", {}),
        ("mcap", "32FC1", dict(big_endian=True, pad=4)),
        ("ros1", "compressedDepth", {}),
        ("mcap", "rvl", {}),
    ],
)
def test_depth_encodings(tmp_path, src, fmt, depth, kw):
    path = write_bag(
        bag_path(tmp_path, fmt),
        src,
        fmt,
        depth=depth,
        depth_topic="/camera/depth/image_raw" + ("/compressedDepth" if depth in ("compressedDepth", "rvl") else ""),
        **kw,
    )
    with capture.open(path) as rec:
        assert rec.info_topic == "/camera/depth/camera_info"
        assert_matches_source(rec, src)
        assert rec.depth_scale == (1.0 if depth == "32FC1" else 1000.0)


@pytest.mark.parametrize("color", ["bgr8", "rgba8", "bgra8", "mono8", "png"])
def test_color_encodings(tmp_path, src, color):
    path = write_bag(tmp_path / "rec.bag", src, "ros1", color=color, pad=2 if color != "png" else 0)
    with capture.open(path) as rec:
        for i in range(len(rec)):
            want = np.repeat(src.rgb[i][:, :, 1:2], 3, axis=2) if color == "mono8" else src.rgb[i]
            np.testing.assert_array_equal(rec[i].color, want)


def test_depth_without_colour_gives_grey_points(tmp_path, src):
    path = write_bag(tmp_path / "rec", src, "sqlite3", color=None)
    with capture.open(path) as rec:
        assert rec.color_topic is None
        assert_matches_source(rec, src, color=False)
        seq = rec.to_sequence(voxel_size=None)
        assert seq.colors is None and len(seq) == 4


def test_aligned_depth_preferred_and_its_colour_used(tmp_path, src):
    """aligned_depth_to_color beats another depth topic; being registered, it takes the colour
    even without a colour CameraInfo to compare."""

    def extra(w, add, write):
        from rosbag_helpers import image, typestore

        ts = typestore(False)
        add("/camera/depth/image_rect_raw", "sensor_msgs/msg/Image")
        for i in range(6):  # more messages than the aligned topic: count must not win
            write("/camera/depth/image_rect_raw", T0 + i, image(ts, False, T0 + i, i, src.mm[0] * 0 + 5, "16UC1"))

    path = write_bag(
        tmp_path / "rec.bag",
        src,
        "ros1",
        depth_topic="/camera/aligned_depth_to_color/image_raw",
        color_info=False,
        extra=extra,
    )
    with capture.open(path) as rec:
        assert rec.depth_topic == "/camera/aligned_depth_to_color/image_raw"
        assert rec.info_topic == "/camera/aligned_depth_to_color/camera_info"
        assert rec.color_topic == "/camera/color/image_raw"
        assert_matches_source(rec, src)
    with capture.open(
        path,
        depth_topic="/camera/depth/image_rect_raw",
        color_topic="/camera/color/image_raw",
        info_topic="/camera/aligned_depth_to_color/camera_info",
    ) as rec:
        # an explicit choice is honoured: the other topic's stamps, none within 20 ms of colour
        # but frame 0's
        assert rec.depth_topic == "/camera/depth/image_rect_raw" and len(rec) == 1
        assert np.all(rec[0].depth == np.float32(5 / 1000))


def test_unregistered_colour_is_not_used_unless_asked(tmp_path, src):
    """A colour topic whose CameraInfo has another K is another viewpoint: grey points, a note."""

    def extra(w, add, write):
        from rosbag_helpers import camera_info, typestore

        ts = typestore(True)
        add("/camera/rgb/camera_info", "sensor_msgs/msg/CameraInfo")
        K2 = src.K.copy()
        K2[0, 0] += 10
        write("/camera/rgb/camera_info", T0, camera_info(ts, True, T0, 0, K2, src.W, src.H))

    path = write_bag(tmp_path / "rec", src, "mcap", color_topic="/camera/rgb/image_raw", color_info=False, extra=extra)
    with capture.open(path) as rec:
        assert rec.color_topic is None and any("--color-topic" in n for n in rec.notes)
        assert_matches_source(rec, src, color=False)
    with capture.open(path, color_topic="/camera/rgb/image_raw") as rec:
        assert_matches_source(rec, src)


def test_pairing_by_header_stamp(tmp_path, src):
    """Colour stamped 15 ms after its depth pairs (tolerance 20 ms); 25 ms apart nothing pairs."""
    path = write_bag(tmp_path / "rec.bag", src, "ros1", color_dt_ns=15_000_000)
    with capture.open(path) as rec:
        assert_matches_source(rec, src)
    path2 = write_bag(tmp_path / "far.bag", src, "ros1", color_dt_ns=25_000_000)
    with pytest.raises(capture.LayoutError, match=r"far\.bag: topic /camera/color/image_raw: no colour frame"):
        capture.open(path2)


def test_start_end_every(tmp_path, src):
    path = write_bag(tmp_path / "rec", src, "sqlite3")
    with capture.open(path, start=0.05, end=0.2) as rec:  # frames at 0, 1/15, 2/15, 3/15 s
        assert_matches_source(rec, src, frames=[1, 2, 3])
        assert rec.open_options == {"start": 0.05, "end": 0.2}
    with capture.open(path, start=0.05, every=2) as rec:
        assert_matches_source(rec, src, frames=[1, 3])
        assert rec.fps == pytest.approx(7.5, rel=1e-6)
    with capture.open(path, end=0.1) as rec:
        assert_matches_source(rec, src, frames=[0, 1])


def test_rvl_decoder_against_reference_encoder():
    rng = np.random.default_rng(0)
    x = rng.integers(1, 65535, 5000).astype(np.uint16)
    x[rng.random(5000) < 0.3] = 0  # holes
    x[:37] = 0  # a leading run of zeros
    x[-11:] = 0  # and a trailing one
    x[1000:1010] = [65535, 1, 65535, 1, 2, 3, 40000, 0, 0, 7]  # large deltas both ways
    np.testing.assert_array_equal(decode_rvl(encode_rvl(x), len(x)), x)
    # A hand-worked stream: 2 zeros, 1 nonzero (value 5: zigzag 10 = 0b1010 -> nibbles 0xA, 0x1),
    # 1 zero, 0 nonzeros. Nibbles 2, 1, 0xA, 0x1, 1, 0 then padding, top nibble first.
    word = 0x21A11000
    np.testing.assert_array_equal(decode_rvl(np.array([word], "<u4").tobytes(), 4), [0, 0, 5, 0])


def test_info_lists_topics_and_choice(tmp_path, src, capsys):
    from taichi_flow.app import cli

    path = write_bag(tmp_path / "rec", src, "mcap")
    assert cli.main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "ROS 2 bag folder, 4 topics" in out
    for t in ("/camera/depth/image_raw", "/camera/color/image_raw", "/camera/depth/camera_info"):
        assert t in out
    row = next(ln for ln in out.splitlines() if ln.strip().startswith("/camera/depth/image_raw"))
    assert row.split()[1:4] == ["sensor_msgs/msg/Image", "4", row.split()[3]] and "16UC1 160x120" in row
    assert "would read: depth /camera/depth/image_raw, colour /camera/color/image_raw" in out
    assert "4 frames" in out and "plumb_bob" in out
    assert cli.main(["info", str(path), "--every", "2"]) == 0
    assert "2 frames" in capsys.readouterr().out


@pytest.mark.slow
def test_fit_bags_from_the_command_line(tmp_path, src, capsys):
    """ROS 1, ROS 2 sqlite3 and MCAP bags fitted like any recording (pays Taichi's JIT once)."""
    from taichi_flow.app import cli
    from taichi_flow.runs.run import load_run

    for fmt in FORMATS:
        path = write_bag(bag_path(tmp_path, fmt, f"rec-{fmt}"), src, fmt)
        out = tmp_path / f"run-{fmt}"
        extra = ["--start", "0.05"] if fmt == "mcap" else []
        rc = cli.main(
            [
                "fit",
                str(path),
                "--out",
                str(out),
                "--field",
                "grid",
                "--max-steps",
                "20",
                "--no-rrd",
                "--voxel",
                "0",
                *extra,
                "-q",
            ]
        )
        assert rc == 0, capsys.readouterr().err
        run = load_run(out)
        n = 3 if fmt == "mcap" else 4
        assert run.num_frames == n and run.recording_path == os.fspath(path)
        assert run.sequence.meta["kind"] == "rosbag"
        for f in ("field.npz", "flow.npz", "tracks.npz"):
            assert (out / f).exists()
        # later commands (flow, track, view) reopen the bag with the options it was fitted with
        run2, rec = cli._open_run_and_recording(str(out))
        assert len(rec) == n and rec.open_options == ({"start": 0.05} if fmt == "mcap" else {})
        np.testing.assert_array_equal(rec[0].depth, src.depth_m[4 - n])


def test_realsense_sdk_layout_is_left_to_open3d(tmp_path, src):
    """A ROS 1 bag with the RealSense SDK's /device_0/ topics goes to Open3D's RSBagReader."""
    from capture.opening import detect

    path = write_bag(tmp_path / "sdk.bag", src, "ros1", depth_topic="/device_0/sensor_0/Depth_0/image/data", color=None)
    assert detect(path) == "realsense"
    assert detect(write_bag(tmp_path / "ros.bag", src, "ros1")) == "rosbag"
