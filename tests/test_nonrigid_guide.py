"""The non-rigid guide (taichi_flow/fitting/guides/nonrigid.py): its Jacobian against central differences
(float64); a known rigid motion of a curved patch recovered (oracle: the motion); a lifted,
curled, twisted sheet with depth noise, flying points and holes (tests/deforming_scenes.py,
oracle: the known deformation) guessed at >= 90 % of its points and better than zero flow; the
error dropping with true correspondences at 5 % of the points; the forward-backward weights;
the Guide's shapes; options validation; a failed pair fitted again from the next pair's motion
(oracle: a known translation), a consistent one kept; the soft check's weights (oracle: guesses
whose forward-backward error is known); the orphans step matching a far-moved group rigidly
(oracle: the planted motion)."""

import numpy as np
import pytest

import deforming_scenes as ds
from taichi_flow.fitting.guides import nonrigid as ng
from taichi_flow.fitting.guides.rigid import Guide

SCALE = 35.0  # model units per metre (the tabletop preset)


def _random_graph(rng, n=12, sigma=1.0):
    g = rng.normal(size=(n, 3))
    return ng.Graph(g, ng.rodrigues(rng.normal(size=(n, 3)) * 0.6), rng.normal(size=(n, 3)), sigma, 4)


def test_jacobian_matches_central_differences():
    """linearize's sparse Jacobian equals central differences of residuals along updated's
    increments (float64), data rows and edge rows, at a graph far from the identity."""
    rng = np.random.default_rng(0)
    graph = _random_graph(rng)
    P = rng.normal(size=(60, 3))
    sk = ng.skin(P, graph.g, 4, graph.sigma)
    E = ng.node_edges(graph.g, 4)
    nr = 200
    terms = ng.Terms(
        P,
        sk,
        rng.integers(0, len(P), nr),
        rng.normal(size=(nr, 3)),
        rng.normal(size=nr),
        rng.random(nr),
        np.repeat(E, 3, 0),
        np.tile(np.eye(3), (len(E), 1)),
        rng.random(3 * len(E)),
    )
    r, J = ng.linearize(graph, terms)
    np.testing.assert_allclose(r, ng.residuals(graph, terms))
    J = J.toarray()
    h = 1e-6
    Jn = np.zeros_like(J)
    for i in range(J.shape[1]):
        x = np.zeros(J.shape[1])
        x[i] = h
        rp = ng.residuals(ng.updated(graph, x), terms)
        x[i] = -h
        rm = ng.residuals(ng.updated(graph, x), terms)
        Jn[:, i] = (rp - rm) / (2 * h)
    assert np.abs(J).max() > 0.1
    np.testing.assert_allclose(J, Jn, atol=1e-7 * np.abs(J).max())


def test_warp_of_a_uniform_rigid_graph_is_that_motion():
    """Every node with the same R, t about its own position: W(p) = R (p - g) + g + t blends to
    R p + t' for any skinning (the blend of one motion is that motion)."""
    rng = np.random.default_rng(1)
    graph = _random_graph(rng, n=20, sigma=0.7)
    R = ng.rodrigues([[0.2, -0.4, 0.3]])[0]
    c = np.array([0.3, -0.2, 0.1])
    graph.R[:] = R
    graph.t = (graph.g - c) @ R.T + c - graph.g  # node j moves as x -> R (x - c) + c
    P = rng.normal(size=(300, 3))
    np.testing.assert_allclose(graph.warp(P), (P - c) @ R.T + c, atol=1e-12)


def _bumpy(n, rng):
    """n points (m) on a 50 x 40 cm patch with bumps and a bowl (every rigid motion is fixed)."""
    u = rng.random((n, 2)) * [0.5, 0.4]
    z = 0.05 * np.sin(u[:, 0] * 12) * np.cos(u[:, 1] * 9) + 0.3 * (u[:, 0] - 0.25) ** 2
    return np.stack([u[:, 0], u[:, 1], z], 1)


