"""Point tracks against exact trajectories, query builders, visibility on synthetic depth, files."""

import os

import numpy as np
import pytest

from analytic_fields import AffineField, constant_velocity, rotation, rotation_matrix
from taichi_flow.analysis.query import flow_at
from taichi_flow.analysis.tracks import (
    grid_points,
    points_from_mask,
    points_from_pixels,
    save_tracks,
    track,
    visibility,
    write_ply_frames,
)
from taichi_flow.units import Units, time_feature

UNITS = Units(scale=35.0, offset=[0.1, -0.2, 0.5])
K = np.array([[40.0, 0, 15.5], [0, 40.0, 11.5], [0, 0, 1]])


@pytest.fixture
def pts():
    return (np.random.default_rng(0).uniform(-0.2, 0.2, (20, 3)) + [0, 0, 1.0]).astype(np.float32)


def test_constant_velocity_tracks_are_exact(ti32, pts):
    v_f, v_b = np.array([0.01, -0.005, 0.002]), np.array([0.004, 0.003, -0.006])  # metres per frame
    f = constant_velocity(v_f * UNITS.scale, v_b * UNITS.scale)  # backward is NOT -forward
    T, q = 7, 2
    for n in (1, 4):
        tr = track(f, UNITS, T, pts, q, substeps=n)
        assert tr.shape == (T, len(pts), 3) and tr.dtype == np.float32
        np.testing.assert_array_equal(tr[q], pts)  # the query frame is the input, bit for bit
        for i in range(T):
            want = pts + (i - q) * v_f if i >= q else pts + (q - i) * v_b
            np.testing.assert_allclose(tr[i], want, atol=2e-6)


def test_rotation_substeps_converge_to_the_analytic_rotation(ti32):
    w, c_m = 0.15, np.array([0.05, 0.02, 1.0])  # rad per frame about z through c
    f = rotation([0, 0, w], UNITS.to_model(c_m[None])[0])
    p = (c_m + np.array([[0.1, 0, 0], [0, -0.08, 0.03], [0.05, 0.05, -0.02]])).astype(np.float32)
    T, q = 9, 4
    want = np.stack([(p - c_m) @ rotation_matrix([0, 0, 1], w * (i - q)).T + c_m for i in range(T)])
    errs = []
    for n in (1, 2, 4, 8):
        tr = track(f, UNITS, T, p, q, substeps=n)
        errs.append(np.abs(tr - want).max())
    assert all(a > b for a, b in zip(errs, errs[1:])), errs
    assert errs[-1] < errs[0] / 5  # first order: about 1/8 of the n=1 error
    assert errs[-1] < 2e-3


def test_fractional_time_advances_within_a_frame(ti32):
    # f = t * c (time only): the position is a sum of time features at s + k/n (forward) and
    # s - k/n (backward), so a time held at the frame, or a wrong direction, shows.
    c_f, c_b = np.array([1.0, 0.0, -0.5]), np.array([0.0, 2.0, 0.3])
    f = AffineField(c_fwd=c_f, c_back=c_b)
    T, q, p = 6, 3, np.zeros((1, 3), np.float32) + [0.0, 0.0, 1.0]
    for n in (1, 2, 8):
        tr = track(f, UNITS, T, p, q, substeps=n)
        for i in range(T):
            if i >= q:
                tf = sum(time_feature(s + k / n, T) for s in range(q, i) for k in range(n)) / n
                want = p + tf * c_f / UNITS.scale
            else:
                tf = sum(time_feature(s - k / n, T) for s in range(q, i, -1) for k in range(n)) / n
                want = p + tf * c_b / UNITS.scale
            np.testing.assert_allclose(tr[i], want, atol=1e-6)


def test_mixed_query_frames_are_batched_and_match_single_tracks(ti32, pts):
    f = rotation([0.05, 0.1, 0.0], UNITS.to_model(np.array([[0.0, 0.0, 1.0]]))[0])
    T, n = 6, 2
    q = np.arange(len(pts)) % 4 + 1  # frames 1..4
    f.calls = 0
    tr = track(f, UNITS, T, pts, q, substeps=n)
    assert f.calls == ((T - 1) - q.min()) * n + q.max() * n  # one evaluation per time step
    for j in (0, 1, 2, 3):
        alone = track(f, UNITS, T, pts[j : j + 1], int(q[j]), substeps=n)
        np.testing.assert_allclose(tr[:, j], alone[:, 0], atol=1e-6)
        np.testing.assert_array_equal(tr[q[j], j], pts[j])


