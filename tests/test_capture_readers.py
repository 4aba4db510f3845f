"""Readers of the RGB-D front end on tiny layouts written here (64x48), with independent oracles."""

import json
import os

import cv2
import numpy as np
import pytest

import capture
from capture.geometry import backproject_depth, project_points
from capture.intrinsics import TUM_DEFAULT, Intrinsics, load_intrinsics
from capture.timing import associate
from capture.preprocess import cap_indices, voxel_downsample_indices

H, W = 48, 64
K = np.array([[60.0, 0.0, 31.5], [0.0, 62.0, 23.25], [0.0, 0.0, 1.0]])


def intrinsics_json(path, K=K, width=W, height=H):
    # Open3D stores the matrix column-major: the columns one after another.
    with open(path, "w") as f:
        json.dump({"width": width, "height": height, "intrinsic_matrix": K.T.reshape(-1).tolist()}, f)
    return path


def write_open3d(root, n=3, seed=0, scale=1000.0, zero_frac=0.2, json_name="camera_intrinsic.json"):
    """An Open3D layout: color/%06d.png (RGB written as BGR), depth/%06d.png uint16; returns (raw, rgb)."""
    rng = np.random.default_rng(seed)
    os.makedirs(os.path.join(root, "color"))
    os.makedirs(os.path.join(root, "depth"))
    raws, rgbs = [], []
    for i in range(n):
        raw = rng.integers(200, 1500, size=(H, W)).astype(np.uint16)  # 0.2-1.5 m at 1000/m
        raw[rng.random((H, W)) < zero_frac] = 0
        rgb = rng.integers(0, 256, size=(H, W, 3)).astype(np.uint8)
        cv2.imwrite(os.path.join(root, "depth", f"{i:06d}.png"), raw)
        cv2.imwrite(os.path.join(root, "color", f"{i:06d}.png"), rgb[:, :, ::-1])
        raws.append(raw)
        rgbs.append(rgb)
    intrinsics_json(os.path.join(root, json_name))
    return raws, rgbs


def write_log(path, poses):
    with open(path, "w") as f:
        for i, T in enumerate(poses):
            f.write(f"{i} {i} {i + 1}\n")
            for row in T:
                f.write(" ".join(f"{v:.17g}" for v in row) + "\n")


# ---- intrinsics ----------------------------------------------------------------------------


def test_intrinsics_json_is_column_major(tmp_path):
    Ks = np.array([[500.0, 1.5, 330.0], [0.0, 510.0, 250.0], [0.0, 0.0, 1.0]])
    p = tmp_path / "cam.json"
    # Written by hand in Open3D's order: K00 K10 K20 K01 K11 K21 K02 K12 K22.
    p.write_text(json.dumps({"width": 640, "height": 480, "intrinsic_matrix": [500, 0, 0, 1.5, 510, 0, 330, 250, 1]}))
    intr = load_intrinsics(p)
    np.testing.assert_array_equal(intr.K, Ks)
    assert (intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy) == (640, 480, 500, 510, 330, 250)
    # Round trip through to_json, and agreement with Open3D's own reader of the same file.
    p2 = tmp_path / "back.json"
    p2.write_text(intr.to_json())
    assert load_intrinsics(p2) == intr
    import open3d as o3d

    o3d_intr = o3d.io.read_pinhole_camera_intrinsic(str(p))
    np.testing.assert_array_equal(np.asarray(o3d_intr.intrinsic_matrix), Ks)


def test_row_major_json_is_rejected(tmp_path):
    p = tmp_path / "rowmajor.json"
    p.write_text(json.dumps({"width": 640, "height": 480, "intrinsic_matrix": K.reshape(-1).tolist()}))
    with pytest.raises(capture.IntrinsicsError, match="column-major"):
        load_intrinsics(p)


def test_tum_default():
    np.testing.assert_array_equal(TUM_DEFAULT.K, [[525, 0, 319.5], [0, 525, 239.5], [0, 0, 1]])
    assert (TUM_DEFAULT.width, TUM_DEFAULT.height) == (640, 480)


# ---- back-projection ------------------------------------------------------------------------