def test_rigid_motion_recovered():
    """A rotation of 8 degrees plus 8 cm of translation of a curved patch (each frame sampled
    anew, 4,000 points, no noise): both directions' guesses within 6 mm of the motion at 95 %
    of the points (the spacing is 3.5 mm), weight > 0 everywhere."""
    rng = np.random.default_rng(5)
    ang = np.radians(8)
    R = np.array([[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1]])
    t, c = np.array([0.06, -0.03, 0.04]), np.array([0.25, 0.2, 0.0])
    a, b0 = _bumpy(4000, rng), _bumpy(4000, rng)
    b = (b0 - c) @ R.T + c + t
    frames = [a * SCALE, b * SCALE]
    g = ng.nonrigid_guide(frames, ng.options_for(frames, "tabletop", SCALE))
    fwd = (a - c) @ R.T + c + t - a
    bwd = (b - t - c) @ R + c - b  # R^-1 = R^T
    ef = np.linalg.norm(g.forward[0] / SCALE - fwd, axis=1)
    eb = np.linalg.norm(g.backward[1] / SCALE - bwd, axis=1)
    assert np.quantile(ef, 0.95) < 0.006 and np.quantile(eb, 0.95) < 0.006, (
        np.quantile(ef, 0.95),
        np.quantile(eb, 0.95),
    )
    assert ng.coverage(g) == 1.0


@pytest.fixture(scope="module")
def sheet():
    """Two frames of the deforming sheet (mean motion about 8 cm, up to 25 cm), with and without
    true correspondences at 5 % of the points."""
    sc = ds.make("sheet", T=2, n=5000, seed=21, motion=0.08)
    frames = [p * SCALE for p in sc["frames"]]
    o = ng.options_for(frames, "tabletop", SCALE)
    plain = ng.nonrigid_guide(frames, o)
    prior, back = _sheet_prior(sc, frames)
    helped = ng.nonrigid_guide(frames, o, prior=prior)
    return sc, frames, plain, helped, back


def _sheet_prior(sc, frames):
    """The sheet's true correspondences at 5 % of the points of each frame (seeded), as a prior
    Guide (model units), and its true backward flow of frame 1 (metres)."""
    rng = np.random.default_rng(7)
    m = [(rng.random(len(p)) < 0.05).astype(np.float32) for p in frames]
    back = ds.position(sc, sc["rest"][1], 0) - sc["frames"][1]
    prior = Guide(
        [sc["flow"][0] * SCALE, np.zeros_like(frames[1])],
        [np.zeros_like(frames[0]), back * SCALE],
        [m[0], np.zeros(len(frames[1]), np.float32)],
        [np.zeros(len(frames[0]), np.float32), m[1]],
        [],
    )
    return prior, back


def _sheet_epe(sc, g, back):
    ok0, ok1 = ~sc["flying"][0], ~sc["flying"][1]
    ef = np.linalg.norm(g.forward[0] / SCALE - sc["flow"][0], axis=1)[ok0]
    eb = np.linalg.norm(g.backward[1] / SCALE - back, axis=1)[ok1]
    return float(np.concatenate([ef, eb]).mean())


def _zero_epe(sc, back):
    return float(
        np.concatenate(
            [np.linalg.norm(sc["flow"][0], axis=1)[~sc["flying"][0]], np.linalg.norm(back, axis=1)[~sc["flying"][1]]]
        ).mean()
    )


def test_smooth_bend_guessed_at_most_points():
    """Depth only, a limb swinging at the shoulder and bending at the elbow 3 m from the camera
    (17 cm mean motion, the half facing the camera seen, noise, flying points, holes): the
    guesses' mean EPE under 30 % of zero flow's and under 5 cm, and
    >= 90 % of the points guessed (weight > 0)."""
    sc = ds.make("limb", T=2, n=5000, seed=31, motion=0.13)
    frames = [p * SCALE for p in sc["frames"]]
    g = ng.nonrigid_guide(frames, ng.options_for(frames, "tabletop", SCALE))
    back = ds.position(sc, sc["rest"][1], 0) - sc["frames"][1]
    e, zero = _sheet_epe(sc, g, back), _zero_epe(sc, back)
    assert e < 0.3 * zero and e < 0.05, (e, zero)
    assert ng.coverage(g) >= 0.9, ng.coverage(g)


def test_sheet_depth_only_beats_zero(sheet):
    """Depth only, the sheet (tangential sliding is barely fixed by its outline): better than zero
    flow by a third, >= 80 % guessed."""
    sc, _, plain, _, back = sheet
    e, zero = _sheet_epe(sc, plain, back), _zero_epe(sc, back)
    assert e < 0.67 * zero, (e, zero)
    assert ng.coverage(plain) >= 0.8, ng.coverage(plain)


