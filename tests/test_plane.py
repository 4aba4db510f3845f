"""Plane removal finds the dominant plane and gives the same points on every run (a killed fit's
--resume compares the input's digest, so the front end must be deterministic)."""

import numpy as np

from capture.preprocess import plane_inlier_mask


def _scene(seed=0, n=30000):
    """A tilted plane (noise 2 mm) with objects 3-40 cm above it; returns points and truth."""
    rng = np.random.default_rng(seed)
    normal = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0])
    u = np.cross(normal, [1.0, 0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    k = int(n * 0.7)
    ab = rng.uniform(-1, 1, (n, 2))
    h = np.where(np.arange(n) < k, rng.normal(0, 0.002, n), rng.uniform(0.03, 0.4, n))
    p = ab[:, :1] * u + ab[:, 1:] * v + h[:, None] * normal + np.array([0.2, 0.1, 1.5])
    return p.astype(np.float32), np.arange(n) < k


def test_finds_the_plane_and_only_it():
    p, truth = _scene()
    m = plane_inlier_mask(p, 0.01, seed=0)
    assert m[truth].mean() > 0.999 and not m[~truth].any()


def test_same_points_same_mask_every_run_and_seed_independent_on_a_clear_plane():
    p, _ = _scene(seed=1, n=60000)  # above PLANE_SAMPLE: the subsets are drawn too
    masks = [plane_inlier_mask(p, 0.01, seed=3) for _ in range(5)]
    assert all(np.array_equal(masks[0], m) for m in masks[1:])
    other = plane_inlier_mask(p, 0.01, seed=4)
    assert (other != masks[0]).mean() < 1e-3


def test_to_sequence_with_plane_removal_is_deterministic(tmp_path):
    import capture
    from capture import synthetic

    rec = capture.open(synthetic.render(str(tmp_path / "rec"), frames=3, width=120, height=90, seed=2))
    a = rec.to_sequence(remove_plane=True, plane_distance=0.01)
    b = rec.to_sequence(remove_plane=True, plane_distance=0.01)
    for pa, pb in zip(a.points, b.points):
        np.testing.assert_array_equal(pa, pb)
