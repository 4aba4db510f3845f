"""Static stays static: the static hold (engine/priors.py ``static_hold``) holds at zero flow the
points that the guide calls still (a confident exact-zero guess) and the Chamfer agrees with (a
point of the other frame within the margin); its gradient against central differences; a fit
of a static background with a fast rigid box keeps the background still and the box on its
known motion; a two-frame fit ends by its plateau rule, not by its epoch limit."""

import numpy as np
import pytest

MOVE = np.array([0.9, 0.2, 0.0])  # metres per frame: a vehicle at 9 m/s, LiDAR scale


def _box(n, size, rng):
    p = rng.uniform(-0.5, 0.5, (n, 3)) * size
    ax = rng.integers(0, 3, n)
    p[np.arange(n), ax] = np.where(rng.random(n) < 0.5, -0.5, 0.5) * size[ax]
    return p


def _scene(seed=0):
    """Two LiDAR-like frames (metres, scale 1): a static background (a ground-level slab and two
    walls, sampled afresh in each frame as a sweep samples them) and a 4 x 2 x 1.5 m box moving
    MOVE; the truth flow of frame 0's points and which of them move."""
    from capture.sequence import Sequence

    rng = np.random.default_rng(seed)
    pts, gt, dyn = [], None, None
    for t in range(2):
        wall1 = np.column_stack(
            [rng.uniform(-10, 10, 1500), np.full(1500, 6.0) + rng.normal(0, 0.02, 1500), rng.uniform(0, 3, 1500)]
        )
        wall2 = np.column_stack(
            [np.full(1000, -9.0) + rng.normal(0, 0.02, 1000), rng.uniform(-6, 6, 1000), rng.uniform(0, 3, 1000)]
        )
        pole = np.column_stack([rng.normal(6, 0.1, 300), rng.normal(-4, 0.1, 300), rng.uniform(0, 4, 300)])
        box = _box(900, np.array([4.0, 2.0, 1.5]), rng) + np.array([-2.0, 0.0, 1.0]) + t * MOVE
        static = np.concatenate([wall1, wall2, pole])
        pts.append(np.concatenate([static, box]).astype(np.float32))
        if t == 0:
            gt = np.concatenate([np.zeros_like(static), np.tile(MOVE, (len(box), 1))])
            dyn = np.r_[np.zeros(len(static), bool), np.ones(len(box), bool)]
    return Sequence(points=pts, times=np.array([0.0, 0.1]), meta={"preset": "lidar"}), gt, dyn


def test_static_hold_picks_confident_still_points_with_a_partner():
    """Held: an exact-zero guess of weight >= 0.5 with a partner within the margin; not held: a
    moving guess, a zero guess of low weight, a zero guess whose place is empty in the other
    frame, any point of the frame without that direction."""
    from taichi_flow.engine.priors import static_hold
    from taichi_flow.fitting.guides.rigid import Guide

    p0 = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [10, 0, 0]], float)
    p1 = p0 + np.array([0.05, 0, 0])
    p1[4] = [20, 0, 0]  # the fifth point's place is empty in frame 1
    G0 = np.zeros((5, 3))
    G0[1] = [0.3, 0, 0]
    g = Guide(
        forward=[G0, np.zeros((5, 3))],
        backward=[np.zeros((5, 3)), np.zeros((5, 3))],
        wf=[np.array([1, 1, 0.3, 1, 1], np.float32), np.zeros(5, np.float32)],
        wb=[np.ones(5, np.float32), np.ones(5, np.float32)],
        clusters=[],
    )
    h = static_hold([p0, p1], g, margin=0.1)
    assert h["forward"][0].tolist() == [True, False, False, True, False]
    assert not h["forward"][1].any() and not h["backward"][0].any()  # no frame 2, no frame -1
    assert h["backward"][1].tolist() == [True, True, True, True, False]
    assert static_hold([p0, p1], g, margin=0.01)["forward"][0].sum() == 0  # 5 cm apart: no partner within 1 cm