def test_sparse_correspondences_lower_the_error(sheet):
    """True flows at 5 % of the points, held as correspondences: the error at least halves and
    falls under 1.5 cm."""
    sc, _, plain, helped, back = sheet
    e0, e1 = _sheet_epe(sc, plain, back), _sheet_epe(sc, helped, back)
    assert e1 < 0.5 * e0 and e1 < 0.015, (e0, e1)


def test_guide_shapes_and_weights(sheet):
    """Per frame (N_t, 3) guesses and (N_t,) weights in [0, 1]; no forward guess for the last
    frame, no backward one for the first."""
    _, frames, g, _, _ = sheet
    for lst in (g.forward, g.backward):
        assert [f.shape for f in lst] == [p.shape for p in frames]
    for lst in (g.wf, g.wb):
        assert [w.shape for w in lst] == [(len(p),) for p in frames]
        assert all(((w >= 0) & (w <= 1)).all() for w in lst)
    assert not g.wf[-1].any() and not g.forward[-1].any()
    assert not g.wb[0].any() and not g.backward[0].any()
    assert 0 < g.coverage() <= 0.5  # the mean weight over every frame and direction (two frames: at most 1/2)


def test_forward_backward_check():
    """A guess the other direction's warp carries back gets weight 1 (a partner within corr) or
    unmatched_weight (none); one carried elsewhere gets 0."""
    rng = np.random.default_rng(3)
    src = rng.random((500, 3)) * 10
    d = np.array([2.0, 0.0, 0.0])
    fwd = ng.Graph.identity(src[:50], 2.0, 4)
    fwd.t[:] = d
    inverse = ng.Graph.identity(src[:50] + d, 2.0, 4)
    inverse.t[:] = -d
    same = ng.Graph.identity(src[:50] + d, 2.0, 4)
    same.t[:] = d
    from scipy.spatial import cKDTree

    o = ng.NonrigidOptions(spacings=(2.0,), corr=0.1, max_motion=5.0, huber=0.1, fb_tol=0.2, unmatched_weight=0.5)
    moved = fwd.warp(src)
    dst = moved[:250]  # half of the moved points have a partner in the other frame
    w = ng._weights(src, moved, inverse, cKDTree(dst), o)
    assert (w[:250] == 1).all() and (w[250:] == 0.5).all()
    assert (ng._weights(src, moved, same, cKDTree(dst), o) == 0).all()


