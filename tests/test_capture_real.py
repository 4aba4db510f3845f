"""The capture readers on real third-party data (skipped when ../shared/data is absent)."""

import os
import shutil

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

import capture
from capture.geometry import backproject_depth
from capture.intrinsics import TUM_DEFAULT
from capture.readers.common import read_depth_png
from conftest import shared_data


def _in_frame(T_from, T_to, p):
    """Points of a camera with pose T_from (camera-to-world) in the camera with pose T_to."""
    M = np.linalg.inv(T_to) @ T_from
    return p.astype(np.float64) @ M[:3, :3].T + M[:3, 3]


def test_open3d_rgbd_sequence_with_poses():
    root = shared_data("open3d_rgbd")
    rec = capture.open(root)
    assert rec.kind == "open3d" and len(rec) == 5  # color/*.jpg + depth/*.png + camera_primesense.json
    np.testing.assert_array_equal(rec.intrinsics.K, [[525, 0, 319.5], [0, 525, 239.5], [0, 0, 1]])
    assert (rec.intrinsics.width, rec.intrinsics.height) == (640, 480)
    assert rec.poses.shape == (5, 4, 4)
    f0 = rec[0]
    assert f0.color.shape == (480, 640, 3) and f0.depth.shape == (480, 640)
    assert 0.3 < f0.depth[f0.depth > 0].min() and f0.depth.max() <= 2.71  # millimetres -> metres
    seq = rec.to_sequence(depth_range=(0.1, 3.0), voxel_size=None, max_points=20000, frames=slice(0, 5, 4))
    assert seq.meta["frame_indices"] == [0, 4]
    target = cKDTree(backproject_depth(rec[4].depth, rec.intrinsics.K)[0])
    moved = _in_frame(seq.poses[0], seq.poses[1], seq.points[0])  # x4 = T4^-1 T0 x0
    d_pose = target.query(moved)[0].mean()
    d_identity = target.query(seq.points[0])[0].mean()
    print(f"mean NN distance frame 0 -> frame 4: {d_pose:.4f} m with poses, {d_identity:.4f} m without")
    assert d_pose < 0.01, d_pose
    assert d_identity > 0.015, d_identity


def test_open3d_rgbd_colours_match_pixels():
    rec = capture.open(shared_data("open3d_rgbd"))
    seq = rec.to_sequence(frames=slice(0, 2))
    f = rec[1]
    r, c = seq.pixels[1][:, 0], seq.pixels[1][:, 1]
    np.testing.assert_array_equal(seq.colors[1], f.color[r, c])
    bgr = cv2.imread(os.path.join(rec.path, "color", "00001.jpg"))
    np.testing.assert_array_equal(f.color, bgr[:, :, ::-1])


def test_tum_depth_png_back_projects_with_scale_5000():
    path = shared_data("open3d_rgbd", "other_formats", "TUM_depth.png")
    depth = read_depth_png(path, 5000.0, TUM_DEFAULT.image_size)
    pts, pix = backproject_depth(depth, TUM_DEFAULT.K)
    z = pts[:, 2]
    assert len(pts) > 0.5 * 640 * 480
    assert 0.3 < np.percentile(z, 1) and np.percentile(z, 99) < 10.0
    assert 0.3 < z.min() and z.max() < 10.0


def test_tum_layout_from_real_frames(tmp_path):
    other = shared_data("open3d_rgbd", "other_formats")
    (tmp_path / "rgb").mkdir()
    (tmp_path / "depth").mkdir()
    for t in ("1.000000", "1.033333"):
        shutil.copy(os.path.join(other, "TUM_depth.png"), tmp_path / "depth" / f"{t}.png")
        shutil.copy(os.path.join(other, "TUM_color.png"), tmp_path / "rgb" / f"{t}.png")
    (tmp_path / "depth.txt").write_text("1.000000 depth/1.000000.png\n1.033333 depth/1.033333.png\n")
    (tmp_path / "rgb.txt").write_text("1.010000 rgb/1.000000.png\n1.040000 rgb/1.033333.png\n")
    rec = capture.open(tmp_path)
    assert rec.kind == "tum" and rec.intrinsics == TUM_DEFAULT and len(rec) == 2
    assert abs(rec.fps - 30.0) < 0.01
    seq = rec.to_sequence(depth_range=(0.3, 10.0))
    assert all(len(p) > 1000 for p in seq.points)


def test_av2_log_opens():
    root = shared_data("av2_pair")
    pytest.importorskip("pyarrow")
    rec = capture.open(root)  # a folder holding one log folder
    assert rec.kind == "av2" and len(rec) == 2
    assert rec[0].points.shape[1] == 3
    log = [e for e in os.listdir(root) if os.path.isdir(os.path.join(root, e))][0]
    assert len(capture.open(os.path.join(root, log))) == 2
