"""The rigid guide on LiDAR-like sampling (taichi_flow/fitting/guides/rigid.py with the lidar
preset's options): a car-sized box 25-30 m from the sensor, sampled as sparsely as a LiDAR
samples it there and afresh in each sweep, moved by a known 1.2 m translation and a 2 degree yaw,
beside dense static structure near the sensor. The oracles are the known motion and zero; the
density-following DBSCAN (engine/clusters.density_dbscan_labels) against plain DBSCAN on point
sets whose clusters are known by construction."""

import numpy as np
import pytest

from taichi_flow.engine import clusters
from taichi_flow.fitting.guides import rigid as rg

CAR = np.array([4.5, 1.9, 1.5])


def _yaw(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def _car(centre, heading_deg, rng, density=20000.0):
    """Points on the faces of a car-sized box that face a sensor at the origin (and its top),
    density / range^2 points per m^2, 2 cm range noise."""
    R = _yaw(heading_deg)
    pts = []
    for ax in range(3):
        for sgn in (-1.0, 1.0):
            n_local = np.zeros(3)
            n_local[ax] = sgn
            fc = centre + R @ (n_local * CAR / 2)
            if (R @ n_local) @ fc >= 0 and ax != 2:
                continue
            o = [k for k in range(3) if k != ax]
            m = max(int(density * CAR[o[0]] * CAR[o[1]] / np.linalg.norm(fc) ** 2), 8)
            loc = np.zeros((m, 3))
            loc[:, ax] = sgn * CAR[ax] / 2
            loc[:, o] = rng.uniform(-0.5, 0.5, (m, 2)) * CAR[o]
            pts.append(centre + loc @ R.T)
    p = np.concatenate(pts)
    return p + p / np.linalg.norm(p, axis=1, keepdims=True) * rng.normal(0, 0.02, (len(p), 1))


def _wall(rng, n=6000):
    """A dense static wall 8 m from the sensor (10 m x 3 m), sampled afresh."""
    return np.stack([np.full(n, 8.0), rng.uniform(-5, 5, n), rng.uniform(0, 3, n)], 1) + rng.normal(0, 0.01, (n, 3))


# (centre, heading) of the cars in sweep 0, their translation and yaw to sweep 1
CARS = [
    (np.array([-22.0, -16.0, 0.75]), 60.0, np.array([0.6, 1.04, 0.0]), 2.0),  # 27 m away, 1.2 m/frame
    (np.array([-4.0, 25.0, 0.75]), 170.0, np.array([-1.18, 0.2, 0.0]), -2.0),  # 25 m away
]


@pytest.fixture(scope="module")
def sweeps():
    rng = np.random.default_rng(3)
    f0, f1, gt, gb = [_wall(rng)], [_wall(rng)], [np.zeros((6000, 3))], [np.zeros((6000, 3))]
    for c, h, t, dyaw in CARS:
        a = _car(c, h, rng)
        b = _car(c + t, h + dyaw, rng)
        f0.append(a)
        f1.append(b)
        gt.append((a - c) @ _yaw(dyaw).T + c + t - a)
        gb.append((b - c - t) @ _yaw(dyaw) + c - b)  # R^T (q - c - t) + c - q
    ids = np.repeat(np.arange(len(f0)), [len(p) for p in f0])
    ids1 = np.repeat(np.arange(len(f1)), [len(p) for p in f1])
    return np.concatenate(f0), np.concatenate(f1), ids, np.concatenate(gt), ids1, np.concatenate(gb)


def test_lidar_options_follow_the_local_spacing(sweeps):
    f0, f1 = sweeps[:2]
    o = rg.options_for([f0, f1], "lidar", 1.0)
    assert o.eps_grow == rg.EPS_GROW["lidar"] > 0 and o.local_corr == rg.LOCAL_CORR["lidar"] > 0
    t = rg.options_for([f0, f1], "tabletop", 35.0)
    assert t.eps_grow == 0 and t.local_corr == 0
    with pytest.raises(ValueError):
        rg.options_for([f0, f1], "lidar", 1.0, eps_grow=-1.0)


def test_local_corr_is_the_clusters_own_spacing():
    """A square grid of spacing h: every point's nearest neighbour is at h, so a cluster's corr
    is local_corr x h where that exceeds the frame's corr, and the frame's corr otherwise."""
    h = 0.15
    g = np.stack(np.meshgrid(np.arange(10) * h, np.arange(10) * h, [0.0], indexing="ij"), -1).reshape(-1, 3)
    o = rg.GuideOptions(eps=0.2, min_points=5, max_motion=4.0, corr=0.08, snap=0.02, local_corr=2.0)
    assert rg._local(g, o).corr == pytest.approx(2.0 * h)
    assert rg._local(g * 0.1, o) is o  # denser than the frame's corr allows for: unchanged
    assert rg._local(g, rg.GuideOptions(eps=0.2, min_points=5, max_motion=4.0, corr=0.08, snap=0.02)).corr == 0.08


def test_guide_recovers_fast_sparse_cars(sweeps):
    """Each car's guessed flow is its known rigid motion (1.2 m and 2 degrees) to within 5 cm
    at nearly every point; the wall's is zero."""
    f0, f1, ids, gt, ids1, gb = sweeps
    g = rg.rigid_guide([f0, f1], rg.options_for([f0, f1], "lidar", 1.0))
    F, W = g.forward[0], g.wf[0]
    for k in range(1, len(CARS) + 1):
        m = ids == k
        assert W[m].mean() >= 0.95
        err = np.linalg.norm(F[m] - gt[m], axis=1)
        assert np.median(err) < 0.05 and (err < 0.1).mean() >= 0.9
    assert np.abs(F[ids == 0]).max() == 0.0
    # and the backward guesses of sweep 1 (sampled afresh) are the inverse motion
    B, WB = g.backward[1], g.wb[1]
    for k in range(1, len(CARS) + 1):
        m = ids1 == k
        assert WB[m].mean() >= 0.95
        assert np.median(np.linalg.norm(B[m] - gb[m], axis=1)) < 0.05
    assert np.abs(B[ids1 == 0]).max() == 0.0


def test_without_them_the_far_cars_are_lost(sweeps):
    """The same pair with a fixed DBSCAN radius and corr (the tabletop behaviour): the cars fall
    into fragments or match under min_fitness, and most of their points get no correct guess."""
    f0, f1, ids, gt = sweeps[:4]
    g = rg.rigid_guide([f0, f1], rg.options_for([f0, f1], "lidar", 1.0, eps_grow=0.0, local_corr=0.0))
    F, W = g.forward[0], g.wf[0]
    m = ids > 0
    ok = (W[m] > 0) & (np.linalg.norm(F[m] - gt[m], axis=1) < 0.1)
    assert ok.mean() < 0.5


def _blob_grid(centre, n, h):
    """An n x n x 2 grid of spacing h about centre."""
    g = np.stack(np.meshgrid(np.arange(n) * h, np.arange(n) * h, np.arange(2) * h, indexing="ij"), -1)
    return g.reshape(-1, 3) - g.reshape(-1, 3).mean(0) + centre


def test_density_dbscan_merges_only_sparse_fragments():
    """A dense grid (spacing 0.05) and two sparse ones (spacing 0.3, 4 m apart) with eps 0.2:
    plain DBSCAN keeps the dense grid and calls every sparse point noise (its 4th neighbour is
    farther than eps); the density-following radius makes each sparse grid one cluster, apart
    from each other and from the dense one, and leaves the dense grid's cluster as it was."""
    dense = _blob_grid([0, 0, 0], 12, 0.05)
    s1 = _blob_grid([5, 0, 0], 8, 0.3)
    s2 = _blob_grid([5, 4.5, 0], 8, 0.3)
    p = np.concatenate([dense, s1, s2])
    ids = np.repeat([0, 1, 2], [len(dense), len(s1), len(s2)])
    plain = clusters.dbscan_labels(p, 0.2, 5)
    assert len(np.unique(plain[ids == 0])) == 1 and plain[ids == 0][0] >= 0
    assert (plain[ids > 0] < 0).all()
    lab = clusters.density_dbscan_labels(p, 0.2, 5, grow=2.0)
    for k in range(3):
        assert len(np.unique(lab[ids == k])) == 1 and lab[ids == k][0] >= 0
    assert len(np.unique(lab)) == 3
    assert lab.dtype == np.int32
    # no growth: exactly plain DBSCAN
    np.testing.assert_array_equal(clusters.density_dbscan_labels(p, 0.2, 5, grow=0.0), plain)
    # a uniformly dense set grows nowhere past eps: exactly plain DBSCAN
    np.testing.assert_array_equal(
        clusters.density_dbscan_labels(dense, 0.2, 5, grow=2.0), clusters.dbscan_labels(dense, 0.2, 5)
    )
    assert clusters.density_dbscan_labels(np.zeros((0, 3)), 0.2, 5, 2.0).shape == (0,)
