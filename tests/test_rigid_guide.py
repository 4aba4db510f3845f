"""The rigid guide (taichi_flow/fitting/guides/rigid.py) on NumPy-made point sets with known motion:
separated rigid clusters (a translation farther than the DBSCAN radius, a rotation plus
translation), a static cluster and one that vanishes; the displacement histogram's mode; the
k-distance DBSCAN radius; options_for's validation."""

import numpy as np
import pytest

from taichi_flow.fitting.guides import rigid as rg


def _box_surface(n, dims, rng):
    """n points on the surface of an axis-aligned box of edge lengths dims, centred at 0."""
    dims = np.asarray(dims, float)
    areas = np.array([dims[1] * dims[2], dims[0] * dims[2], dims[0] * dims[1]]).repeat(2)
    face = rng.choice(6, n, p=areas / areas.sum())
    p = (rng.random((n, 3)) - 0.5) * dims
    ax = face // 2
    p[np.arange(n), ax] = np.where(face % 2, 0.5, -0.5) * dims[ax]
    return p


def _rot_z(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


# the clusters of frame 0 (centre, box dims) and their motion to frame 1
STATIC_C, MOVE_C, ROT_C, GONE_C = (np.array(c, float) for c in ([0, 0, 0], [2, 0, 0], [0, 2, 0], [6, 6, 0]))
T_MOVE = np.array([0.6, 0.0, 0.05])  # farther than the DBSCAN radius: a separate cluster in frame 1
R_ROT, T_ROT = _rot_z(12.0), np.array([0.25, 0.15, 0.0])
TOL = 0.01  # metres-like units; the sampling spacing is about 0.03


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(0)
    a = _box_surface(400, (0.5, 0.3, 0.2), rng) + STATIC_C
    b = _box_surface(400, (0.4, 0.25, 0.15), rng) + MOVE_C
    c = _box_surface(400, (0.6, 0.2, 0.3), rng) + ROT_C
    d = _box_surface(300, (0.3, 0.3, 0.3), rng) + GONE_C
    f0 = np.concatenate([a, b, c, d])
    f1 = np.concatenate([a, b + T_MOVE, (c - ROT_C) @ R_ROT.T + ROT_C + T_ROT])
    ids = np.repeat([0, 1, 2, 3], [len(a), len(b), len(c), len(d)])
    gt = np.zeros_like(f0)
    gt[ids == 1] = T_MOVE
    gt[ids == 2] = (c - ROT_C) @ R_ROT.T + ROT_C + T_ROT - c
    return f0, f1, ids, gt


def _options(**kw):
    o = dict(eps=0.12, min_points=5, max_motion=1.0, corr=0.06, snap=0.01)
    o.update(kw)
    return rg.GuideOptions(**o)


@pytest.mark.parametrize(
    "kw",
    [{}, {"max_starts": 0}, {"joint": True}, {"relay": False}, {"plane": True}],
    ids=["default", "histogram-only", "joint", "no-relay", "point-to-plane"],
)
def test_guide_recovers_known_rigid_motion(scene, kw):
    """Forward: the moved and the rotated cluster's guesses match the known motion within TOL
    at every point (with the centroid starts off, the histogram's mode alone finds the
    translation); the static cluster is exactly zero with weight 1; the vanished cluster has
    weight 0. Backward: the inverse motions."""
    f0, f1, ids, gt = scene
    g = rg.rigid_guide([f0, f1], _options(**kw))
    F, w = g.forward[0], g.wf[0]
    for k in (0, 1, 2):
        assert np.all(w[ids == k] == 1)
        assert np.abs(F[ids == k] - gt[ids == k]).max() < TOL, k
    assert np.all(F[ids == 0] == 0.0)  # snapped exactly
    assert np.all(w[ids == 3] == 0) and np.all(F[ids == 3] == 0)
    # the last frame has no forward guess, the first no backward one
    assert np.all(g.wf[1] == 0) and np.all(g.wb[0] == 0)
    B, wb = g.backward[1], g.wb[1]
    n = np.bincount(ids[ids < 3])  # frame 1 holds clusters 0..2 in order
    ids1 = np.repeat([0, 1, 2], n)
    assert np.all(wb == 1)
    assert np.all(B[ids1 == 0] == 0.0)
    assert np.abs(B[ids1 == 1] + T_MOVE).max() < TOL
    assert np.abs(B[ids1 == 2] + gt[ids == 2]).max() < TOL
    assert 0 < g.moving_fraction() < 1 and 0 < g.coverage() < 1


def test_histogram_mode_is_the_translation():
    """The displacement histogram's strongest mode is the translation carrying P onto its copy
    among clutter (within a bin), and the votes respect max_motion."""
    rng = np.random.default_rng(1)
    P = _box_surface(200, (0.4, 0.3, 0.2), rng)
    t = np.array([0.55, -0.3, 0.1])
    clutter = rng.uniform(-1.0, 1.0, (300, 3))
    Q = np.concatenate([P + t, clutter])
    o = _options(hist_points=200, hist_targets=1000, hist_peaks=3)
    starts = rg.histogram_starts(P, Q, o, np.random.default_rng(0))
    assert 1 <= len(starts) <= 3
    assert np.linalg.norm(starts[0] - t) < o.corr
    assert all(np.linalg.norm(s) <= o.max_motion + 1e-9 for s in starts)
    near = rg.histogram_starts(P, Q, _options(max_motion=0.3), np.random.default_rng(0))
    assert all(np.linalg.norm(s) <= 0.3 + 1e-9 for s in near)  # the true 0.64 is out of reach
    assert rg.histogram_starts(P, Q, _options(hist_peaks=0), np.random.default_rng(0)) == []


def test_dbscan_radius_is_the_k_distance_quantile():
    """On a regular 3D grid of spacing h every interior point has 6 neighbours at h: the
    distance to the 4th nearest other point (min_points 5, itself counted) is h; the spacing
    (median nearest-neighbour distance) is h too."""
    h = 0.07
    g = np.stack(np.meshgrid(*[np.arange(12) * h] * 3, indexing="ij"), -1).reshape(-1, 3)
    assert rg.dbscan_radius([g], 5) == pytest.approx(h, rel=1e-9)
    assert rg.spacing([g]) == pytest.approx(h, rel=1e-9)


def test_options_for_lengths_and_validation(scene):
    f0, f1, _, _ = scene
    o = rg.options_for([f0, f1], "tabletop", 35.0)
    assert o.max_motion == pytest.approx(rg.MAX_MOTION_M["tabletop"] * 35.0)
    assert o.eps == pytest.approx(rg.EPS_SPACING * rg.spacing([f0, f1]))
    lidar = rg.options_for([f0, f1], "lidar", 1.0)
    assert lidar.eps == pytest.approx(rg.dbscan_radius([f0, f1], 5))
    assert lidar.min_cluster == rg.MIN_CLUSTER["lidar"]
    # overrides are metres, scaled into model units; others as they are
    o = rg.options_for([f0, f1], "tabletop", 35.0, eps=0.01, corr=0.002, max_starts=2)
    assert o.eps == pytest.approx(0.35) and o.corr == pytest.approx(0.07) and o.max_starts == 2
    for bad in (
        {"corr": -0.1},
        {"eps": 0.0},
        {"snap": float("nan")},
        {"min_points": 2},
        {"margin": 1.5},
        {"hist_bin": -1.0},
        {"hist_peaks": -1},
        {"max_iteration": 0},
    ):
        with pytest.raises(ValueError):
            rg.options_for([f0, f1], "tabletop", 35.0, **bad)
    with pytest.raises(ValueError):
        rg.options_for([np.zeros((3, 3))], "lidar", 1.0)  # too few points for the k-distance
    with pytest.raises(ValueError):
        rg.rigid_guide([f0], _options())


def _sphere(n, r, rng):
    v = rng.normal(size=(n, 3))
    return r * v / np.linalg.norm(v, axis=1, keepdims=True)


def test_rotation_information_of_sphere_cylinder_box():
    """A sphere fixes no rotation, a cylinder none about its axis (z), a box every one (exact
    normals; the relative eigenvalues of the rotation's information)."""
    rng = np.random.default_rng(2)
    s = _sphere(500, 0.3, rng)
    lam, _ = rg.rotation_information(s, s / 0.3)
    assert lam.max() < 1e-9
    a = rng.uniform(0, 2 * np.pi, 500)
    cyl = np.stack([0.1 * np.cos(a), 0.1 * np.sin(a), rng.uniform(-0.5, 0.5, 500)], 1)
    n = np.stack([np.cos(a), np.sin(a), np.zeros(500)], 1)
    lam, V = rg.rotation_information(cyl, n)
    assert lam[0] < 1e-9 and lam[1] > 0.05 and abs(V[2, 0]) > 0.999
    dims = np.array([0.5, 0.3, 0.2])
    box = _box_surface(600, dims, rng)
    nb = np.where(np.abs(np.abs(box) - dims / 2) < 1e-12, np.sign(box), 0.0)
    lam, _ = rg.rotation_information(box, nb)
    assert lam.min() > 0.1


def test_resampled_ball_moves_by_translation():
    """A ball sampled afresh in each frame (no point repeats, spacing about 0.036) and translated:
    its guess is the translation within 0.005 at every point. ICP alone rotates a sphere as the
    sampling makes it (0.016 here with ``degenerate=0``); the guide drops a rotation the shape
    cannot fix."""
    rng = np.random.default_rng(3)
    t = np.array([0.4, -0.2, 0.1])
    f0 = _sphere(600, 0.25, rng)
    f1 = _sphere(600, 0.25, rng) + t
    g = rg.rigid_guide([f0, f1], _options(corr=0.08, eps=0.15))
    assert np.all(g.wf[0] == 1)
    assert np.abs(g.forward[0] - t).max() < 0.005
    assert all(r["start"].endswith("+degenerate") for r in g.clusters)


def test_inconsistent_guess_is_found():
    """Forward-backward consistency: a cluster guessed onto a static object (whose backward guess
    is zero) is inconsistent; one whose destination's backward guess undoes it is not."""
    rng = np.random.default_rng(4)
    src = _box_surface(300, (0.3, 0.3, 0.3), rng)
    t = np.array([0.5, 0.0, 0.0])
    dst = src + t
    o = _options()
    F = np.tile(t, (len(src), 1))
    grp = np.zeros(len(src), np.int64)
    from scipy.spatial import cKDTree

    tree = cKDTree(dst)
    ones = np.ones(len(dst), np.float32)
    assert len(rg._inconsistent(src, F, grp, dst, -F, ones, tree, o)) == 0
    assert list(rg._inconsistent(src, F, grp, dst, np.zeros_like(dst), ones, tree, o)) == [0]
    # no guess where it lands: nothing to check, not dropped
    assert len(rg._inconsistent(src, F, grp, dst, np.zeros_like(dst), 0 * ones, tree, o)) == 0


def _pebble_scene(seed=5):
    """A small ball touching a box in frame 0 (one DBSCAN cluster) and thrown clear of it by
    frame 1 (its own cluster); the box moves a little. Returns frames, ids (0 box, 1 ball) per
    frame and the two motions."""
    rng = np.random.default_rng(seed)
    box = _box_surface(500, (0.5, 0.3, 0.2), rng)
    ball0 = _sphere(80, 0.08, rng) + np.array([0.25 + 0.08 + 0.07, 0.0, 0.0])  # 0.07 off the +x face (< eps)
    t_box, t_ball = np.array([0.02, 0.0, 0.0]), np.array([0.2, 0.25, 0.1])
    f0 = np.concatenate([box, ball0])
    f1 = np.concatenate([box + t_box, _sphere(80, 0.08, rng) + ball0.mean(0) + t_ball])
    ids = np.repeat([0, 1], [len(box), len(ball0)])
    return [f0, f1], ids, t_box, t_ball


def test_ball_merged_with_box_gets_its_own_motion():
    """DBSCAN merges the ball with the box in frame 0. The box's motion leaves the ball's points
    unmatched: split off and registered again, they get the ball's motion (forward), and the
    ball, its own cluster in frame 1, gets the inverse (backward); both survive the
    forward-backward check, with and without the relay. Without the split the ball has the
    box's motion forward and no backward guess (the check drops it)."""
    from taichi_flow.engine.clusters import dbscan_labels

    (f0, f1), ids, t_box, t_ball = _pebble_scene()
    o = _options(max_motion=0.6)
    lab0 = dbscan_labels(f0, o.eps, o.min_points)
    assert len(np.unique(lab0[ids == 1])) == 1 and lab0[ids == 1][0] == np.bincount(lab0[lab0 >= 0]).argmax()
    g = rg.rigid_guide([f0, f1], o)
    F, w = g.forward[0], g.wf[0]
    assert np.all(w == 1)
    assert np.abs(F[ids == 0] - t_box).max() < TOL
    assert np.abs(F[ids == 1] - t_ball).max() < 2 * TOL
    B, wb = g.backward[1], g.wb[1]
    assert np.all(wb == 1)
    assert np.abs(B[ids == 0] + t_box).max() < TOL
    assert np.abs(B[ids == 1] + t_ball).max() < 2 * TOL
    assert not any(r.get("inconsistent") for r in g.clusters)
    g = rg.rigid_guide([f0, f1], _options(max_motion=0.6, relay=False))
    assert np.abs(g.forward[0][ids == 1] - t_ball).max() < 2 * TOL
    assert np.abs(g.backward[1][ids == 1] + t_ball).max() < 2 * TOL
    g = rg.rigid_guide([f0, f1], _options(max_motion=0.6, split=False))
    assert np.abs(g.forward[0][ids == 1] - t_box).max() < TOL and np.all(g.wb[1][ids == 1] == 0)


def test_prior_translation_is_a_start():
    """A cluster moved 0.5 (over 8 corr: ICP from no motion cannot reach it) with the histogram
    and centroid starts off gets no guess; with another registration's guess of its points as a
    prior (0.03 off the truth), ICP from the prior's translation finds the motion."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(7)
    src = _box_surface(400, (0.4, 0.3, 0.2), rng)
    t = np.array([0.5, 0.0, 0.0])
    dst = src + t
    lab = np.zeros(len(src), np.int64)
    o = _options(hist_peaks=0, max_starts=0, cycle=False)
    F, w, _, _ = rg._register_pair(src, dst, lab, lab, cKDTree(dst), o, 0, +1, np.random.default_rng(0))
    assert np.all(w == 0)
    prior = (np.tile(t + np.array([0.02, -0.02, 0.01]), (len(src), 1)), np.ones(len(src), np.float32))
    F, w, _, rep = rg._register_pair(src, dst, lab, lab, cKDTree(dst), o, 0, +1, np.random.default_rng(0), [prior])
    assert np.all(w == 1) and np.abs(F - t).max() < TOL and rep[0]["start"].startswith("prior")
    # a prior held by under half of the points is not used
    half = (prior[0], (np.arange(len(src)) < len(src) // 3).astype(np.float32))
    F, w, _, _ = rg._register_pair(src, dst, lab, lab, cKDTree(dst), o, 0, +1, np.random.default_rng(0), [half])
    assert np.all(w == 0)


def test_carried_inverts_the_other_direction():
    """_carried: the other frame's guesses B (towards src) inverted at the src points they land
    on; src points nothing lands on get no weight."""
    rng = np.random.default_rng(6)
    src = _box_surface(300, (0.3, 0.3, 0.3), rng)
    t = np.array([0.4, 0.1, 0.0])
    dst = np.concatenate([src + t, _box_surface(100, (0.2, 0.2, 0.2), rng) + 5.0])
    B = np.zeros_like(dst)
    B[:300] = -t
    wB = np.zeros(len(dst), np.float32)
    wB[:300] = 1
    far = np.concatenate([src, np.full((5, 3), -9.0)])
    F, W = rg._carried(far, dst, B, wB, _options())
    assert np.all(W[:300] == 1) and np.abs(F[:300] - t).max() < 1e-12
    assert np.all(W[300:] == 0) and np.all(F[300:] == 0)


def _coin_scene(seed=11, T=6):
    """A flat coin (a 0.08 x 0.08 x 0.03 box) sliding 0.15 per frame across the top of a big box
    that moves 0.02 per frame, 0.005 above it: one DBSCAN cluster with the box in frames 0-3, its
    own from frame 4 (past the box's edge). Under the box's motion the coin's points keep partners
    (the box's top face is within ``corr``), so nothing is lost to split off. Returns the frames,
    ids (0 box, 1 coin) per frame and the two motions."""
    rng = np.random.default_rng(seed)
    t_box, v = np.array([0.0, 0.02, 0.0]), np.array([0.15, 0.0, 0.0])
    c0 = np.array([-0.15, 0.0, 0.1 + 0.015 + 0.005])
    frames, ids = [], []
    for t in range(T):
        box = _box_surface(500, (0.5, 0.3, 0.2), rng) + t * t_box
        coin = _box_surface(40, (0.08, 0.08, 0.03), rng) + c0 + t * (v + t_box)
        frames.append(np.concatenate([box, coin]))
        ids.append(np.repeat([0, 1], [len(box), len(coin)]))
    return frames, ids, t_box, v + t_box


def test_relay_splits_a_small_object_merged_with_a_big_one():
    """The coin merged with the box in frames 0-3 gets the box's motion there (0.15 off its own)
    unless the relay carries its motion back from the pairs where it stands apart: its points,
    whose prior disagrees with the box's motion, are split off and registered from the prior
    (``relay_split``). The exact motions are the oracle; the box keeps its own."""
    from taichi_flow.engine.clusters import dbscan_labels

    frames, ids, t_box, t_coin = _coin_scene()
    o = _options(max_motion=0.6)
    for t, f in enumerate(frames):
        lab = dbscan_labels(f, o.eps, o.min_points)
        merged = len(np.unique(lab[ids[t] == 1])) == 1 and lab[ids[t] == 1][0] == lab[ids[t] == 0][0]
        assert merged == (t <= 3)

    def errors(g):
        coin = [np.linalg.norm(g.forward[t][ids[t] == 1] - t_coin, axis=1).mean() for t in range(3)]
        box = [np.linalg.norm(g.forward[t][ids[t] == 0] - t_box, axis=1) for t in range(len(frames) - 1)]
        return np.array(coin), box

    coin, box = errors(rg.rigid_guide(frames, _options(max_motion=0.6, relay_split=0.0)))
    assert np.all(coin > 0.12)  # the box's motion: 0.15 off
    coin, box = errors(rg.rigid_guide(frames, o))
    assert np.all(coin < 0.1) and coin.mean() < 0.075
    for e in box:
        assert e.mean() < 0.01 and (e > 0.03).mean() < 0.02


def test_disagreeing_and_trusted():
    """_disagreeing: the points whose prior is farther than _reach (corr, or half the prior's
    length) from their guess. _trusted: a registration's guesses kept where its report is a
    cluster scored at least relay_trust, or a confirmed or relayed part."""
    o = _options()
    idx = np.arange(4)
    disp = np.zeros((4, 3))
    F = np.array([[0.05, 0, 0], [0.1, 0, 0], [1.0, 0, 0], [1.0, 0, 0]])
    W = np.array([1, 1, 1, 0], np.float32)
    assert list(rg._disagreeing(idx, disp, [(F, W)], o)) == [1, 2]
    assert list(rg._disagreeing(idx, disp + [0.6, 0, 0], [(F, W)], o)) == [0, 1]  # 0.4 <= 0.5 of 1.0
    reps = [
        {"split": 0, "fitness": 0.9},
        {"split": 0, "fitness": 0.6},
        {"split": 1, "fitness": 1.0},
        {"split": 1, "fitness": 0.6, "confirmed": True},
        {"split": 1, "fitness": 0.6, "relayed": True},
    ]
    group = np.array([0, 1, 2, 3, 4, -1])
    w = np.ones(6, np.float32)
    assert list(rg._trusted(w, group, reps, o)) == [1, 0, 0, 1, 1, 0]