def test_soft_check_weights_fall_linearly():
    """A long guess (its tolerance fb_rel |G| above fb_tol) that fails the forward-backward check by
    less than fb_soft x its tolerance: weight (fb_soft - e) / (fb_soft - 1) for its error e in
    tolerances, x unmatched_weight without a partner within corr (oracle: the other direction's warp
    is a uniform translation, so e is known per point); a short guess that fails stays at 0, guesses
    that pass keep their weight; fb_soft = 1: unchanged."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(5)
    n = 600
    src = rng.random((n, 3)) * 10
    x = np.array([1.0, 0.0, 0.0])
    o = ng.NonrigidOptions(spacings=(2.0,), corr=0.01, max_motion=5.0, huber=0.1, fb_tol=1.0, fb_rel=0.5)
    o1 = ng.NonrigidOptions(spacings=(2.0,), corr=0.01, max_motion=5.0, huber=0.1, fb_tol=1.0, fb_soft=1.0)
    half = np.arange(n) % 2 == 0  # every other moved point has a partner in the other frame
    # long guesses carried back 1 short of their start: e = (L - 1) / max(1, L / 2)
    L = np.repeat([0.5, 1.8, 2.5, 3.0, 4.0, 6.0], n // 6)
    moved = src + L[:, None] * x
    back = ng.Graph.identity(src[:40] + 3 * x, 2.0, 4)
    back.t[:] = -x  # W_back(moved) = src + (L - 1) x
    e = (L - 1.0) / np.maximum(1.0, 0.5 * L)  # 0.5, 0.8 (pass); 1.2, 1.33, 1.5, 1.67 (fail)
    tree = cKDTree(moved[half])
    hard = ng._weights(src, moved, back, tree, o)
    want_hard = np.where(e <= 1, np.where(half, 1.0, 0.5), 0.0)
    np.testing.assert_allclose(hard, want_hard)
    soft = ng._softened(src, moved, hard, back, tree, o)
    want = np.where(e <= 1, want_hard, (2.0 - e) * np.where(half, 1.0, 0.5))
    np.testing.assert_allclose(soft, want, atol=1e-6)
    assert soft[L == 2.5].max() == pytest.approx(0.8)
    np.testing.assert_array_equal(ng._softened(src, moved, hard, back, tree, o1), hard)
    # a short guess (0.5: tolerance fb_tol) carried back 0.8 past its start: e = 1.3, stays 0
    moved = src + 0.5 * x
    past = ng.Graph.identity(src[:40], 2.0, 4)
    past.t[:] = -1.8 * x  # W_past(moved) = src - 1.3 x
    hard = ng._weights(src, moved, past, cKDTree(moved), o)
    assert (hard == 0).all()
    assert (ng._softened(src, moved, hard, past, cKDTree(moved), o) == 0).all()


def test_soft_check_changes_weights_only_where_the_check_failed(sheet):
    """The whole guide with the soft check (the default) and a hard one (fb_soft = 1): depth only,
    the same guesses, the same weights where the hard check passed, and a weight in [0, 1]
    elsewhere; with a prior (its guesses fill the points that fail), the same weights."""
    from dataclasses import replace

    sc, frames, soft, helped, _ = sheet
    o = ng.options_for(frames, "tabletop", SCALE)
    assert o.fb_soft > 1
    hard = ng.nonrigid_guide(frames, replace(o, fb_soft=1.0))
    prior, _ = _sheet_prior(sc, frames)  # the fixture's prior
    helped_hard = ng.nonrigid_guide(frames, replace(o, fb_soft=1.0), prior=prior)
    for x, y in zip(helped.wf + helped.wb, helped_hard.wf + helped_hard.wb):
        np.testing.assert_array_equal(x, y)
    for a, b in ((soft.forward, hard.forward), (soft.backward, hard.backward)):
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)
    for ws, wh in ((soft.wf, hard.wf), (soft.wb, hard.wb)):
        for x, y in zip(ws, wh):
            np.testing.assert_array_equal(x[y > 0], y[y > 0])
            assert ((x >= 0) & (x <= 1)).all()


@pytest.mark.parametrize(
    "kw, msg",
    [
        (dict(spacings=()), "spacings"),
        (dict(spacings=(2.0, -1.0)), "spacings"),
        (dict(spacings=(np.nan,)), "spacings"),
        (dict(corr=0.0), "corr"),
        (dict(max_motion=np.inf), "max_motion"),
        (dict(huber=-1.0), "huber"),
        (dict(fb_tol=0.0), "fb_tol"),
        (dict(k=0), "k"),
        (dict(k=2.5), "k"),
        (dict(iterations=True), "iterations"),
        (dict(normal_cos=1.5), "normal_cos"),
        (dict(unmatched_weight=-0.1), "unmatched_weight"),
        (dict(revisit=1.5), "revisit"),
        (dict(reg=-1.0), "reg"),
        (dict(max_points=8), "max_points"),
        (dict(fb_soft=0.5), "fb_soft"),
        (dict(fb_soft=True), "fb_soft"),
        (dict(orphan_link=0.0), "orphan_link"),
        (dict(orphan_reach=np.inf), "orphan_reach"),
        (dict(orphan_flat=-1.0), "orphan_flat"),
        (dict(orphan_min=2), "orphan_min"),
        (dict(orphans="yes"), "orphans"),
    ],
)
def test_options_validation(kw, msg):
    o = dict(spacings=(4.0, 2.0), corr=0.3, max_motion=10.0, huber=0.2, fb_tol=1.0)
    o.update(kw)
    with pytest.raises(ValueError, match=msg):
        ng.NonrigidOptions(**o)


def test_options_for_lengths_in_metres():
    """options_for: spacings given in metres become model units (x scale), floored at 3 x the
    points' spacing; the forward-backward tolerance follows the finest spacing; a bad length
    is refused."""
    rng = np.random.default_rng(0)
    frames = [_bumpy(3000, rng) * SCALE for _ in range(2)]
    h = ng.point_spacing(frames)
    o = ng.options_for(frames, "tabletop", SCALE, spacings=(0.2, 0.1, 0.001), max_motion=0.5)
    assert o.spacings[:2] == pytest.approx((0.2 * SCALE, 0.1 * SCALE))
    assert o.spacings[2] == pytest.approx(3 * h)
    assert o.max_motion == pytest.approx(0.5 * SCALE)
    assert o.fb_tol == pytest.approx(ng.FB_NODE * o.spacings[-1])
    with pytest.raises(ValueError, match="spacings"):
        ng.options_for(frames, "tabletop", SCALE, spacings=(0.1, -0.05))
    with pytest.raises(ValueError, match="spacings"):
        ng.options_for(frames, "tabletop", SCALE, spacings=0.1)


def test_too_few_frames_or_points():
    with pytest.raises(ValueError, match="2 frames"):
        ng.nonrigid_guide([np.zeros((10, 3))], ng.NonrigidOptions((1.0,), 0.1, 1.0, 0.1, 0.1))
    with pytest.raises(ValueError, match="frame 1 has 2"):
        ng.nonrigid_guide([np.ones((10, 3)), np.ones((2, 3))], ng.NonrigidOptions((1.0,), 0.1, 1.0, 0.1, 0.1))


def test_static_regions_put_back():
    """The static test (option static_region): a wall slid along itself by the warp (zero motion
    fits the other frame as well) is put back exactly; a block lifted off it keeps its motion."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(4)
    wall = np.concatenate([rng.random((3000, 2)) * 20, np.zeros((3000, 1))], 1)
    block = rng.random((600, 3)) * [3, 3, 1] + [8, 8, 0.5]
    src = np.concatenate([wall, block])
    lift = np.array([0.0, 0.0, 3.0])
    dst = np.concatenate([np.concatenate([rng.random((3000, 2)) * 20, np.zeros((3000, 1))], 1), block + lift])
    moved = np.concatenate([wall + [0.7, 0.0, 0.0], block + lift])  # the wall slid, the block lifted
    o = ng.NonrigidOptions(
        spacings=(2.0,), corr=0.6, max_motion=5.0, huber=0.2, fb_tol=1.0, static_region=5.0, static_margin=0.2
    )
    out = ng._static_regions(src, moved, cKDTree(dst), o)
    cell = lambda p: set(map(tuple, np.floor(p[:, :2] / 5.0).astype(int)))  # the regions (z: all in one layer)
    wall_far = np.array([c not in cell(block) for c in map(tuple, np.floor(wall[:, :2] / 5.0).astype(int))])
    assert wall_far.mean() > 0.7  # the regions the block shares are mixed: not tested
    np.testing.assert_array_equal(out[:3000][wall_far], wall[wall_far])
    np.testing.assert_array_equal(out[3000:], block + lift)


