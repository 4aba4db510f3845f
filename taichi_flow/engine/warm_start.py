"""A warm start: the field regressed onto the rigid guide's flows before the Chamfer fit.

The fit's optimiser moves a flow by about ``gain * lr`` model units per step (the grid field:
5e-3), so a guided pull alone needs hundreds of steps to carry a 20 cm mover (7 model units at
tabletop scale) to its guess, and the truncated Chamfer of the fine stages meanwhile pulls it
back to whatever lies within its radius. Here the field is first fitted to the guesses
themselves, every frame and both directions in each step:

    min_params  sum_(t, d)  1 / N_t  sum_i m_i |f(P_t,i, t, d) - G_i|^2   (+ the field's own prior)

(m_i: the guess's weight times its keep factor, ``priors.pull_weights``)

(``priors.guide_pull``: the same value and gradient as the objective's guide term, weight 1),
on a seeded subsample of at most ``MAX_TOTAL`` points in all (``MIN_POINTS`` per frame at
least), by Adam with a cosine learning rate from ``lr_boost`` x the fit's lr down to the fit's lr over
``steps`` steps. Points without a guess (weight 0) only feel the field's smoothness. The fit's
own Adam starts afresh afterwards.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from taichi_flow.engine import kernels
from taichi_flow.engine.objective import ObjectiveConfig
from taichi_flow.engine.optim import Adam
from taichi_flow.engine.priors import PriorData
from taichi_flow.units import time_feature

STEPS, LR_BOOST = 150, 20.0
# points the regression uses, over all frames (a seeded subsample of each frame, at least
# MIN_POINTS per frame): the field is smooth at its cells' scale, and the regression costs 2
# evaluations a point a step (30 frames at 6,000 points, all of them: 40 s of a 2-core CPU); a
# LiDAR pair's 10,000 points a frame give the same fit as its 30,000 in a third of the time
# (BENCHMARKS.md, "Where a plain fit's time goes")
MAX_TOTAL, MIN_POINTS = 20000, 1000


def subsample(frames, guide, indices):
    """frames and guide (any dataclass with per-frame lists forward, backward, wf, wb) restricted to
    ``indices[t]`` of each frame t."""
    pick = lambda lst: [np.asarray(a)[i] for a, i in zip(lst, indices)]  # noqa: E731
    keep = {k: pick(getattr(guide, k)) for k in ("kf", "kb") if getattr(guide, k, None) is not None}
    return pick(frames), dataclasses.replace(
        guide, forward=pick(guide.forward), backward=pick(guide.backward), wf=pick(guide.wf), wb=pick(guide.wb), **keep
    )


def points_per_frame(num_frames: int, max_total: int = MAX_TOTAL) -> int:
    """The regression's points per frame: max(MIN_POINTS, max_total / T)."""
    return max(MIN_POINTS, max_total // num_frames)


def regress_on_guide(
    field, frames, guide, *, indices, lr: float, steps: int = STEPS, lr_boost: float = LR_BOOST, frame_positions=None
) -> dict:
    """Fit ``field`` to ``guide`` (a guide of ``frames``: T NumPy arrays (N_t, 3) in model units,
    with per-frame lists forward, backward, wf, wb) in place, on the points ``indices[t]`` of each
    frame (the caller's seeded subsample, ``points_per_frame`` per frame); returns
    {"steps", "cost_first", "cost_last"} (the regression's cost), and "failed" when its cost
    stopped being finite (the field is then left as it was)."""
    clouds, guide = subsample([np.asarray(p) for p in frames], guide, indices)
    T = len(clouds)
    sizes = [len(p) for p in clouds]
    off = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
    pd = PriorData(clouds, ObjectiveConfig(guide_weight=1.0), guide)
    segs, rows, o = [], [], 0
    for t in range(T):
        for d in (+1, -1):
            if 0 <= t + d < T:
                segs.append((int(off[t]), o, sizes[t], time_feature(t, T, frame_positions), float(d)))
                rows.append((o, t, d))
                o += sizes[t]
    allP = kernels.from_numpy(np.concatenate(clouds))
    F = kernels.ndarray((o, 3))
    X = kernels.ndarray((o, 3))
    G = kernels.ndarray((o, 3))
    plan = pd.plan(rows)
    opt = Adam(field.params, field.grads, lr=lr)
    start = field.params.to_numpy()
    costs = []
    for k in range(steps):
        field.reset_tape()
        field.zero_grad()
        G.fill(0.0)
        # the same points every step, each frame in both directions: a static cloud (its cells found
        # once, both directions of a range in one pass), as the objective evaluates its frames
        h = field.forward_segments(allP, F, segs, save=True, warped=X, static=True)
        c = pd.run(plan, F, X, G).get("guide", 0.0)
        field.backward_segments(h, G, None)
        c += field.finish_backward(with_prior=True)
        costs.append(float(c))
        if not math.isfinite(costs[-1]):  # (a learning rate far too large): the fit starts cold
            field.load_params(start)
            field.reset_tape()
            field.zero_grad()
            return {
                "steps": k,
                "cost_first": costs[0],
                "cost_last": costs[-1],
                "failed": f"the regression's cost became {costs[-1]} at step {k}; the fit starts from the initial field",
            }
        a = 0.5 * (1.0 + math.cos(math.pi * k / max(steps - 1, 1)))
        opt.step(lr * (1.0 + (lr_boost - 1.0) * a), rows=field.touched_params())
    field.reset_tape()
    field.zero_grad()
    return {"steps": steps, "cost_first": costs[0] if costs else None, "cost_last": costs[-1] if costs else None}