def test_backproject_matches_open3d_and_reprojects():
    import open3d as o3d

    rng = np.random.default_rng(1)
    depth = rng.uniform(0.3, 2.0, size=(H, W)).astype(np.float32)
    depth[rng.random((H, W)) < 0.3] = 0
    depth[3, 4] = np.nan
    mask = np.ones((H, W), bool)
    mask[:5] = False
    pts, pix = backproject_depth(depth, K, mask)
    valid = np.isfinite(depth) & (depth > 0) & mask
    assert pts.dtype == np.float32 and pix.dtype == np.int32 and len(pts) == valid.sum()
    np.testing.assert_array_equal(pix, np.argwhere(valid))  # row-major (row, col)
    # Projection back lands on the source pixel at the source depth.
    np.testing.assert_allclose(project_points(pts, K), pix, atol=1e-3)
    np.testing.assert_allclose(pts[:, 2], depth[pix[:, 0], pix[:, 1]], rtol=1e-6)
    # Open3D's own back-projection of the same depth (it keeps valid pixels in row-major order too).
    d = np.where(valid, depth, 0).astype(np.float32)
    intr = o3d.camera.PinholeCameraIntrinsic(W, H, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    pc = o3d.geometry.PointCloud.create_from_depth_image(
        o3d.geometry.Image(d), intr, depth_scale=1.0, depth_trunc=100.0
    )
    np.testing.assert_allclose(pts, np.asarray(pc.points), atol=1e-5)


# ---- Open3D layout ------------------------------------------------------------------------


def test_open3d_layout_reads_lazily(tmp_path):
    raws, rgbs = write_open3d(tmp_path, n=3)
    rec = capture.open(tmp_path)
    assert rec.kind == "open3d" and len(rec) == 3 and rec.fps == 30.0
    np.testing.assert_allclose(rec.times, [0, 1 / 30, 2 / 30])
    np.testing.assert_array_equal(rec.intrinsics.K, K)
    assert rec.poses is None and not rec.has_gt and rec.depth_scale == 1000.0
    frames = list(rec)
    assert [f.index for f in frames] == [0, 1, 2]
    for f, raw, rgb in zip(frames, raws, rgbs):
        assert f.depth.dtype == np.float32 and f.depth.shape == (H, W)
        np.testing.assert_array_equal(f.depth, raw.astype(np.float32) / np.float32(1000))
        np.testing.assert_array_equal(f.color, rgb)  # RGB order, not OpenCV's BGR
        assert f.points is None
    assert rec[-1].index == 2
    with pytest.raises(IndexError):
        rec[3]


def test_open3d_layout_times_poses_gt(tmp_path):
    write_open3d(tmp_path, n=3)
    (tmp_path / "meta.json").write_text(json.dumps({"fps": 15}))
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, :3, 3] = np.arange(9).reshape(3, 3) * 0.1
    write_log(tmp_path / "trajectory.log", poses)
    (tmp_path / "gt").mkdir()
    rec = capture.open(tmp_path)
    assert rec.fps == 15 and rec.has_gt
    np.testing.assert_allclose(rec.times, [0, 1 / 15, 2 / 15])
    np.testing.assert_allclose(rec.poses, poses)
    (tmp_path / "timestamps.txt").write_text("10.0\n10.05\n10.2\n")
    rec = capture.open(tmp_path)
    np.testing.assert_allclose(rec.times, [0, 0.05, 0.2])
    assert rec.start_time == 10.0 and abs(rec.fps - 1 / 0.1) < 1e-9  # 1 / median spacing
    rec = capture.open(tmp_path, fps=5, depth_scale=500)
    np.testing.assert_allclose(rec.times, [0, 0.2, 0.4])
    np.testing.assert_allclose(rec[0].depth[rec[0].depth > 0].min(), 200 / 500)


def test_intrinsics_override_matrix_and_json(tmp_path):
    write_open3d(tmp_path / "rec", n=2, json_name="whatever.json")  # a single other *.json is found
    K2 = K.copy()
    K2[0, 0] = 70
    rec = capture.open(tmp_path / "rec", intrinsics=K2)
    assert rec.intrinsics.width == W and rec.intrinsics.height == H
    np.testing.assert_array_equal(rec.intrinsics.K, K2)
    rec = capture.open(tmp_path / "rec", intrinsics=intrinsics_json(tmp_path / "k.json", K2))
    np.testing.assert_array_equal(rec.intrinsics.K, K2)


# ---- TUM --------------------------------------------------------------------------------


