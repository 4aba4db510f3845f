"""Inputs in the wrong units or with impossible cameras are named where they are read (the file
and the problem), not found later as a grid field's cell-size complaint."""

import json

import cv2
import numpy as np
import pytest

import capture
from capture.errors import IntrinsicsError, FrameError, LayoutError
from capture.intrinsics import Intrinsics, validate_K
from taichi_flow.app.cli import main

from test_capture_bad_input import H, K, W, raises_and_leaves_nothing, write_layout


@pytest.mark.parametrize(
    "fx, cx, match",
    [
        (1e300, 31.5, "focal lengths fx=1e\\+300.*implausible for a 64x48 image"),
        (0.01, 31.5, "focal lengths fx=0.01.*implausible"),
        (60.0, -1e9, "principal point cx=-1e\\+09.*far outside the 64x48 image"),
    ],
)
def test_implausible_intrinsics_json_names_the_file(tmp_path, fx, cx, match):
    write_layout(tmp_path, n=2)
    bad = K.copy()
    bad[0, 0], bad[0, 2] = fx, cx
    (tmp_path / "camera_intrinsic.json").write_text(
        json.dumps({"width": W, "height": H, "intrinsic_matrix": bad.T.reshape(-1).tolist()})
    )
    raises_and_leaves_nothing(
        tmp_path, IntrinsicsError, "camera_intrinsic.json: " + match, lambda: capture.open(tmp_path)
    )
    # and the command line says it in one line, exit 2
    assert main(["-q", "info", str(tmp_path)]) == 2


def test_plausible_cameras_pass():
    """Real cameras: a Kinect (fx 525 at 640 px), a fisheye-ish 170 degrees, a 2 degree telephoto."""
    for fov in (2.0, 62.0, 170.0):
        f = 640 / (2 * np.tan(np.radians(fov) / 2))
        Intrinsics(np.array([[f, 0, 319.5], [0, f, 239.5], [0, 0, 1.0]]), 640, 480)
    # a K given without an image size is not judged against one
    validate_K(np.array([[1e6, 0, 0], [0, 1e6, 0], [0, 0, 1.0]]), "K")


def test_point_frames_in_other_units(tmp_path):
    pts = np.random.default_rng(0).uniform(-1, 1, (50, 3)).astype(np.float32)
    np.save(tmp_path / "0.npy", pts)
    np.save(tmp_path / "1.npy", (pts * 1000).astype(np.int16))  # millimetres as integers
    rec = capture.open(tmp_path)
    raises_and_leaves_nothing(tmp_path, FrameError, r"1.npy: points are int16 integers.*millimetres", lambda: rec[1])
    np.save(tmp_path / "1.npy", np.full((50, 3), 1e30, np.float32))
    raises_and_leaves_nothing(tmp_path, FrameError, r"1.npy: coordinates reach 1e\+30 m", lambda: rec[1])
    np.save(tmp_path / "1.npy", pts * 300.0)  # 300 m: a LiDAR's range, accepted
    assert np.abs(rec[1].points).max() <= 300.0


def _tum(root, depth_times, rgb_times):
    (root / "depth").mkdir(exist_ok=True)
    (root / "rgb").mkdir(exist_ok=True)
    for i in range(len(depth_times)):
        cv2.imwrite(str(root / "depth" / f"{i}.png"), np.full((480, 640), 3000, np.uint16))
        cv2.imwrite(str(root / "rgb" / f"{i}.png"), np.zeros((480, 640, 3), np.uint8))
    (root / "depth.txt").write_text("".join(f"{t} depth/{i}.png\n" for i, t in enumerate(depth_times)))
    if rgb_times is not None:
        (root / "rgb.txt").write_text("".join(f"{t} rgb/{i}.png\n" for i, t in enumerate(rgb_times)))


def test_tum_timestamp_tie_names_depth_txt(tmp_path):
    _tum(tmp_path, [1.0, 1.0, 1.1], [1.0, 1.0, 1.1])
    raises_and_leaves_nothing(
        tmp_path,
        LayoutError,
        r"depth.txt: 0.png and 1.png share the timestamp 1.000000",
        lambda: capture.open(tmp_path),
    )


def test_tum_folder_without_rgb_txt_is_named_as_such(tmp_path):
    _tum(tmp_path, [1.0, 1.033], None)
    e = raises_and_leaves_nothing(
        tmp_path, LayoutError, r"rgb.txt: missing; a TUM RGB-D folder needs both", lambda: capture.open(tmp_path)
    )
    assert "intrinsics" not in str(e)