def _translating(rng, T=3, step=(0.06, -0.03, 0.04), n=3000):
    """T frames of the bumpy patch translating by ``step`` (m) per frame, each sampled anew; model
    units, and the true per-frame motion (model units)."""
    d = np.asarray(step) * SCALE
    return [(_bumpy(n, rng) * SCALE) + t * d for t in range(T)], d


def test_revisit_recovers_a_failed_pair_from_the_next_one():
    """A pair whose guesses all failed the check (planted: random guesses, weight 0) fitted again
    from the next pair's (true) motion: its guesses, both directions, within 6 mm of the true
    motion (oracle: the translation) at 95 % of the points, weight > 0 at 95 %; the next pair's
    guesses untouched; the report says both directions took the new fit."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(8)
    frames, d = _translating(rng)
    o = ng.options_for(frames, "tabletop", SCALE)
    junk = lambda p: rng.normal(0.0, 5.0, p.shape)
    fw = [junk(frames[0]), np.tile(d, (len(frames[1]), 1)), np.zeros_like(frames[2])]
    bw = [np.zeros_like(frames[0]), junk(frames[1]), np.tile(-d, (len(frames[2]), 1))]
    wf = [
        np.zeros(len(frames[0]), np.float32),
        np.ones(len(frames[1]), np.float32),
        np.zeros(len(frames[2]), np.float32),
    ]
    wb = [
        np.zeros(len(frames[0]), np.float32),
        np.zeros(len(frames[1]), np.float32),
        np.ones(len(frames[2]), np.float32),
    ]
    keep = fw[1].copy(), bw[2].copy()
    nrm = [ng.normals(p) for p in frames]
    trees = [cKDTree(p) for p in frames]
    checks = {}
    taken = ng._revisit(frames, 0, fw, bw, wf, wb, nrm, trees, o, None, np.random.default_rng(0), checks)
    assert taken == [True, True]
    # the graphs the new weights were checked against (for the soft check) give those weights again
    np.testing.assert_array_equal(ng._weights(frames[0], frames[0] + fw[0], checks[(0, 1)], trees[1], o), wf[0])
    np.testing.assert_array_equal(ng._weights(frames[1], frames[1] + bw[1], checks[(1, -1)], trees[0], o), wb[1])
    ef = np.linalg.norm(fw[0] - d, axis=1) / SCALE
    eb = np.linalg.norm(bw[1] + d, axis=1) / SCALE
    assert np.quantile(ef, 0.95) < 0.006 and np.quantile(eb, 0.95) < 0.006, (
        np.quantile(ef, 0.95),
        np.quantile(eb, 0.95),
    )
    assert (wf[0] > 0).mean() >= 0.95 and (wb[1] > 0).mean() >= 0.95
    np.testing.assert_array_equal(fw[1], keep[0])
    np.testing.assert_array_equal(bw[2], keep[1])


def test_revisit_keeps_a_consistent_pair():
    """Consistent guesses are never replaced by a fit that fails at more points (planted: the true
    motion, weight 1, and a next pair whose motion is wrong); and a sequence whose pairs pass the
    check is not revisited at all: its guesses equal those with revisit off (revisit=1)."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(9)
    frames, d = _translating(rng)
    o = ng.options_for(frames, "tabletop", SCALE)
    fw = [np.tile(d, (len(frames[0]), 1)), np.tile(-4 * d, (len(frames[1]), 1)), np.zeros_like(frames[2])]
    bw = [np.zeros_like(frames[0]), np.tile(-d, (len(frames[1]), 1)), np.zeros_like(frames[2])]
    wf = [
        np.ones(len(frames[0]), np.float32),
        np.ones(len(frames[1]), np.float32),
        np.zeros(len(frames[2]), np.float32),
    ]
    wb = [
        np.zeros(len(frames[0]), np.float32),
        np.ones(len(frames[1]), np.float32),
        np.zeros(len(frames[2]), np.float32),
    ]
    before = [a.copy() for a in (fw[0], bw[1], wf[0], wb[1])]
    nrm = [ng.normals(p) for p in frames]
    trees = [cKDTree(p) for p in frames]
    ng._revisit(frames, 0, fw, bw, wf, wb, nrm, trees, o, None, np.random.default_rng(0))
    for a, b in zip(before, (fw[0], bw[1], wf[0], wb[1])):
        np.testing.assert_array_equal(a, b)
    rep = {}
    g = ng.nonrigid_guide(frames, o, report=rep)
    off = ng.nonrigid_guide(frames, ng.options_for(frames, "tabletop", SCALE, revisit=1.0))
    assert rep["revisits"] == []
    for a, b in zip(g.forward + g.backward, off.forward + off.backward):
        np.testing.assert_array_equal(a, b)