def test_associate_nearest_within_20ms():
    rng = np.random.default_rng(3)
    t_d = np.sort(rng.uniform(0, 3, 60))
    t_c = np.sort(rng.uniform(0, 3, 70))
    pairs = associate(t_d, t_c, 0.02)
    # Oracle: TUM associate.py (all candidate pairs, closest first, each stamp used once).
    cand = sorted((abs(a - b), i, j) for i, a in enumerate(t_d) for j, b in enumerate(t_c) if abs(a - b) <= 0.02)
    ua, ub, want = set(), set(), []
    for _, i, j in cand:
        if i not in ua and j not in ub:
            ua.add(i), ub.add(j), want.append((i, j))
    assert sorted(want) == [tuple(p) for p in pairs]
    assert len(pairs) > 10
    assert np.all(np.abs(t_d[pairs[:, 0]] - t_c[pairs[:, 1]]) <= 0.02)


def test_tum_layout(tmp_path):
    rng = np.random.default_rng(4)
    (tmp_path / "rgb").mkdir()
    (tmp_path / "depth").mkdir()
    t_depth = [100.000, 100.033, 100.066, 100.100]
    # depth 100.033 has no colour within 20 ms; 100.066 takes 100.071 (5 ms) over 100.060 (6 ms).
    t_rgb = [100.005, 100.060, 100.071, 100.115]
    raws = {}
    for t in t_depth:
        raw = rng.integers(1000, 8000, size=(H, W)).astype(np.uint16)
        cv2.imwrite(str(tmp_path / "depth" / f"{t:.6f}.png"), raw)
        raws[t] = raw
    for t in t_rgb:
        cv2.imwrite(str(tmp_path / "rgb" / f"{t:.6f}.png"), np.full((H, W, 3), int(t * 1000) % 256, np.uint8))
    (tmp_path / "depth.txt").write_text(
        "# depth maps\n# file\n# timestamp filename\n" + "".join(f"{t:.6f} depth/{t:.6f}.png\n" for t in t_depth)
    )
    (tmp_path / "rgb.txt").write_text("# color images\n" + "".join(f"{t:.6f} rgb/{t:.6f}.png\n" for t in t_rgb))
    intrinsics_json(tmp_path / "camera.json")
    rec = capture.open(tmp_path)
    assert rec.kind == "tum" and len(rec) == 3 and rec.depth_scale == 5000
    np.testing.assert_allclose(rec.depth_times_abs, [100.000, 100.066, 100.100])
    assert [os.path.basename(p) for p in rec.color_files] == ["100.005000.png", "100.071000.png", "100.115000.png"]
    np.testing.assert_allclose(rec.times, [0, 0.066, 0.100], atol=1e-9)
    assert rec.start_time == 100.0
    f = rec[1]
    np.testing.assert_array_equal(f.depth, raws[rec.depth_times_abs[1]].astype(np.float32) / np.float32(5000))
    assert f.color[0, 0, 0] == 100071 % 256  # the colour image of 100.071
    assert rec.poses is None


def test_tum_groundtruth_poses_interpolated(tmp_path):
    from scipy.spatial.transform import Rotation, Slerp

    (tmp_path / "rgb").mkdir()
    (tmp_path / "depth").mkdir()
    for t in (1.0, 1.1):
        cv2.imwrite(str(tmp_path / "depth" / f"{t}.png"), np.full((H, W), 3000, np.uint16))
        cv2.imwrite(str(tmp_path / "rgb" / f"{t}.png"), np.zeros((H, W, 3), np.uint8))
    (tmp_path / "depth.txt").write_text("1.0 depth/1.0.png\n1.1 depth/1.1.png\n")
    (tmp_path / "rgb.txt").write_text("1.0 rgb/1.0.png\n1.1 rgb/1.1.png\n")
    intrinsics_json(tmp_path / "camera.json")
    tg = np.array([0.99, 1.005, 1.09, 1.11])
    rots = Rotation.from_rotvec([[0, 0, 0], [0.1, 0.2, 0], [0.3, -0.1, 0.2], [0.35, 0, 0.2]])
    trans = np.array([[0, 0, 0], [1, 0, 0], [1, 2, 0], [1, 2, 3]], float)
    q = rots.as_quat()  # x y z w, TUM's order
    (tmp_path / "groundtruth.txt").write_text(
        "# timestamp tx ty tz qx qy qz qw\n"
        + "".join(" ".join(repr(float(v)) for v in [t, *p, *qq]) + "\n" for t, p, qq in zip(tg, trans, q))
    )
    rec = capture.open(tmp_path)
    want_R = Slerp(tg, rots)([1.0, 1.1]).as_matrix()
    want_t = np.stack([np.interp([1.0, 1.1], tg, trans[:, k]) for k in range(3)], 1)
    np.testing.assert_allclose(rec.poses[:, :3, :3], want_R, atol=1e-9)
    np.testing.assert_allclose(rec.poses[:, :3, 3], want_t, atol=1e-9)