def test_tracks_with_poses(ti32, pts):
    # A constant common-frame velocity, cameras that rotate and move: frame i's coordinates of the
    # track are R_i^T (c0 + (i - q) v - t_i).
    v = np.array([0.01, 0.0, -0.01])
    f = constant_velocity(v * UNITS.scale)
    T, q = 4, 1
    poses = np.tile(np.eye(4), (T, 1, 1))
    for i in range(T):
        poses[i, :3, :3] = rotation_matrix([0.3, 1, 0.2], 0.2 * i)
        poses[i, :3, 3] = [0.1 * i, -0.05 * i, 0.02]
    c0 = pts.astype(np.float64) @ poses[q, :3, :3].T + poses[q, :3, 3]
    tr = track(f, UNITS, T, pts, q, poses=poses)
    common = track(f, UNITS, T, pts, q, poses=poses, coords="common")
    np.testing.assert_array_equal(tr[q], pts)
    for i in range(T):
        ci = c0 + (i - q) * v
        np.testing.assert_allclose(common[i], ci, atol=5e-6)
        np.testing.assert_allclose(tr[i], (ci - poses[i, :3, 3]) @ poses[i, :3, :3], atol=5e-6)


def test_mlp_track_composes_per_frame_flow(ti32):
    mlp = pytest.importorskip("taichi_flow.engine.fields.mlp")
    field = mlp.MLPField(depth=2, width=16, seed=3)
    units = Units(scale=35.0)
    p = np.random.default_rng(1).uniform(-0.1, 0.1, (10, 3)).astype(np.float32)
    T = 4
    tr = track(field, units, T, p, 0)
    x = p.astype(np.float64)
    for i in range(1, T):  # substeps=1 is repeated one-frame flow with time advancing
        x = x + flow_at(field, units, T, i - 1, x)
        np.testing.assert_allclose(tr[i], x, rtol=1e-4, atol=1e-5)


def test_bad_track_inputs(ti32, pts):
    f = constant_velocity([0.1, 0, 0])
    with pytest.raises(ValueError, match="substeps"):
        track(f, UNITS, 5, pts, 0, substeps=3)
    with pytest.raises(ValueError, match="outside"):
        track(f, UNITS, 5, pts, 5)
    with pytest.raises(ValueError, match="from_frame"):
        track(f, UNITS, 5, pts, np.zeros(3, int))
    with pytest.raises(ValueError, match=r"\(Q, 3\)"):
        track(f, UNITS, 5, pts[:, :2], 0)


# ---- query builders -----------------------------------------------------------------------------
def _pinhole(rows, cols, z):
    return np.stack([(cols - K[0, 2]) * z / K[0, 0], (rows - K[1, 2]) * z / K[1, 1], z], 1)


def _depth():
    d = np.linspace(0.8, 1.2, 24 * 32, dtype=np.float32).reshape(24, 32)
    d[3, 4] = 0.0
    d[5, 6] = np.nan
    return d


def test_points_from_pixels():
    d = _depth()
    pix = np.array([[10, 20], [3, 4], [0, 0], [23, 31], [5, 6]])
    p, px = points_from_pixels(d, K, pix)
    np.testing.assert_array_equal(px, [[10, 20], [0, 0], [23, 31]])  # invalid depths dropped, order kept
    np.testing.assert_allclose(p, _pinhole(px[:, 0], px[:, 1], d[px[:, 0], px[:, 1]]), rtol=1e-6)
    with pytest.raises(ValueError, match="outside"):
        points_from_pixels(d, K, np.array([[24, 0]]))
    with pytest.raises(ValueError, match="valid depth"):
        points_from_pixels(d, K, np.array([[3, 4], [5, 6]]))


