"""Argoverse 2: the log reader (hand-made tiny log + the shared real pair) and the AV2 scorer."""

import json
import os

import numpy as np
import pytest

from conftest import shared_data

pa = pytest.importorskip("pyarrow")
import pyarrow.feather as pf  # noqa: E402

from capture.readers.argoverse import (
    AV2Recording,
    in_range,
    load_av2_labels,
    quat_to_matrix,  # noqa: E402
    reference_frame,
)
from capture.errors import CaptureError, LayoutError  # noqa: E402
from capture.geometry import rigid_transform  # noqa: E402
from taichi_flow.scoring.av2 import (
    CLASS_NAMES,
    ego_flow_to_label_convention,
    metaclass_ids,  # noqa: E402
    score_av2,
)

LOG = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"


# ---- a tiny hand-made log ------------------------------------------------------------------
def _write_log(root, sweeps, city_t):
    """sweeps: list of (N, 3) ego points; city_t: per-sweep city translation (identity rotation)."""
    lid = root / "sensors" / "lidar"
    lid.mkdir(parents=True)
    ts = [1000 + 100_000_000 * i for i in range(len(sweeps))]
    for t, p in zip(ts, sweeps):
        p = np.asarray(p, np.float16)
        pf.write_feather(
            pa.table({"x": p[:, 0], "y": p[:, 1], "z": p[:, 2], "intensity": np.zeros(len(p), np.uint8)}),
            str(lid / f"{t}.feather"),
        )
    tt = np.asarray(city_t, np.float64)
    pf.write_feather(
        pa.table(
            {
                "timestamp_ns": np.asarray(ts, np.int64),
                "qw": np.ones(len(ts)),
                "qx": np.zeros(len(ts)),
                "qy": np.zeros(len(ts)),
                "qz": np.zeros(len(ts)),
                "tx_m": tt[:, 0],
                "ty_m": tt[:, 1],
                "tz_m": tt[:, 2],
            }
        ),
        str(root / "city_SE3_egovehicle.feather"),
    )
    m = root / "map"
    m.mkdir()
    h = np.zeros((10, 10), np.float16)  # 1 m cells, ground at z = 0; rows = y, cols = x
    h[5, 5] = np.nan
    np.save(m / "tiny_ground_height_surface____PIT.npy", h)
    (m / "tiny___img_Sim2_city.json").write_text(json.dumps({"R": [1, 0, 0, 1], "t": [0.0, 0.0], "s": 1.0}))
    return ts


def test_tiny_log_ground_and_crop(tmp_path):
    pts0 = [
        (2.5, 3.5, 0.1),  # 0: within 0.4 m of the ground -> ground
        (2.5, 3.5, 1.0),  # 1: above -> kept
        (2.5, 3.5, -1.0),  # 2: below the ground -> ground
        (50.0, 3.0, 1.0),  # 3: outside the range crop (x > 48)
        (20.5, 3.5, 0.0),  # 4: off the raster (col 20 >= 10): height NaN -> kept
        (5.5, 5.5, 0.1),  # 5: NaN raster cell -> kept
        (3.5, 3.5, 2.5),
    ]  # 6: z = 2.5 is on the crop boundary: strict -> removed
    pts1 = [
        (1.5, 3.5, 0.1),  # city (2.5, 3.5, 0.1) -> ground (the pose is used)
        (1.5, 3.5, 1.0),
    ]
    _write_log(tmp_path, [pts0, pts1], [(0, 0, 0), (1, 0, 0)])
    rec = AV2Recording(str(tmp_path))
    assert len(rec) == 2 and rec.kind == "av2" and rec.fps == 10 and rec.intrinsics is None
    assert rec.times[1] == pytest.approx(0.1) and rec[0].depth is None and rec[0].color is None
    assert not rec.has_gt and rec.poses.shape == (2, 4, 4)
    seq = rec.to_sequence()
    np.testing.assert_array_equal(seq.point_data["keep_index"][0], [1, 4, 5])
    np.testing.assert_array_equal(seq.point_data["keep_index"][1], [1])
    assert seq.meta["reference_frame"] == 1 and seq.meta["preset"] == "lidar" and seq.poses is None
    # the common frame is ego1, one metre ahead of ego0: frame-0 points shift by -1 m in x
    stored0 = np.asarray(pts0, np.float16).astype(np.float32)  # sweeps store float16
    np.testing.assert_allclose(seq.points[0], stored0[[1, 4, 5]] - [1, 0, 0], atol=1e-6)
    np.testing.assert_allclose(seq.points[1], [[1.5, 3.5, 1.0]], atol=1e-6)
    own = rec.to_sequence(common_frame=False)
    np.testing.assert_allclose(own.to_common(0), seq.points[0], atol=1e-6)
    np.testing.assert_array_equal(own.points[0], stored0[[1, 4, 5]])
    keep_all = rec.to_sequence(remove_ground=False, range_crop=None)
    assert len(keep_all.points[0]) == 7
    with pytest.raises(CaptureError, match="no point left"):
        AV2Recording(str(tmp_path), frames=[1]).to_sequence(range_crop=(-1, -1, -1, 0, 0, 0))