# ---- preprocessing ---------------------------------------------------------------------------


@pytest.mark.parametrize("extent", [0.05, 1e6])  # 1e6 m: too many voxels for one int64 key
def test_voxel_downsample_keeps_one_real_point_nearest_centroid(extent):
    rng = np.random.default_rng(5)
    p = rng.uniform(-0.05, 0.05, size=(3000, 3))
    p[::2] += rng.choice([-extent, extent], size=(1500, 3))
    p = p.astype(np.float32)
    vs = 0.01
    idx = voxel_downsample_indices(p, vs)
    keys = np.floor(p.astype(np.float64) / vs).astype(np.int64)
    # Oracle: a plain loop over voxels.
    groups = {}
    for i, k in enumerate(map(tuple, keys)):
        groups.setdefault(k, []).append(i)
    want = []
    for members in groups.values():
        q = p[members].astype(np.float64)
        want.append(members[int(np.argmin(np.sum((q - q.mean(0)) ** 2, 1)))])
    np.testing.assert_array_equal(idx, np.sort(want))


def test_to_sequence_voxel_keeps_valid_source_pixels(tmp_path):
    raws, rgbs = write_open3d(tmp_path, n=3)
    rec = capture.open(tmp_path)
    seq = rec.to_sequence(voxel_size=0.02, depth_range=(0.3, 1.2))
    assert len(seq) == 3 and seq.image_size == (H, W)
    np.testing.assert_array_equal(seq.intrinsics, K)
    np.testing.assert_allclose(seq.times, rec.times)
    assert seq.meta["kind"] == "open3d" and seq.meta["fps"] == 30 and seq.meta["depth_scale"] == 1000
    assert seq.meta["preprocessing"]["voxel_size"] == 0.02
    full_counts = []
    for i in range(3):
        depth = raws[i].astype(np.float32) / np.float32(1000)
        pts, pix, col = seq.points[i], seq.pixels[i], seq.colors[i]
        r, c = pix[:, 0], pix[:, 1]
        d = depth[r, c]
        assert np.all((d >= 0.3) & (d <= 1.2))
        # Each kept point is the back-projection of its own pixel's depth, bit for bit.
        one = np.zeros((H, W), bool)
        one[r, c] = True
        bp, bpix = backproject_depth(depth, K, one)
        order = np.lexsort((c, r))
        np.testing.assert_array_equal(bpix, pix[order])
        np.testing.assert_array_equal(bp, pts[order])
        np.testing.assert_array_equal(col, rgbs[i][r, c])
        # One point per occupied voxel of the range-filtered cloud.
        allp, _ = backproject_depth(depth, K, (depth >= 0.3) & (depth <= 1.2))
        nvox = len(np.unique(np.floor(allp.astype(np.float64) / 0.02).astype(np.int64), axis=0))
        assert len(pts) == nvox
        full_counts.append(len(allp))
    assert all(len(p) < n for p, n in zip(seq.points, full_counts))


def test_point_cap_is_deterministic_for_a_seed(tmp_path):
    write_open3d(tmp_path, n=3)
    rec = capture.open(tmp_path)
    full = rec.to_sequence(voxel_size=None)
    a = rec.to_sequence(voxel_size=None, max_points=300, seed=7)
    b = rec.to_sequence(voxel_size=None, max_points=300, seed=7)
    c = rec.to_sequence(voxel_size=None, max_points=300, seed=8)
    for i in range(3):
        assert len(a.points[i]) == 300
        np.testing.assert_array_equal(a.points[i], b.points[i])
        np.testing.assert_array_equal(a.pixels[i], b.pixels[i])
        assert not np.array_equal(a.pixels[i], c.pixels[i])
        # A subset of the uncapped frame, with matching pixels.
        full_idx = {tuple(p): k for k, p in enumerate(full.pixels[i])}
        k = [full_idx[tuple(p)] for p in a.pixels[i]]
        np.testing.assert_array_equal(full.points[i][k], a.points[i])
    assert not np.array_equal(a.pixels[0], a.pixels[1][: len(a.pixels[0])])  # frames draw differently
    np.testing.assert_array_equal(cap_indices(10, 20, 0, 0), np.arange(10))