def test_points_from_mask_and_grid():
    d = _depth()
    mask = np.zeros(d.shape, bool)
    mask[2:8, 3:9] = True  # 36 pixels, two without depth
    p, px = points_from_mask(d, K, mask)
    assert len(p) == 34 and mask[px[:, 0], px[:, 1]].all()
    np.testing.assert_allclose(p, _pinhole(px[:, 0], px[:, 1], d[px[:, 0], px[:, 1]]), rtol=1e-6)
    p5, px5 = points_from_mask(d, K, mask, max_points=5, seed=1)
    assert len(p5) == 5 and set(map(tuple, px5)) <= set(map(tuple, px))
    np.testing.assert_array_equal(px5, points_from_mask(d, K, mask, max_points=5, seed=1)[1])  # seeded
    with pytest.raises(ValueError, match="no pixel with a valid depth"):
        points_from_mask(np.zeros_like(d), K, mask)
    g, gp = grid_points(d, K, step=8)
    np.testing.assert_array_equal(np.unique(gp[:, 0]), [4, 12, 20])
    np.testing.assert_array_equal(np.unique(gp[:, 1]), [4, 12, 20, 28])
    assert len(g) == 12
    with pytest.raises(ValueError, match="valid depth"):
        grid_points(np.zeros_like(d), K)


# ---- visibility ---------------------------------------------------------------------------------
def test_visibility_out_of_view_and_occlusion():
    # A wall at z = 1 m with a nearer box (z = 0.5 m) over columns 13..18. One track slides along
    # the wall in +x; frames put it at columns 5, 10, 15 (behind the box), 20, 40 (outside), and
    # then behind the camera; a second track sits on a hole in the depth.
    H, W = 24, 32
    depth = np.ones((H, W), np.float32)
    depth[:, 13:19] = 0.5
    depth[2, 2] = 0.0
    cols = [5, 10, 15, 20, 40]
    T = len(cols) + 1
    tracks = np.zeros((T, 3, 3))
    for i, c in enumerate(cols):
        tracks[i, 0] = _pinhole(np.array([12.0]), np.array([float(c)]), np.array([1.0]))[0]
    tracks[T - 1, 0] = [0.0, 0.0, -1.0]
    tracks[:, 1] = _pinhole(np.array([2.0]), np.array([2.0]), np.array([1.0]))[0]  # on the hole
    tracks[:, 2] = _pinhole(np.array([12.0]), np.array([15.0]), np.array([0.5]))[0]  # on the box face
    tracks[:, 2, 2] += 0.015  # within tol of the box surface
    vis = visibility(tracks, [depth] * T, K, tol=0.02)
    np.testing.assert_array_equal(vis[:, 0], [True, True, False, True, False, False])
    assert not vis[:, 1].any()
    assert vis[:, 2].all()
    assert not visibility(tracks, [depth] * T, K, tol=0.01)[:, 2].any()  # 1.5 cm off: not within 1 cm
    # The same, as a callable, with tracks in a common frame seen through poses.
    poses = np.tile(np.eye(4), (T, 1, 1))
    poses[:, :3, 3] = [0.3, -0.1, 0.2]
    np.testing.assert_array_equal(visibility(tracks + poses[:, None, :3, 3], lambda i: depth, K, poses=poses), vis)


# ---- files --------------------------------------------------------------------------------------
def test_save_tracks_and_ply_frames(tmp_path):
    import open3d as o3d

    rng = np.random.default_rng(0)
    T, Q = 3, 7
    pts = rng.normal(size=(T, Q, 3)).astype(np.float32)
    vis = rng.random((T, Q)) > 0.4
    qf = np.arange(Q) % T
    save_tracks(tmp_path / "tracks.npz", pts, vis, qf, label=np.ones(Q, int))
    z = np.load(tmp_path / "tracks.npz")
    assert set(z.files) == {"points", "visible", "query_frame", "label"}
    np.testing.assert_array_equal(z["points"], pts)
    assert z["visible"].dtype == bool and z["query_frame"].dtype == np.int32
    save_tracks(tmp_path / "t2.npz", pts, vis, qf)
    assert "label" not in np.load(tmp_path / "t2.npz").files
    with pytest.raises(ValueError, match="visible"):
        save_tracks(tmp_path / "bad.npz", pts, vis[:, :3], qf)
    paths = write_ply_frames(tmp_path / "ply", pts, vis)
    assert sorted(os.listdir(tmp_path / "ply")) == [f"tracks_{i:06d}.ply" for i in range(T)]
    for i, p in enumerate(paths):
        pc = o3d.io.read_point_cloud(p)
        np.testing.assert_allclose(np.asarray(pc.points), pts[i], atol=1e-6)
        grey = np.all(np.isclose(np.asarray(pc.colors), 0.5, atol=0.01), 1)
        np.testing.assert_array_equal(grey, ~vis[i])
