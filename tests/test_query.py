"""Per-frame flow queries against fields with known flow (exact NumPy oracles)."""

import os

import numpy as np
import pytest

from analytic_fields import asymmetric, constant_velocity, rotation_matrix
from taichi_flow import Sequence
from taichi_flow.analysis.query import flow_at, flow_image, sequence_flow, write_flow
from taichi_flow.units import Units, time_feature

UNITS = Units(scale=35.0, offset=[0.1, -0.2, 0.5])
K = np.array([[50.0, 0, 15.5], [0, 52.0, 11.5], [0, 0, 1]])


def _oracle(field, units, T, frame, p_m, d):
    """One field step in metres: the analytic field in NumPy, converted by hand."""
    x = (np.asarray(p_m, np.float64) - units.offset) * units.scale
    return field.numpy(x, time_feature(frame, T), d) / units.scale


def _pinhole(depth, rows, cols):
    z = depth[rows, cols].astype(np.float64)
    return np.stack([(cols - K[0, 2]) * z / K[0, 0], (rows - K[1, 2]) * z / K[1, 1], z], 1)


@pytest.fixture
def pts():
    return (np.random.default_rng(0).uniform(-0.3, 0.3, (200, 3)) + [0, 0, 1.0]).astype(np.float32)


def test_flow_at_is_one_field_step(ti32, pts):
    f = asymmetric()
    for frame in (0, 2, 3.5, 6):
        got = flow_at(f, UNITS, 7, frame, pts)
        assert got.dtype == np.float32 and got.shape == pts.shape
        np.testing.assert_allclose(got, _oracle(f, UNITS, 7, frame, pts, +1), rtol=1e-5, atol=1e-6)
    assert f.calls == 4  # one evaluation per query: no sub-steps in per-frame flow


def test_backward_is_the_d_minus_1_field_not_negated_forward(ti32, pts):
    f = asymmetric()
    fwd = flow_at(f, UNITS, 5, 2, pts, direction=+1)
    back = flow_at(f, UNITS, 5, 2, pts, direction=-1)
    np.testing.assert_allclose(back, _oracle(f, UNITS, 5, 2, pts, -1), rtol=1e-5, atol=1e-6)
    assert np.abs(back + fwd).max() > 1e-3  # would be ~0 if backward were -forward


def test_poses_report_flow_in_the_frames_own_axes(ti32, pts):
    # A constant common-frame velocity v seen by a rotated camera is R^T v in that camera.
    v_m = np.array([0.01, -0.02, 0.005])
    f = constant_velocity(v_m * UNITS.scale)
    T = 3
    poses = np.tile(np.eye(4), (T, 1, 1))
    R = rotation_matrix([0.2, 1.0, -0.3], 0.7)
    poses[1, :3, :3], poses[1, :3, 3] = R, [0.5, -1.0, 2.0]
    got = flow_at(f, UNITS, T, 1, pts, poses=poses)
    np.testing.assert_allclose(got, np.tile(R.T @ v_m, (len(pts), 1)), atol=1e-6)
    # Position-dependent field: flow is evaluated at the common-frame point R p + t.
    g = asymmetric()
    c = pts.astype(np.float64) @ R.T + poses[1, :3, 3]
    want = _oracle(g, UNITS, T, 1, c, +1) @ R
    np.testing.assert_allclose(flow_at(g, UNITS, T, 1, pts, poses=poses), want, rtol=1e-5, atol=1e-5)


def test_sequence_flow_keys_and_values(ti32):
    rng = np.random.default_rng(1)
    T = 4
    points = [rng.uniform(-1, 1, (n, 3)).astype(np.float32) for n in (30, 31, 29, 40)]
    pixels = [rng.integers(0, 20, (len(p), 2)).astype(np.int32) for p in points]
    seq = Sequence(points=points, times=np.arange(T) / 30.0, pixels=pixels)
    f = asymmetric()
    out = sequence_flow(f, UNITS, seq)
    want = (
        {f"points_{i:06d}" for i in range(T)}
        | {f"pixels_{i:06d}" for i in range(T)}
        | {f"flow_{i:06d}" for i in range(T - 1)}
        | {f"flow_back_{i:06d}" for i in range(1, T)}
    )
    assert set(out) == want
    for i in range(T):
        np.testing.assert_array_equal(out[f"points_{i:06d}"], points[i])
        np.testing.assert_array_equal(out[f"pixels_{i:06d}"], pixels[i])
        if i < T - 1:
            np.testing.assert_allclose(
                out[f"flow_{i:06d}"], _oracle(f, UNITS, T, i, points[i], +1), rtol=1e-5, atol=1e-6
            )
        if i > 0:
            np.testing.assert_allclose(
                out[f"flow_back_{i:06d}"], _oracle(f, UNITS, T, i, points[i], -1), rtol=1e-5, atol=1e-6
            )
    # No pixels in the Sequence -> no pixels keys.
    assert not any(k.startswith("pixels_") for k in sequence_flow(f, UNITS, Sequence(points, np.arange(T))))