def test_workspace_and_frames_and_poses(tmp_path):
    write_open3d(tmp_path, n=4)
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[:, 0, 3] = np.arange(4)
    write_log(tmp_path / "trajectory.log", poses)
    rec = capture.open(tmp_path)
    box = ((-0.1, -0.2, 0.4), (0.3, 0.2, 1.0))
    seq = rec.to_sequence(workspace=box, voxel_size=None, frames=slice(1, 4))
    assert len(seq) == 3 and seq.meta["frame_indices"] == [1, 2, 3]
    np.testing.assert_allclose(seq.poses, poses[1:])
    np.testing.assert_allclose(seq.times, rec.times[1:])
    for i, p in enumerate(seq.points):
        assert np.all((p >= np.array(box[0], np.float32)) & (p <= np.array(box[1], np.float32)))
        allp, _ = backproject_depth(rec[i + 1].depth, K, (rec[i + 1].depth >= 0.1) & (rec[i + 1].depth <= 1.6))
        inside = np.all((allp >= box[0]) & (allp <= box[1]), axis=1)
        assert len(p) == inside.sum() > 0


def _plane_scene(rng, n_plane=4000, n_obj=800, n_far=20):
    plane = np.c_[rng.uniform(-0.5, 0.5, (n_plane, 2)), rng.normal(0, 0.001, n_plane)]
    obj = rng.uniform([-0.1, -0.1, 0.05], [0.1, 0.1, 0.25], (n_obj, 3))
    far = rng.uniform(2, 3, (n_far, 3)) * rng.choice([-1, 1], (n_far, 3))
    return np.concatenate([plane, obj, far]).astype(np.float32)


def test_points_folder_plane_and_outlier_removal(tmp_path):
    import open3d as o3d

    rng = np.random.default_rng(6)
    clouds = [_plane_scene(rng) for _ in range(4)]
    np.save(tmp_path / "000.npy", clouds[0])
    np.savez(tmp_path / "001.npz", points=clouds[1])
    for i, ext in ((2, "ply"), (3, "pcd")):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(clouds[i].astype(np.float64)))
        pc.colors = o3d.utility.Vector3dVector(np.full((len(clouds[i]), 3), 0.5))
        o3d.io.write_point_cloud(str(tmp_path / f"00{i}.{ext}"), pc)
    rec = capture.open(tmp_path)
    assert rec.kind == "points" and len(rec) == 4 and rec.intrinsics is None and rec.fps == 10
    for i in range(4):
        np.testing.assert_allclose(rec[i].points, clouds[i], atol=1e-6)
    assert rec[2].colors is not None and np.all(rec[2].colors == 128) and rec[0].colors is None
    seq = rec.to_sequence(voxel_size=None, remove_plane=True, remove_outliers=True, seed=1)
    assert seq.pixels is None and seq.intrinsics is None and seq.colors is None  # not every frame has colours
    for i, p in enumerate(seq.points):
        z = p[:, 2]
        assert np.sum(np.abs(z) < 0.01) < 0.01 * 4000  # the plane is gone
        assert np.sum((z > 0.04) & (np.abs(p[:, 0]) < 0.2)) >= 0.95 * 800  # the object stays
        assert np.all(np.abs(p) < 1.5)  # far isolated points removed as outliers
    again = rec.to_sequence(voxel_size=None, remove_plane=True, remove_outliers=True, seed=1)
    for p, q in zip(seq.points, again.points):
        np.testing.assert_array_equal(p, q)


def test_point_folder_times_and_depth_range(tmp_path):
    rng = np.random.default_rng(8)
    for i in range(3):
        np.save(tmp_path / f"f{i}.npy", rng.uniform(-5, 5, (500, 3)).astype(np.float32))
    (tmp_path / "meta.json").write_text('{"fps": 20}')
    rec = capture.open(tmp_path)
    np.testing.assert_allclose(rec.times, [0, 0.05, 0.1])
    seq = rec.to_sequence(voxel_size=None, depth_range=(1.0, 4.0))
    for i, p in enumerate(seq.points):
        r = np.linalg.norm(rec[i].points, axis=1)
        assert len(p) == np.sum((r >= 1) & (r <= 4))