def test_tiny_log_bad_input(tmp_path):
    with pytest.raises(LayoutError, match="no such folder"):
        AV2Recording(str(tmp_path / "nope"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(LayoutError, match="lidar"):
        AV2Recording(str(tmp_path / "empty"))
    ts = _write_log(tmp_path / "log", [[(1, 1, 1)], [(1, 1, 1)]], [(0, 0, 0), (0, 0, 0)])
    os.unlink(tmp_path / "log" / "map" / "tiny_ground_height_surface____PIT.npy")
    rec = AV2Recording(str(tmp_path / "log"))
    with pytest.raises(LayoutError, match="remove_ground=False"):
        rec.to_sequence()
    assert len(rec.to_sequence(remove_ground=False).points[0]) == 1
    with pytest.raises(CaptureError, match="flow_labels.feather"):
        load_av2_labels(str(tmp_path / "log"))
    (tmp_path / "log" / "sensors" / "lidar" / f"{ts[0]}.feather").write_bytes(b"garbage")
    with pytest.raises(CaptureError, match=f"{ts[0]}.feather"):
        rec[0]


def test_helpers():
    # quaternion (scalar first) of 90 degrees about z
    R = quat_to_matrix(np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4))
    np.testing.assert_allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    assert [reference_frame(n) for n in (1, 2, 3, 5, 6)] == [0, 1, 2, 3, 3]
    assert CLASS_NAMES[19] == "REGULAR_VEHICLE" and CLASS_NAMES[17] == "PEDESTRIAN" and len(CLASS_NAMES) == 31
    np.testing.assert_array_equal(metaclass_ids([0, 19, 17, 3, 6, 5, 1]), [0, 1, 3, 4, 2, -1, -1])
    assert in_range(np.array([[47.9, 0, 0], [48.0, 0, 0]])).tolist() == [True, False]


def test_ego_flow_to_label_convention_maths():
    rng = np.random.default_rng(0)
    a = 0.3
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    E = np.tile(np.eye(4), (2, 1, 1))
    E[0, :3, :3], E[0, :3, 3] = Rz, [1.0, 2.0, 0.5]
    E[1, :3, 3] = [3.0, -1.0, 0.0]
    p0 = rng.normal(size=(20, 3))
    f_c = rng.normal(size=(20, 3)) * 0.1
    out = ego_flow_to_label_convention(f_c, p0, E)
    # oracle: the t1 position c0 + f_c written in ego1 coordinates, minus p0
    c1 = (p0 @ Rz.T + [1.0, 2.0, 0.5]) + f_c
    np.testing.assert_allclose(out, (c1 - [3.0, -1.0, 0.0]) - p0, atol=1e-6)
    np.testing.assert_allclose(ego_flow_to_label_convention(f_c @ Rz, p0, E, axes="ego"), out, atol=1e-6)
    np.testing.assert_allclose(ego_flow_to_label_convention(f_c, p0, None), f_c, atol=1e-7)


# ---- the shared real pair -------------------------------------------------------------------
@pytest.fixture(scope="module")
def pair():
    d = shared_data("av2_pair", LOG)
    rec = AV2Recording(d)
    return d, rec, load_av2_labels(d), rec.to_sequence()


def test_real_pair_reader(pair):
    d, rec, labels, seq = pair
    raw = [rec[i].points for i in range(2)]
    assert [len(p) for p in raw] == [99229, 99466] and raw[0].dtype == np.float32
    assert rec.has_gt and rec.times[1] == pytest.approx(0.1002, abs=1e-4)
    ground0 = rec.ground.is_ground(rigid_transform(rec.poses[0], raw[0]))
    assert 0.10 < ground0.mean() < 0.30  # 18.8 % at 0.4 m
    # av2's label generator marks ground with the same raster at 0.3 m: our lookup reproduces it
    assert np.mean(rec.ground.is_ground(rigid_transform(rec.poses[0], raw[0]), 0.3) == labels["is_ground"]) > 0.9999
    k0 = seq.point_data["keep_index"][0]
    assert seq.meta["reference_frame"] == 1 and len(seq) == 2
    assert 40_000 < len(k0) < 70_000 and not ground0[k0].any() and in_range(raw[0][k0]).all()
    # frame 1 is the common frame: its points are the raw ones; frame 0 moved by ego1_SE3_ego0
    np.testing.assert_allclose(seq.points[1], raw[1][seq.point_data["keep_index"][1]], atol=1e-5)
    E0 = np.asarray(seq.meta["ego_to_common"][0])
    np.testing.assert_allclose(E0[:3, :3], labels["ego_motion"][:3, :3], atol=1e-5)
    np.testing.assert_allclose(E0[:3, 3], labels["ego_motion"][:3, 3], atol=2e-3)  # npz is float32 of ~5 km poses


def test_real_pair_one_frame(pair):
    from scipy.spatial import cKDTree

    d, rec, labels, seq = pair
    own = rec.to_sequence(common_frame=False)
    bg = labels["classes"][seq.point_data["keep_index"][0]] == 0  # static structure of frame 0
    tree = cKDTree(seq.points[1])
    aligned = np.median(tree.query(seq.points[0][bg])[0])
    unaligned = np.median(tree.query(own.points[0][bg])[0])
    assert aligned < 0.04 and unaligned > 1.5 * aligned  # measured 3.2 cm vs 6.0 cm
    np.testing.assert_allclose(own.to_common(0), seq.points[0], atol=1e-4)


def test_real_pair_point_cap_is_seeded(pair):
    d, rec, labels, seq = pair
    a, b = rec.to_sequence(max_points=5000, seed=3), rec.to_sequence(max_points=5000, seed=3)
    assert a.num_points == [5000, 5000]
    np.testing.assert_array_equal(a.point_data["keep_index"][0], b.point_data["keep_index"][0])
    assert np.isin(a.point_data["keep_index"][0], seq.point_data["keep_index"][0]).all()


def test_labels_static_flow_is_ego_motion(pair):
    d, rec, labels, seq = pair
    p0 = labels["points0"]
    assert labels["flow"].shape == (99229, 3) and labels["classes"].dtype == np.uint8
    assert labels["dynamic"].sum() == 2037 and labels["ego_motion_source"] == "ego_motion.npz"
    bg = (labels["classes"] == 0) & ~labels["dynamic"]
    e = np.linalg.norm(labels["flow"][bg] - (rigid_transform(labels["ego_motion"], p0[bg]) - p0[bg]), axis=1)
    assert np.quantile(e, 0.9999) < 2e-5 and e.max() < 2.5e-5  # measured max 2.08e-5 (float32 labels)


def test_score_av2_identities(pair):
    d, rec, labels, seq = pair
    gt, p0 = labels["flow"], labels["points0"]
    perfect = score_av2(gt, labels, p0)
    assert perfect["epe"] == 0 and perfect["acc_strict"] == 1 and perfect["threeway_epe"] == 0
    assert perfect["dynamic_normalized_epe"] == 0
    o = perfect["official"]
    assert o["num_dynamic"] == 1819 and 70_000 < o["num_points"] < 90_000  # of 2037 dynamic, 1819 in the region
    ego = rigid_transform(labels["ego_motion"], p0) - p0
    static = score_av2(ego, labels)  # zero compensated flow
    assert static["dynamic_normalized_epe"] == pytest.approx(1.0, abs=1e-9)
    assert static["buckets"]["classes"]["CAR"]["dynamic_count"] > 1000
    neg = score_av2(2 * ego - gt, labels)  # the negated compensated flow
    assert neg["dynamic_normalized_epe"] == pytest.approx(2.0, abs=1e-6)
    rng = np.random.default_rng(0)
    u = rng.normal(size=gt.shape)
    u *= 0.06 / np.linalg.norm(u, axis=1, keepdims=True)
    pert = score_av2(gt + u, labels)  # every error exactly 6 cm
    assert pert["epe"] == pytest.approx(0.06, abs=1e-6)
    for k in ("BS", "FS", "FD"):
        assert pert["threeway"][k] == pytest.approx(0.06, abs=1e-6)
    region = labels["valid"] & ~labels["is_ground"] & (np.abs(p0[:, 0]) <= 50) & (np.abs(p0[:, 1]) <= 50)
    fast = np.linalg.norm(gt[region], axis=1) > 1.2  # 6 cm is within 5 % only of |gt| > 1.2 m/frame
    assert pert["acc_strict"] == pytest.approx(fast.mean(), abs=1e-9) and pert["acc_relaxed"] == 1.0
    with pytest.raises(ValueError, match="99229"):
        score_av2(gt[:10], labels)


class _ConstantVelocity:
    """A field whose forward flow is the same vector everywhere (model units per frame): the
    run's flow is then known exactly, so the conversion to the labels' convention can be checked."""

    def __init__(self, v):
        self.v = np.asarray(v, np.float64)

    def evaluate(self, x, t, d):
        return np.broadcast_to(self.v * d, np.shape(x)).copy()


def test_run_flow_to_label_convention(pair):
    """A fitted run (a constant-velocity field) maps to the labels' convention, in both frame modes."""
    from taichi_flow.runs.run import Run
    from taichi_flow.units import Units

    d, rec, labels, seq = pair
    v = np.array([0.3, -0.2, 0.05])  # m/frame in the common (ego1) frame, scale 1
    own = rec.to_sequence(common_frame=False)
    p0 = labels["points0"].astype(np.float64)
    E = np.asarray(seq.meta["ego_to_common"])
    want = rigid_transform(E[0], p0) + v - p0  # common frame = ego1: E1 = I
    for s, poses in ((seq, None), (own, own.poses)):
        run = Run(
            path=str(d),
            config={},
            field=_ConstantVelocity(v),
            units=Units(scale=1.0),
            sequence=s,
            num_frames=2,
            poses=poses,
            history=None,
            best_epoch=0,
        )
        out = ego_flow_to_label_convention(run, s.point_data["keep_index"][0], labels)
        q = in_range(p0)
        np.testing.assert_allclose(out[q], want[q], atol=1e-4)
        # outside the crop: the static flow of the labels' ego motion
        np.testing.assert_allclose(out[~q], (rigid_transform(labels["ego_motion"], p0) - p0)[~q], atol=1e-6)