def test_sequence_flow_uses_the_sequences_poses(ti32):
    v_m = np.array([0.0, 0.0, 0.01])
    T = 2
    poses = np.tile(np.eye(4), (T, 1, 1))
    R = rotation_matrix([1.0, 0, 0], np.pi / 2)
    poses[0, :3, :3] = R
    pts = [np.zeros((5, 3), np.float32), np.ones((5, 3), np.float32)]
    seq = Sequence(points=pts, times=[0.0, 0.1], poses=poses)
    f = constant_velocity(v_m * UNITS.scale)
    np.testing.assert_allclose(sequence_flow(f, UNITS, seq)["flow_000000"], np.tile(R.T @ v_m, (5, 1)), atol=1e-7)
    np.testing.assert_allclose(
        sequence_flow(f, UNITS, seq, poses=False)["flow_000000"], np.tile(v_m, (5, 1)), atol=1e-7
    )


def _depth_with_holes():
    rng = np.random.default_rng(2)
    depth = rng.uniform(0.5, 1.5, (24, 32)).astype(np.float32)
    depth[0, :] = 0.0  # no return
    depth[5, 7] = np.nan
    depth[6, 8] = np.inf
    depth[10, 3:9] = 3.0  # beyond the range below
    depth[12, 12] = -1.0
    return depth


def test_flow_image_matches_flow_at_and_is_nan_elsewhere(ti32):
    f = asymmetric()
    depth = _depth_with_holes()
    img = flow_image(f, UNITS, 6, 2, depth, K, depth_range=(0.2, 2.0))
    assert img.shape == (24, 32, 3) and img.dtype == np.float32
    valid = np.isfinite(depth) & (depth > 0) & (depth <= 2.0)
    assert np.all(np.isnan(img[~valid])) and np.all(np.isfinite(img[valid]))
    rows, cols = np.nonzero(valid)
    want = _oracle(f, UNITS, 6, 2, _pinhole(depth, rows, cols), +1)
    np.testing.assert_allclose(img[rows, cols], want, rtol=1e-5, atol=1e-6)
    # Without a range the far pixels are valid too.
    assert np.all(np.isfinite(flow_image(f, UNITS, 6, 2, depth, K)[10, 3:9]))


def test_flow_image_uses_capture_backprojection(ti32):
    bp = pytest.importorskip("capture.geometry")
    f = asymmetric()
    depth = _depth_with_holes()
    img = flow_image(f, UNITS, 6, 1, depth, K)
    pts, pix = bp.backproject_depth(depth, K)
    np.testing.assert_allclose(img[pix[:, 0], pix[:, 1]], flow_at(f, UNITS, 6, 1, pts), rtol=1e-6, atol=1e-7)


def test_write_flow_roundtrip_atomic(ti32, tmp_path):
    d = {
        "points_000000": np.ones((3, 3)),
        "pixels_000000": np.zeros((3, 2), np.int64),
        "flow_000000": np.full((3, 3), 0.5),
    }
    path = tmp_path / "run" / "flow.npz"
    write_flow(path, d)
    z = np.load(path)
    assert set(z.files) == set(d)
    assert z["points_000000"].dtype == np.float32 and z["pixels_000000"].dtype == np.int32
    np.testing.assert_array_equal(z["flow_000000"], d["flow_000000"])
    assert os.listdir(path.parent) == ["flow.npz"]  # no temp file left behind


def test_bad_inputs_raise_clear_errors(ti32, pts):
    f = asymmetric()
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        flow_at(f, UNITS, 5, 0, pts[:, :2])
    with pytest.raises(ValueError, match="outside"):
        flow_at(f, UNITS, 5, 5, pts)
    with pytest.raises(ValueError, match="direction"):
        flow_at(f, UNITS, 5, 0, pts, direction=0)
    with pytest.raises(ValueError, match="NaN"):
        flow_at(f, UNITS, 5, 0, np.full((2, 3), np.nan))
    with pytest.raises(ValueError, match="poses"):
        flow_at(f, UNITS, 5, 0, pts, poses=np.eye(4)[None])
    with pytest.raises(ValueError, match="fractional"):
        flow_at(f, UNITS, 5, 0.5, pts, poses=np.tile(np.eye(4), (5, 1, 1)))
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        flow_image(f, UNITS, 5, 0, np.ones(5), K)


def test_sequence_flow_adds_full_resolution_flow_images(ti32):
    depth = _depth_with_holes()
    T = 3
    rows, cols = np.nonzero(np.isfinite(depth) & (depth > 0))
    pts = _pinhole(depth, rows, cols).astype(np.float32)
    seq = Sequence(points=[pts] * T, times=np.arange(T), intrinsics=K, image_size=depth.shape)
    f = asymmetric()
    out = sequence_flow(f, UNITS, seq, depths=lambda i: depth)
    assert sorted(k for k in out if k.startswith("flow_image_")) == ["flow_image_000000", "flow_image_000001"]
    for i in range(T - 1):
        img = out[f"flow_image_{i:06d}"]
        np.testing.assert_allclose(img[rows, cols], out[f"flow_{i:06d}"], rtol=1e-5, atol=1e-7)
    with pytest.raises(ValueError, match="intrinsics"):
        sequence_flow(f, UNITS, Sequence(points=[pts] * T, times=np.arange(T)), depths=[depth] * T)
