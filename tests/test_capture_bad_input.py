"""Every bad input to the capture readers gives a CaptureError that names the file, and leaves no output."""

import json
import os
import warnings

import cv2
import numpy as np
import pytest

import capture
from capture.errors import CaptureError, FrameError, IntrinsicsError, LayoutError

H, W = 48, 64
K = np.array([[60.0, 0.0, 31.5], [0.0, 62.0, 23.5], [0.0, 0.0, 1.0]])


def write_layout(root, n=3, seed=0, width=W, height=H):
    rng = np.random.default_rng(seed)
    os.makedirs(os.path.join(root, "color"), exist_ok=True)
    os.makedirs(os.path.join(root, "depth"), exist_ok=True)
    for i in range(n):
        cv2.imwrite(os.path.join(root, "depth", f"{i:06d}.png"), rng.integers(300, 1500, (H, W)).astype(np.uint16))
        cv2.imwrite(os.path.join(root, "color", f"{i:06d}.png"), rng.integers(0, 256, (H, W, 3)).astype(np.uint8))
    with open(os.path.join(root, "camera_intrinsic.json"), "w") as f:
        json.dump({"width": width, "height": height, "intrinsic_matrix": K.T.reshape(-1).tolist()}, f)
    return root


def snapshot(root):
    out = {}
    for d, _, files in os.walk(root):
        for f in files:
            p = os.path.join(d, f)
            out[p] = os.path.getsize(p)
    return out


def raises_and_leaves_nothing(root, exc, match, fn):
    """fn() raises exc whose message matches; the folder is unchanged afterwards."""
    before = snapshot(root)
    with pytest.raises(exc, match=match) as info:
        fn()
    assert snapshot(root) == before
    assert isinstance(info.value, CaptureError) and isinstance(info.value, ValueError)
    return info.value


def test_missing_path(tmp_path):
    raises_and_leaves_nothing(
        tmp_path, LayoutError, "nothere.*no such file or folder", lambda: capture.open(tmp_path / "nothere")
    )


def test_empty_folder(tmp_path):
    (tmp_path / "rec").mkdir()
    raises_and_leaves_nothing(tmp_path, LayoutError, "rec: the folder is empty", lambda: capture.open(tmp_path / "rec"))


def test_unknown_layout_and_file_type(tmp_path):
    (tmp_path / "rec").mkdir()
    (tmp_path / "rec" / "notes.txt").write_text("hello")
    raises_and_leaves_nothing(
        tmp_path, LayoutError, "rec: unknown recording layout", lambda: capture.open(tmp_path / "rec")
    )
    raises_and_leaves_nothing(
        tmp_path,
        LayoutError,
        "notes.txt: unknown recording file type",
        lambda: capture.open(tmp_path / "rec" / "notes.txt"),
    )


def test_colour_and_depth_counts_differ(tmp_path):
    write_layout(tmp_path, n=3)
    os.unlink(tmp_path / "color" / "000002.png")
    raises_and_leaves_nothing(tmp_path, LayoutError, r"2 colour images .* but 3 depth", lambda: capture.open(tmp_path))


def test_depth_not_16_bit(tmp_path):
    write_layout(tmp_path, n=3)
    cv2.imwrite(str(tmp_path / "depth" / "000000.png"), np.full((H, W), 100, np.uint8))
    raises_and_leaves_nothing(tmp_path, FrameError, r"000000.png: depth must be 16-bit", lambda: capture.open(tmp_path))
    # Found lazily on a later frame, too.
    write_layout(tmp_path, n=3)
    cv2.imwrite(str(tmp_path / "depth" / "000002.png"), np.full((H, W), 100, np.uint8))
    rec = capture.open(tmp_path)
    raises_and_leaves_nothing(tmp_path, FrameError, r"000002.png: depth must be 16-bit", lambda: rec[2])


def test_depth_with_three_channels(tmp_path):
    write_layout(tmp_path, n=2)
    cv2.imwrite(str(tmp_path / "depth" / "000000.png"), np.full((H, W, 3), 100, np.uint16))
    raises_and_leaves_nothing(
        tmp_path, FrameError, "000000.png: depth must be a single-channel", lambda: capture.open(tmp_path)
    )


