"""Broken bags give a CaptureError with one line naming the file and the topic; the CLI exits 2."""

import os

import numpy as np
import pytest

import capture
from capture.errors import CaptureError, FrameError, IntrinsicsError, LayoutError

from rosbag_helpers import bare_storage_file, synthetic_source, write_bag


@pytest.fixture(scope="module")
def src(tmp_path_factory):
    return synthetic_source(tmp_path_factory)


def fails(path, exc, match, capsys, *args, **open_kw):
    """capture.open raises ``exc`` matching ``match`` (and naming the file); `taichi-flow info`
    exits 2 with that one line on stderr."""
    from taichi_flow.app import cli

    with pytest.raises(exc, match=match) as info:
        capture.open(path, **open_kw)
    msg = str(info.value)
    assert isinstance(info.value, CaptureError) and os.fspath(path) in msg and "\n" not in msg
    capsys.readouterr()
    assert cli.main(["info", os.fspath(path), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"taichi-flow: error: {msg}"]
    return msg


def truncate(path, frac=0.5):
    size = os.path.getsize(path)
    with open(path, "r+b") as f:
        f.truncate(int(size * frac))


def test_truncated_ros1_bag(tmp_path, src, capsys):
    path = write_bag(tmp_path / "x.bag", src, "ros1")
    truncate(path)
    fails(path, LayoutError, r"x\.bag: not a readable ROS 1 bag \(truncated or corrupt\?\)", capsys)


def test_truncated_mcap(tmp_path, src, capsys):
    bare = bare_storage_file(write_bag(tmp_path / "x", src, "mcap"), ".mcap")
    truncate(bare)
    fails(bare, LayoutError, r"x\.mcap: .*truncated or corrupt", capsys)


def test_no_depth_topic(tmp_path, src, capsys):
    path = write_bag(tmp_path / "x", src, "sqlite3", depth_topic="/camera/ir/image_raw")
    msg = fails(path, LayoutError, "no depth topic", capsys)
    assert "/camera/ir/image_raw (16UC1)" in msg and "--depth-topic" in msg
    with capture.open(path, depth_topic="/camera/ir/image_raw") as rec:  # named explicitly, it is read
        np.testing.assert_array_equal(rec[0].depth, src.depth_m[0])
    fails(
        path,
        LayoutError,
        "depth topic /camera/nothere is not in the bag",
        capsys,
        "--depth-topic",
        "/camera/nothere",
        depth_topic="/camera/nothere",
    )
    fails(
        path,
        LayoutError,
        "depth topic /camera/ir/camera_info is a sensor_msgs/msg/CameraInfo",
        capsys,
        "--depth-topic",
        "/camera/ir/camera_info",
        depth_topic="/camera/ir/camera_info",
    )


def test_no_camera_info(tmp_path, src, capsys):
    path = write_bag(tmp_path / "x.bag", src, "ros1", info=False, color_info=False)
    fails(path, IntrinsicsError, r"x\.bag: topic /camera/depth/image_raw: no sensor_msgs/CameraInfo", capsys)
    with capture.open(path, intrinsics=src.K) as rec:  # an override is enough
        np.testing.assert_array_equal(rec.intrinsics.K, src.K)


def test_mismatched_sizes(tmp_path, src, capsys):
    path = write_bag(tmp_path / "info.bag", src, "ros1", info_size=(60, 80))
    fails(
        path, IntrinsicsError, r"info\.bag: topic /camera/depth/image_raw: mismatched sizes: depth is 160x120", capsys
    )
    path = write_bag(tmp_path / "color", src, "mcap", color_scale=2, color_info=False)
    with capture.open(path) as rec:  # automatically, a colour of another size is not used
        assert rec.color_topic is None
    fails(
        path,
        FrameError,
        r"topic /camera/color/image_raw: mismatched sizes: colour is 80x60",
        capsys,
        "--color-topic",
        "/camera/color/image_raw",
        color_topic="/camera/color/image_raw",
    )


def test_unknown_encodings(tmp_path, src, capsys):
    path = write_bag(tmp_path / "x", src, "sqlite3", depth="yuv422")
    fails(path, LayoutError, "no depth topic", capsys)
    fails(
        path,
        FrameError,
        r"topic /camera/depth/image_raw: unsupported depth encoding 'yuv422'",
        capsys,
        "--depth-topic",
        "/camera/depth/image_raw",
        depth_topic="/camera/depth/image_raw",
    )
    path = write_bag(tmp_path / "y.bag", src, "ros1", color="yuv422")
    with capture.open(path) as rec:
        assert rec.color_topic is None
    fails(
        path,
        FrameError,
        r"topic /camera/color/image_raw: unsupported colour encoding 'yuv422'",
        capsys,
        "--color-topic",
        "/camera/color/image_raw",
        color_topic="/camera/color/image_raw",
    )


def test_bad_options(tmp_path, src, capsys):
    path = write_bag(tmp_path / "x.bag", src, "ros1")
    fails(path, CaptureError, "every must be a positive whole number", capsys, "--every", "0", every=0)
    fails(path, CaptureError, "start must be seconds >= 0", capsys, "--start", "-1", start=-1.0)
    fails(
        path,
        CaptureError,
        r"end \(0.1 s\) must be after start \(0.2 s\)",
        capsys,
        "--start",
        "0.2",
        "--end",
        "0.1",
        start=0.2,
        end=0.1,
    )
    fails(path, LayoutError, "no depth frames between start 5.0 s and end None s", capsys, "--start", "5", start=5.0)
    from rosbag_helpers import _SOURCE

    folder = _SOURCE["rec"].path
    with pytest.raises(CaptureError, match="option.s. every apply to ROS bags and MCAP files only"):
        capture.open(folder, every=2)


def test_garbage_bag_is_still_a_realsense_error(tmp_path):
    """A .bag without the ROS magic is left to the RealSense reader, whose error names it."""
    (tmp_path / "x.bag").write_bytes(b"\x00" * 100)
    with pytest.raises(LayoutError, match=r"x\.bag: not a readable RealSense"):
        capture.open(tmp_path / "x.bag")


def test_record_without_a_camera_is_one_line(tmp_path, capsys):
    from capture.record import realsense_devices
    from taichi_flow.app import cli

    if realsense_devices():
        pytest.skip("a RealSense camera is connected")
    assert cli.main(["record", str(tmp_path / "out.bag"), "--seconds", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "out.bag: not written: no RealSense device" in err[0]
    assert os.listdir(tmp_path) == []