def _dome(rng, centre, radius=1.5, n=220):
    """n points on a half-sphere (a foot-sized blob, model units) around ``centre``."""
    v = rng.normal(size=(n, 3))
    v[:, 2] = np.abs(v[:, 2])
    return centre + radius * v / np.linalg.norm(v, axis=1, keepdims=True)


def _orphan_pair(rng, d, angle=0.17, flat=False):
    """Two frames: a still plane and a dome that moves by a rotation about z (``angle`` rad) and
    the translation ``d`` (3,); the plane's guesses right (zero, weight 1), the dome's wrong and
    failing (zero, weight 0) in both directions. Returns frames, fw, bw, wf, wb, the dome's index
    in each frame and the motion (R, c, d): x -> R (x - c) + c + d."""
    g = np.stack(np.meshgrid(np.arange(0, 12, 0.3), np.arange(-6, 6, 0.3)), -1).reshape(-1, 2)
    plane = np.column_stack([g, np.full(len(g), -3.0)])
    c = np.array([3.0, 0.0, 0.0])
    dome = _dome(rng, c)
    if flat:  # a disc instead of the dome
        dome[:, 2] = c[2]
    ca, sa = np.cos(angle), np.sin(angle)
    R = np.array([[ca, -sa, 0.0], [sa, ca, 0.0], [0.0, 0.0, 1.0]])
    moved = (dome - c) @ R.T + c + d + rng.normal(0.0, 0.01, dome.shape)
    a, b = np.vstack([plane, dome]), np.vstack([plane, moved])
    ia = ib = np.arange(len(plane), len(a))
    fw = [np.zeros_like(a), np.zeros_like(b)]
    bw = [np.zeros_like(a), np.zeros_like(b)]
    wf = [np.ones(len(a), np.float32), np.zeros(len(b), np.float32)]
    wb = [np.zeros(len(a), np.float32), np.ones(len(b), np.float32)]
    wf[0][ia] = 0.0
    wb[1][ib] = 0.0
    return (a, b), fw, bw, wf, wb, ia, ib, (R, c, d)