@pytest.mark.parametrize("how", ["truncated", "garbage", "empty"])
def test_corrupt_png_found_at_open_and_lazily(tmp_path, how):
    write_layout(tmp_path, n=3)

    def spoil(p):
        b = p.read_bytes()
        p.write_bytes({"truncated": b[: len(b) // 2], "garbage": b"\x89PNG not really", "empty": b""}[how])

    spoil(tmp_path / "depth" / "000000.png")
    raises_and_leaves_nothing(tmp_path, FrameError, "000000.png: corrupt, truncated", lambda: capture.open(tmp_path))
    write_layout(tmp_path, n=3)
    spoil(tmp_path / "color" / "000002.png")
    rec = capture.open(tmp_path)  # only the first frame is checked at open
    rec[1]
    raises_and_leaves_nothing(tmp_path, FrameError, r"color.000002.png: corrupt, truncated", lambda: rec[2])
    raises_and_leaves_nothing(tmp_path, FrameError, r"000002.png: corrupt", lambda: rec.to_sequence())


def test_intrinsics_json_missing_keys(tmp_path):
    write_layout(tmp_path, n=2)
    (tmp_path / "camera_intrinsic.json").write_text(json.dumps({"width": W, "intrinsic_matrix": [1] * 9}))
    raises_and_leaves_nothing(
        tmp_path,
        IntrinsicsError,
        "camera_intrinsic.json: intrinsics JSON is missing key.*height",
        lambda: capture.open(tmp_path),
    )
    (tmp_path / "camera_intrinsic.json").write_text('{"width": 64, "height": 48, "intrinsic_matrix": [1, 2]}')
    raises_and_leaves_nothing(
        tmp_path,
        IntrinsicsError,
        "camera_intrinsic.json: intrinsic_matrix must be a list of 9",
        lambda: capture.open(tmp_path),
    )
    (tmp_path / "camera_intrinsic.json").write_text('{"width": 64, ')
    raises_and_leaves_nothing(
        tmp_path, IntrinsicsError, "camera_intrinsic.json: not a readable JSON", lambda: capture.open(tmp_path)
    )


def test_intrinsics_size_differs_from_images(tmp_path):
    write_layout(tmp_path, n=2, width=640, height=480)
    raises_and_leaves_nothing(
        tmp_path,
        IntrinsicsError,
        r"intrinsics are for 640x480 images but .*000000.png is 64x48",
        lambda: capture.open(tmp_path),
    )


def test_no_intrinsics_and_bad_override(tmp_path):
    write_layout(tmp_path, n=2)
    os.unlink(tmp_path / "camera_intrinsic.json")
    raises_and_leaves_nothing(tmp_path, IntrinsicsError, "no intrinsics JSON", lambda: capture.open(tmp_path))
    raises_and_leaves_nothing(tmp_path, IntrinsicsError, "3x3", lambda: capture.open(tmp_path, intrinsics=np.eye(2)))
    raises_and_leaves_nothing(
        tmp_path,
        IntrinsicsError,
        "missing.json: intrinsics file not found",
        lambda: capture.open(tmp_path, intrinsics=tmp_path / "missing.json"),
    )


def test_all_zero_depth_frame_is_skipped_with_a_warning(tmp_path):
    write_layout(tmp_path, n=3)
    cv2.imwrite(str(tmp_path / "depth" / "000001.png"), np.zeros((H, W), np.uint16))
    rec = capture.open(tmp_path)
    with pytest.warns(UserWarning, match=r"000001.png: depth is all zero"):
        seq = rec.to_sequence()
    assert len(seq) == 2 and seq.meta["frame_indices"] == [0, 2]
    np.testing.assert_allclose(seq.times, rec.times[[0, 2]])
    cv2.imwrite(str(tmp_path / "depth" / "000002.png"), np.zeros((H, W), np.uint16))
    rec = capture.open(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        raises_and_leaves_nothing(tmp_path, CaptureError, r"only 1 usable frame", lambda: rec.to_sequence())


def test_fewer_than_two_frames(tmp_path):
    write_layout(tmp_path, n=1)
    rec = capture.open(tmp_path)
    raises_and_leaves_nothing(tmp_path, CaptureError, "only 1 usable frame.*at least 2", lambda: rec.to_sequence())
    write_layout(tmp_path, n=3)
    rec = capture.open(tmp_path)
    raises_and_leaves_nothing(tmp_path, CaptureError, "at least 2", lambda: rec.to_sequence(frames=slice(0, 1)))
    with pytest.warns(UserWarning, match="no points left after preprocessing"):
        raises_and_leaves_nothing(
            tmp_path, CaptureError, "only 0 usable", lambda: rec.to_sequence(depth_range=(5.0, 6.0))
        )


@pytest.mark.parametrize("ext", ["npy", "npz", "ply", "pcd"])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nan_or_inf_points(tmp_path, ext, bad):
    import open3d as o3d

    pts = np.random.default_rng(0).uniform(-1, 1, (100, 3))
    for i in range(2):
        np.save(tmp_path / f"{i}.npy", pts.astype(np.float32))
    pts[17, 1] = bad
    name = tmp_path / f"2.{ext}"
    if ext == "npy":
        np.save(name, pts)
    elif ext == "npz":
        np.savez(name, points=pts)
    else:
        o3d.io.write_point_cloud(str(name), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)))
    rec = capture.open(tmp_path)
    raises_and_leaves_nothing(tmp_path, FrameError, rf"2.{ext}: 1 point\(s\) have NaN or infinite", lambda: rec[2])
    os.unlink(tmp_path / "0.npy")
    os.rename(name, tmp_path / f"0.{ext}")  # the first frame: now found at open
    raises_and_leaves_nothing(
        tmp_path, FrameError, rf"0.{ext}: 1 point\(s\) have NaN or infinite", lambda: capture.open(tmp_path)
    )


def test_bad_point_files(tmp_path):
    np.save(tmp_path / "0.npy", np.zeros((5, 2), np.float32))
    raises_and_leaves_nothing(
        tmp_path, FrameError, r"0.npy: points must be a numeric \(N, 3\)", lambda: capture.open(tmp_path)
    )
    (tmp_path / "0.npy").write_bytes(b"not numpy")
    raises_and_leaves_nothing(tmp_path, FrameError, "0.npy: not a readable NumPy", lambda: capture.open(tmp_path))
    os.unlink(tmp_path / "0.npy")
    (tmp_path / "0.ply").write_bytes(b"ply\ngarbage")
    raises_and_leaves_nothing(tmp_path, FrameError, "0.ply: unreadable", lambda: capture.open(tmp_path))


def test_bad_metadata_files(tmp_path):
    write_layout(tmp_path, n=3)
    (tmp_path / "timestamps.txt").write_text("0.0\n0.1\n")
    raises_and_leaves_nothing(
        tmp_path,
        LayoutError,
        "timestamps.txt: has 2 timestamps but the recording has 3",
        lambda: capture.open(tmp_path),
    )
    (tmp_path / "timestamps.txt").write_text("0.0\n0.1\n0.1\n")
    raises_and_leaves_nothing(
        tmp_path, LayoutError, "timestamps.txt: timestamps must be finite and strictly", lambda: capture.open(tmp_path)
    )
    os.unlink(tmp_path / "timestamps.txt")
    (tmp_path / "trajectory.log").write_text("0 0 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    raises_and_leaves_nothing(
        tmp_path, LayoutError, "trajectory.log: has 1 poses but the recording has 3", lambda: capture.open(tmp_path)
    )
    (tmp_path / "trajectory.log").write_text("0 0 1\n1 0 0\n")
    raises_and_leaves_nothing(
        tmp_path, LayoutError, "trajectory.log: not an Open3D .log", lambda: capture.open(tmp_path)
    )
    os.unlink(tmp_path / "trajectory.log")
    (tmp_path / "meta.json").write_text('{"fps": -3}')
    raises_and_leaves_nothing(tmp_path, CaptureError, "meta.json: fps must be positive", lambda: capture.open(tmp_path))
    os.unlink(tmp_path / "meta.json")
    raises_and_leaves_nothing(
        tmp_path, CaptureError, "depth_scale must be positive", lambda: capture.open(tmp_path, depth_scale=0)
    )
    rec = capture.open(tmp_path)
    raises_and_leaves_nothing(tmp_path, CaptureError, "workspace must be", lambda: rec.to_sequence(workspace=(1, 2)))
    raises_and_leaves_nothing(
        tmp_path, CaptureError, "depth_range must satisfy", lambda: rec.to_sequence(depth_range=(2, 1))
    )
    with pytest.raises(TypeError, match="voxel"):
        rec.to_sequence(voxelsize=0.01)


def test_tum_bad_inputs(tmp_path):
    (tmp_path / "depth").mkdir()
    (tmp_path / "rgb").mkdir()
    for t in (1.0, 1.033):
        cv2.imwrite(str(tmp_path / "depth" / f"{t}.png"), np.full((H, W), 3000, np.uint16))
        cv2.imwrite(str(tmp_path / "rgb" / f"{t}.png"), np.zeros((H, W, 3), np.uint8))
    (tmp_path / "depth.txt").write_text("1.0 depth/1.0.png\n1.033 depth/1.033.png\n")
    (tmp_path / "rgb.txt").write_text("2.0 rgb/1.0.png\n")
    raises_and_leaves_nothing(
        tmp_path, LayoutError, "no colour frame in rgb.txt lies within 20 ms", lambda: capture.open(tmp_path)
    )
    (tmp_path / "rgb.txt").write_text("1.0 rgb/1.0.png\nbad line\n")
    raises_and_leaves_nothing(
        tmp_path, LayoutError, r"rgb.txt:2: expected 'timestamp filename'", lambda: capture.open(tmp_path)
    )
    (tmp_path / "rgb.txt").write_text("1.0 rgb/1.0.png\n1.033 rgb/1.033.png\n")
    # 64x48 images and no JSON: the TUM default intrinsics (640x480) do not fit.
    raises_and_leaves_nothing(tmp_path, IntrinsicsError, "intrinsics are for 640x480", lambda: capture.open(tmp_path))


def test_bad_video_containers(tmp_path):
    (tmp_path / "x.bag").write_bytes(b"\x00" * 100)
    raises_and_leaves_nothing(
        tmp_path, LayoutError, "x.bag: not a readable RealSense", lambda: capture.open(tmp_path / "x.bag")
    )
    (tmp_path / "x.mkv").write_bytes(b"\x00" * 100)
    raises_and_leaves_nothing(tmp_path, CaptureError, "x.mkv: ", lambda: capture.open(tmp_path / "x.mkv"))


def test_av2_without_reader_module_says_so(tmp_path, monkeypatch):
    import sys

    (tmp_path / "sensors" / "lidar").mkdir(parents=True)
    (tmp_path / "sensors" / "lidar" / "1.feather").write_bytes(b"")
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # as if pyarrow were not installed
    raises_and_leaves_nothing(tmp_path, CaptureError, "needs pyarrow", lambda: capture.open(tmp_path))