# ---- other entry points ---------------------------------------------------------------------


def test_record_without_camera_raises_and_writes_nothing(tmp_path):
    from capture.record import record

    with pytest.raises(capture.NoDeviceError, match="no RealSense device"):
        record(tmp_path / "out.bag", 1.0)
    assert os.listdir(tmp_path) == []


def test_av2_layout_is_detected(tmp_path):
    from capture.opening import detect

    (tmp_path / "sensors" / "lidar").mkdir(parents=True)
    (tmp_path / "sensors" / "lidar" / "315966265659927000.feather").write_bytes(b"")
    assert detect(tmp_path) == "av2"


def test_submodules_are_lazy_attributes():
    import importlib

    assert capture.preprocess is importlib.import_module("capture.preprocess")
    assert capture.backproject_depth is backproject_depth
    with pytest.raises(AttributeError):
        capture.no_such_thing


def test_depth_only_open3d_layout_and_intrinsics_object(tmp_path):
    write_open3d(tmp_path, n=2)
    import shutil

    shutil.rmtree(tmp_path / "color")
    rec = capture.open(tmp_path, intrinsics=Intrinsics(K, W, H))
    assert rec[0].color is None
    seq = rec.to_sequence()
    assert seq.colors is None and seq.pixels is not None and len(seq) == 2
    with pytest.raises(capture.IntrinsicsError, match="focal lengths must be positive"):
        Intrinsics(np.diag([-1.0, 1.0, 1.0]), W, H)
    assert Intrinsics(K, W, H).image_size == (H, W)


class _FakeBag:
    """Stands in for open3d.t.io.RSBagReader (no .bag can be made without a camera): 4 frames."""

    frames_us = [1_000_000, 1_033_000, 1_066_000, 1_100_000]

    def __init__(self):
        self.pos, self.opened, self.seeks = 0, False, []

    def open(self, path):
        self.opened = True
        return True

    def is_opened(self):
        return self.opened

    def close(self):
        self.opened = False

    @property
    def metadata(self):
        import open3d as o3d

        m = o3d.t.io.RGBDVideoMetadata()
        m.width, m.height, m.fps, m.depth_scale = W, H, 30.0, 4000.0
        m.intrinsics = o3d.camera.PinholeCameraIntrinsic(W, H, K)
        return m

    def is_eof(self):
        return self.pos >= len(self.frames_us)

    def get_timestamp(self):
        return self.frames_us[self.pos - 1]

    def seek_timestamp(self, t):
        self.seeks.append(t)
        self.pos = self.frames_us.index(t)
        return True

    def next_frame(self):
        import open3d as o3d

        if self.is_eof():
            return o3d.t.geometry.RGBDImage()
        i = self.pos
        self.pos += 1
        depth = np.full((H, W, 1), 1000 * (i + 1), np.uint16)
        color = np.full((H, W, 3), i, np.uint8)
        return o3d.t.geometry.RGBDImage(
            o3d.t.geometry.Image(o3d.core.Tensor(color)), o3d.t.geometry.Image(o3d.core.Tensor(depth))
        )


def test_realsense_reader_counts_seeks_and_scales(tmp_path, monkeypatch):
    import open3d as o3d

    fakes = []
    monkeypatch.setattr(o3d.t.io, "RSBagReader", lambda: fakes.append(_FakeBag()) or fakes[-1])
    bag = tmp_path / "x.bag"
    bag.write_bytes(b"")
    rec = capture.open(bag)
    assert rec.kind == "realsense" and len(rec) == 4 and rec.depth_scale == 4000.0
    np.testing.assert_allclose(rec.times, [0, 0.033, 0.066, 0.1])
    np.testing.assert_array_equal(rec.intrinsics.K, K)
    f2 = rec[2]
    assert fakes[0].seeks == [1_066_000]
    np.testing.assert_array_equal(f2.depth, np.full((H, W), 3000 / 4000, np.float32))
    assert f2.color.shape == (H, W, 3) and np.all(f2.color == 2)
    assert rec[3].index == 3 and fakes[0].seeks == [1_066_000]  # sequential: no seek
    assert [f.color[0, 0, 0] for f in rec] == [0, 1, 2, 3]
    assert len(rec.to_sequence(voxel_size=None, depth_range=(0.1, 1.0))) == 4