def test_orphans_matched_rigidly():
    """A dome that moved 12 model units (far beyond the correspondence radius) and whose guesses
    all fail, beside a still plane guessed right: the orphans step gives the dome's points of
    frame 0 its true motion forward and those of frame 1 the inverse backward (oracle: the
    planted rotation and translation; within 0.1 model units at 95 % of the points), at weight
    unmatched_weight; the plane's guesses untouched. Beyond orphan_reach x max_motion nothing is
    matched."""
    rng = np.random.default_rng(21)
    o = ng.NonrigidOptions(spacings=(2.0,), corr=0.5, max_motion=20.0, huber=0.5, fb_tol=1.0)
    (a, b), fw, bw, wf, wb, ia, ib, (R, c, d) = _orphan_pair(rng, np.array([12.0, 2.0, 1.0]))
    plane = np.setdiff1d(np.arange(len(a)), ia)
    found = ng._orphans(a, b, 0, fw, bw, wf, wb, o)
    assert len(found) == 1 and found[0]["points"] == [len(ia), len(ib)], found
    true_f = (a[ia] - c) @ R.T + c + d - a[ia]
    ef = np.linalg.norm(fw[0][ia] - true_f, axis=1)
    true_b = (b[ib] - c - d) @ R + c - b[ib]
    eb = np.linalg.norm(bw[1][ib] - true_b, axis=1)
    assert np.quantile(ef, 0.95) < 0.1 and np.quantile(eb, 0.95) < 0.1, (np.quantile(ef, 0.95), np.quantile(eb, 0.95))
    assert np.all(wf[0][ia] == o.unmatched_weight) and np.all(wb[1][ib] == o.unmatched_weight)
    assert np.all(fw[0][plane] == 0) and np.all(wf[0][plane] == 1) and np.all(wb[1][plane] == 1)

    (a, b), fw, bw, wf, wb, ia, ib, _ = _orphan_pair(rng, np.array([45.0, 0.0, 0.0]))  # > orphan_reach x 20
    before = [x.copy() for x in (fw[0], bw[1], wf[0], wb[1])]
    assert ng._orphans(a, b, 0, fw, bw, wf, wb, o) == []
    for x, y in zip(before, (fw[0], bw[1], wf[0], wb[1])):
        np.testing.assert_array_equal(x, y)


def test_orphans_need_a_group_on_both_sides():
    """Failing guesses at points that a consistent guess of the other frame claims are not
    orphans: frame 1 points whose backward guesses (weight 1) land on frame 0's failing dome leave
    it unmatched, though frame 1's dome still fails; a flat group (a disc) and too small a group
    (under orphan_min points) are never matched."""
    rng = np.random.default_rng(22)
    o = ng.NonrigidOptions(spacings=(2.0,), corr=0.5, max_motion=20.0, huber=0.5, fb_tol=1.0)
    (a, b), fw, bw, wf, wb, ia, ib, _ = _orphan_pair(rng, np.array([12.0, 2.0, 1.0]))
    claim = np.arange(len(ia))  # plane points of frame 1, guessed (consistently) onto frame 0's dome
    bw[1][claim] = a[ia] - b[claim]
    assert np.all(wb[1][claim] == 1) and np.all(wb[1][ib] == 0)
    assert ng._orphans(a, b, 0, fw, bw, wf, wb, o) == []
    (a, b), fw, bw, wf, wb, ia, ib, _ = _orphan_pair(rng, np.array([12.0, 2.0, 1.0]), flat=True)
    assert ng._orphans(a, b, 0, fw, bw, wf, wb, o) == []  # a flat disc: ambiguous in its plane
    (a, b), fw, bw, wf, wb, ia, ib, _ = _orphan_pair(rng, np.array([12.0, 2.0, 1.0]))
    small = ng.NonrigidOptions(
        spacings=(2.0,), corr=0.5, max_motion=20.0, huber=0.5, fb_tol=1.0, orphan_min=len(ia) + 1
    )
    assert ng._orphans(a, b, 0, fw, bw, wf, wb, small) == []
