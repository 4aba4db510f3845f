"""The rigid guide in a fit: a box moving farther per frame than the widest truncation
radius the motion rule allows (15 cm at tabletop scale) is fitted with the guide and missed
without it; what ``--guide`` resolves to; what the fit records."""

import numpy as np
import pytest

MOVE = np.array([0.20, 0.05, 0.0])  # metres per frame: beyond the tabletop preset's 15 cm widest radius


def _box_surface(n, size, rng):
    """n points on the surface of an axis-aligned cube of edge ``size`` centred at 0."""
    p = rng.uniform(-size / 2, size / 2, size=(n, 3))
    ax = rng.integers(0, 3, n)
    p[np.arange(n), ax] = np.where(rng.random(n) < 0.5, -size / 2, size / 2)
    return p


def _scene(T=3, seed=0):
    """T frames: a 10 cm box moving MOVE per frame over a static 50 x 40 cm slab 20 cm below it,
    sampled at about one density (as a depth camera's pixels sample a tabletop), each frame
    afresh; GT flow of frame t's points (N_t, 3)."""
    from capture.sequence import Sequence

    rng = np.random.default_rng(seed)
    pts, gts = [], []
    for t in range(T):
        box = _box_surface(700, 0.10, rng) + np.array([-0.2, 0.0, 0.8]) + t * MOVE
        slab = np.column_stack(
            [rng.uniform(-0.3, 0.2, 2300), rng.uniform(-0.2, 0.2, 2300), rng.uniform(1.0, 1.005, 2300)]
        )
        pts.append(np.concatenate([box, slab]).astype(np.float32))
        gts.append(np.concatenate([np.tile(MOVE, (700, 1)), np.zeros((2300, 3))]))
    return Sequence(points=pts, times=np.arange(T) / 10.0), gts


def _epe(res, gts):
    from taichi_flow.units import time_feature

    s, u = res.sequence, res.units
    box, slab = [], []
    for i in range(len(s) - 1):
        pred = res.field.evaluate(u.to_model(s.points[i]), time_feature(i, len(s)), +1.0) / u.scale
        e = np.linalg.norm(pred - gts[i], axis=1)
        box.append(e[:700])
        slab.append(e[700:])
    return float(np.concatenate(box).mean()), float(np.concatenate(slab).mean())


def test_the_guide_catches_a_mover_beyond_the_widest_radius(ti32):
    from taichi_flow.fitting.loop import FitConfig, fit

    seq, gts = _scene()
    common = dict(preset="tabletop", field="grid", progress=False, arch="cpu", max_steps=300, radii=[0.15, 0.04])
    off = fit(seq, FitConfig(guide="off", **common))
    on = fit(seq, FitConfig(guide="rigid", **common))
    box_off, slab_off = _epe(off, gts)
    print("box / slab EPE (m), guide off", box_off, slab_off)
    box_on, slab_on = _epe(on, gts)
    print("box / slab EPE (m), guide on", box_on, slab_on)
    # zero flow scores 206 mm on the box; without the guide its next-frame neighbours within reach
    # are its own old surface and the slab. Measured (300 steps): off 86 mm, on 24 mm (the guess
    # itself is within 2 mm; the grid's 8 cm cells smooth the 20 cm step down to the slab)
    assert box_off > 0.07, box_off
    assert box_on < 0.035, (box_on, box_off)
    # the static slab: off 5.5 mm, on 15.5 mm (pull 3; 9.4 mm at pull 1). A thin slab sampled at
    # random breaks into ~50 DBSCAN fragments, a few of which are registered onto each other
    # (docs/objective.md §13: the guide's known weakness); a pixel grid's samples (the
    # renderer's, a depth camera's) do not fragment like this
    assert slab_on < 0.02, (slab_on, slab_off)
    g = on.history["guide"]
    assert g["clusters"] >= 4 and 0.15 < g["coverage"] <= 1.0 and g["moving"] > 0  # the box: 700 of 3000 points
    assert g["warm_start"]["cost_last"] < 0.1 * g["warm_start"]["cost_first"]
    assert [s["radius_m"] for s in on.history["stages"]][0] == 0.15


def test_guide_resolves_by_preset():
    from taichi_flow.fitting.loop import FitConfig, resolve

    seq, _ = _scene(2)
    assert resolve(FitConfig(preset="auto", field="grid"), seq).guide == "rigid"
    named = resolve(FitConfig(preset="tabletop", field="grid"), seq)
    assert named.guide == "off" and named.auto is None
    assert resolve(FitConfig(preset="tabletop", field="grid", guide="rigid"), seq).guide == "rigid"
    with pytest.raises(ValueError, match="guide"):
        FitConfig(guide="icp")
    with pytest.raises(ValueError, match="guide_weight"):
        FitConfig(guide_weight=-1.0)