def test_static_hold_value_and_gradient(ti64):
    """The hold's value against the NumPy statement w / N_t sum_i h_i |F_i|^2 per first step,
    its gradient against central differences in float64; points not held get no gradient."""
    from taichi_flow.engine import kernels
    from taichi_flow.engine.objective import ObjectiveConfig
    from taichi_flow.engine.priors import PriorData, static_hold
    from taichi_flow.fitting.guides.rigid import Guide

    rng = np.random.default_rng(1)
    P = [rng.uniform(0, 4, (40, 3)), None]
    P[1] = P[0] + rng.normal(0, 0.05, P[0].shape)
    mk = lambda: [np.where(rng.random((40, 1)) < 0.5, 0.0, rng.normal(0, 0.5, (40, 3))) for _ in P]
    guide = Guide(
        forward=mk(),
        backward=mk(),
        wf=[rng.random(40).astype(np.float32) for _ in P],
        wb=[rng.random(40).astype(np.float32) for _ in P],
        clusters=[],
    )
    w = 7.0
    cfg = ObjectiveConfig(static_weight=w, static_margin=0.1)
    pd = PriorData(P, cfg, guide)
    hold = static_hold(P, guide, 0.1)
    assert 3 < hold["forward"][0].sum() < 40 and 3 < hold["backward"][1].sum() < 40
    segs = [(0, 0, 1), (40, 1, -1)]
    masks = [hold["forward"][0], hold["backward"][1]]
    F = rng.normal(0, 0.3, (80, 3))
    G = kernels.ndarray(F.shape)
    vals = pd.run(pd.plan(segs), kernels.from_numpy(F), kernels.from_numpy(F), G)
    assert "guide" not in vals  # guide weight 0: the hold alone
    total = lambda Fa: sum(
        w * float((m * (Fa[o : o + 40] ** 2).sum(1)).sum()) / 40 for (o, _, _), m in zip(segs, masks)
    )
    assert vals["static"] == pytest.approx(total(F), rel=1e-10)
    g = G.to_numpy()
    h = 1e-6
    for r in range(80):
        for k in range(3):
            Fp, Fm = F.copy(), F.copy()
            Fp[r, k] += h
            Fm[r, k] -= h
            assert g[r, k] == pytest.approx((total(Fp) - total(Fm)) / (2 * h), rel=1e-6, abs=1e-9)
    m = np.concatenate(masks)
    assert np.all(g[~m] == 0) and np.all(g[m] != 0)


def test_the_static_decision_zeroes_a_resampled_still_object_and_keeps_a_slow_mover():
    """The rigid guide's static decision (GuideOptions.still): a wall and a pole sampled afresh in
    each frame (ICP slides them along their own surface by a few cm) get exactly zero, a box
    moving 0.15 m (a pedestrian's 1.5 m/s at 10 Hz: beyond the decision's reach, corr = 0.10 m
    here, though its unmoved neighbour distance is only 1.6 x the moved one's) keeps its motion,
    within 3 cm; without the decision the still objects' guesses move."""
    from taichi_flow.fitting.guides.rigid import options_for, rigid_guide

    rng = np.random.default_rng(4)
    step = np.array([0.15, 0.0, 0.0])
    frames, n_box = [], 400
    for t in range(2):
        wall = np.column_stack(
            [rng.uniform(-3, 3, 1500), np.full(1500, 4.0) + rng.normal(0, 0.01, 1500), rng.uniform(0, 2.5, 1500)]
        )
        pole = np.column_stack([rng.normal(3, 0.08, 300), rng.normal(-2, 0.08, 300), rng.uniform(0, 3, 300)])
        box = _box(n_box, np.array([0.6, 0.6, 1.7]), rng) + np.array([-1.0, 0.0, 1.0]) + t * step
        frames.append(np.concatenate([wall, pole, box]))
    G = {}
    for still in (0.0, 1.0):
        o = options_for(frames, "lidar", 1.0, still=still)
        g = rigid_guide(frames, o)
        G[still] = (g.forward[0], g.wf[0])
    F, w = G[1.0]
    st = slice(0, 1800)
    assert (w[st] > 0).mean() > 0.8 and np.all(F[st][w[st] > 0] == 0)
    assert (w[-n_box:] > 0).mean() > 0.8
    assert np.linalg.norm(F[-n_box:][w[-n_box:] > 0] - step, axis=1).mean() < 0.03
    F0, w0 = G[0.0]
    assert np.any(F0[st][w0[st] > 0] != 0)  # without it some still points get a wander


def _fit(seq, **kw):
    from taichi_flow.fitting.loop import FitConfig, fit, resolve

    return fit(seq, resolve(FitConfig(progress=False, arch="cpu", seed=0, **kw), seq))


def _epe(res, gt, dyn):
    from taichi_flow.units import time_feature

    u = res.units
    pred = res.field.evaluate(u.to_model(res.sequence.points[0]), time_feature(0, 2), +1.0) / u.scale
    e = np.linalg.norm(pred - gt, axis=1)
    return float(e[~dyn].mean()), float(e[dyn].mean())


@pytest.mark.slow
def test_a_lidar_fit_holds_the_background_and_follows_the_box(ti32):
    """The plain fit (preset auto -> lidar: rigid guide, static hold) of a background with a box
    moving 0.92 m per frame: background EPE under 2 cm (the LiDAR target; the oracle is
    zero), the box within 10 cm of its known motion (zero flow: 0.92 m)."""
    seq, gt, dyn = _scene()
    res = _fit(seq, max_steps=400)
    assert res.config.preset == "lidar" and res.config.objective.static_weight > 0
    st, dy = _epe(res, gt, dyn)
    print("static / dynamic EPE (m)", st, dy, "steps", res.steps, res.stop_reason)
    assert st < 0.02, st
    assert dy < 0.10, dy
    held = res.history["guide"]["static_held"]
    assert 0.25 < held < 2800 / 3700, held  # a part of the background, none of the box
    # which points: the rigid guide's still points with a partner, the background's, never the box's
    from taichi_flow.engine.priors import static_hold
    from taichi_flow.fitting.guides.rigid import options_for, rigid_guide

    frames = [np.asarray(p, np.float64) for p in seq.points]
    h = static_hold(frames, rigid_guide(frames, options_for(frames, "lidar", 1.0)), res.config.objective.static_margin)
    assert not h["forward"][0][dyn].any() and not h["backward"][1][-900:].any()
    assert h["forward"][0][~dyn].mean() > 0.25


def test_the_epoch_limit_leaves_the_plateau_rule_room():
    """Without --epochs, a plateau fit's limit is at least PLATEAU_BUDGET plateau tests' steps (a
    2-5 frame recording has one window: 1000 epochs were 1000 steps, 10 grid tests, 2.5 MLP
    ones); a long recording keeps 1000 epochs; --epochs and --stop epochs are kept as given."""
    from taichi_flow.fitting.loop import EPOCHS, PLATEAU_BUDGET, FitConfig, epoch_limit

    assert epoch_limit(FitConfig(), 100, 1) == PLATEAU_BUDGET * 100 > EPOCHS
    assert epoch_limit(FitConfig(field="mlp"), 400, 1) == PLATEAU_BUDGET * 400
    assert epoch_limit(FitConfig(), 104, 26) == EPOCHS  # 30 frames: 26 windows, 26,000 steps already
    assert epoch_limit(FitConfig(epochs=2), 100, 1) == 2
    assert epoch_limit(FitConfig(stop="epochs"), 100, 1) == EPOCHS
    with pytest.raises(ValueError, match="epochs"):
        FitConfig(epochs=0)


@pytest.mark.slow
def test_a_two_frame_fit_stops_by_its_plateau_rule(ti32):
    """A two-frame fit (one window: an epoch is one step) ends converged, well before the epoch
    limit in steps, and history.json says so."""
    seq, gt, dyn = _scene(seed=1)
    res = _fit(seq)
    print("steps", res.steps, res.stop_reason, res.history.get("stages"))
    from taichi_flow.fitting.loop import EPOCHS

    assert res.stop_reason == "converged", (res.stop_reason, res.steps)
    assert res.steps < EPOCHS and len(res.history["stages"]) == 2  # both stages, well inside the limit
