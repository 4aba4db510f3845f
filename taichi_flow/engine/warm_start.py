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
least). Points without a guess (weight 0) only feel the field's smoothness. The fit's own Adam
starts afresh afterwards.

Two solvers:

* a field whose flow is linear in its parameters (the grid: trilinear vertex values, a
  quadratic prior) makes this a linear least-squares problem, solved by conjugate gradients:
  each iteration one evaluation of the gradient (the same forward and backward as an Adam
  step) at the search direction d gives H d = g(d) - g(0), the step along d is exact, and the
  cost falls by a * r.r / 2 (known without another evaluation). It stops at ``steps``
  iterations or, after ``min_steps``, when the cost fell over the last ``window`` iterations
  by less than ``tol`` of all it fell since the start (``plateau``): a guide the field can
  represent stops early, one it cannot keeps going;
* any other field (the MLP): Adam with a cosine learning rate from ``lr_boost`` x the fit's lr
  down to the fit's lr over ``steps`` steps.
"""

import dataclasses
import math

import numpy as np
import taichi as ti

from taichi_flow.engine import kernels, launch, runtime
from taichi_flow.engine.objective import ObjectiveConfig
from taichi_flow.engine.optim import Adam
from taichi_flow.engine.priors import PriorData
from taichi_flow.units import time_feature

STEPS, LR_BOOST = 150, 20.0
# the conjugate gradients' plateau: stop when the cost fell over the last WINDOW iterations by
# less than TOL of all it fell since the start, after MIN_STEPS iterations at least (tuned on
# the tabletop and a garment scene: fewer iterations cost the tabletop's fit 100 more steps, a
# looser TOL the garment's; BENCHMARKS.md, "The warm start by conjugate gradients")
TOL, WINDOW, MIN_STEPS = 0.002, 5, 40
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
        guide,
        forward=pick(guide.forward),
        backward=pick(guide.backward),
        wf=pick(guide.wf),
        wb=pick(guide.wb),
        **keep,
    )


def points_per_frame(num_frames: int, max_total: int = MAX_TOTAL) -> int:
    """The regression's points per frame: max(MIN_POINTS, max_total / T)."""
    return max(MIN_POINTS, max_total // num_frames)


def plateau(costs: list, tol: float = TOL, window: int = WINDOW) -> bool:
    """Whether ``costs`` (one a step) fell over the last ``window`` steps by less than ``tol``
    of all it fell since the first (False before ``window`` steps)."""
    if len(costs) <= window:
        return False
    return costs[-1 - window] - costs[-1] < tol * (costs[0] - costs[-1])


def is_linear(field) -> bool:
    """Whether ``field``'s flow is linear in its parameters with a quadratic prior (the grid)."""
    from taichi_flow.engine.fields.grid import GridField

    return isinstance(field, GridField)


def regress_on_guide(
    field,
    frames,
    guide,
    *,
    indices,
    lr: float,
    steps: int = STEPS,
    lr_boost: float = LR_BOOST,
    frame_positions=None,
    tol: float = TOL,
    window: int = WINDOW,
    min_steps: int = MIN_STEPS,
) -> dict:
    """Fit ``field`` to ``guide`` (a guide of ``frames``: T NumPy arrays (N_t, 3) in model units,
    with per-frame lists forward, backward, wf, wb) in place, on the points ``indices[t]`` of each
    frame (the caller's seeded subsample, ``points_per_frame`` per frame); returns
    {"steps", "cost_first", "cost_last", "solver"} (the regression's cost: at the start and at
    the result), and "failed" when its cost stopped being finite (the field is then left as it
    was). A linear field (``is_linear``) is solved by conjugate gradients, at most ``steps``
    iterations and, after ``min_steps``, until the cost's ``plateau(tol, window)`` (tol 0: all
    ``steps``); any other by
    ``steps`` Adam steps (``lr``, ``lr_boost``)."""
    clouds, guide = subsample([np.asarray(p) for p in frames], guide, indices)
    T = len(clouds)
    sizes = [len(p) for p in clouds]
    off = np.concatenate([[0], np.cumsum(sizes)]).astype(int)
    pd = PriorData(clouds, ObjectiveConfig(guide_weight=1.0), guide)
    segs, rows, o = [], [], 0
    for t in range(T):
        for d in (+1, -1):
            if 0 <= t + d < T:
                segs.append(
                    (
                        int(off[t]),
                        o,
                        sizes[t],
                        time_feature(t, T, frame_positions),
                        float(d),
                    )
                )
                rows.append((o, t, d))
                o += sizes[t]
    allP = kernels.from_numpy(np.concatenate(clouds))
    F = kernels.ndarray((o, 3))
    X = kernels.ndarray((o, 3))
    G = kernels.ndarray((o, 3))
    plan = pd.plan(rows)

    def gradient() -> float:
        """The cost at the field's parameters; its gradient in field.grads."""
        field.reset_tape()
        field.zero_grad()
        G.fill(0.0)
        # the same points every step, each frame in both directions: a static cloud (its cells found
        # once, both directions of a range in one pass), as the objective evaluates its frames
        h = field.forward_segments(allP, F, segs, save=True, warped=X, static=True)
        c = pd.run(plan, F, X, G).get("guide", 0.0)
        field.backward_segments(h, G, None)
        return float(c + field.finish_backward(with_prior=True))

    start = field.params.to_numpy()
    if is_linear(field):
        out = _conjugate_gradients(field, gradient, start, steps, tol, window, min_steps)
    else:
        out = _adam(field, gradient, start, lr, steps, lr_boost)
    if "failed" in out:  # (a learning rate far too large): the fit starts cold
        field.load_params(start)
    field.reset_tape()
    field.zero_grad()
    return out


def _failed(costs: list, k: int, solver: str) -> dict:
    return {
        "steps": k,
        "cost_first": costs[0],
        "cost_last": costs[-1],
        "solver": solver,
        "failed": f"the regression's cost became {costs[-1]} at step {k}; the fit starts from the initial field",
    }


def _adam(field, gradient, start, lr: float, steps: int, lr_boost: float) -> dict:
    opt = Adam(field.params, field.grads, lr=lr)
    costs: list = []
    for k in range(steps):
        costs.append(gradient())
        if not math.isfinite(costs[-1]):
            return _failed(costs, k, "adam")
        a = 0.5 * (1.0 + math.cos(math.pi * k / max(steps - 1, 1)))
        opt.step(lr * (1.0 + (lr_boost - 1.0) * a), rows=field.touched_params())
    first, last = (costs[0], costs[-1]) if costs else (None, None)
    return {"steps": steps, "cost_first": first, "cost_last": last, "solver": "adam"}


def _conjugate_gradients(field, gradient, start, steps: int, tol: float, window: int, min_steps: int) -> dict:
    """CG on the quadratic cost c(p) = c(0) + g0.p + p.H.p / 2 (g0: the gradient at zero), from
    ``start``; the field holds the search direction d while its gradient is evaluated there
    (H d = g(d) - g0), the iterate lives in its own array."""
    n = int(field.num_params)
    runs = 0 if runtime.gpu_paths() else max(1, int(runtime.info()["cpu_threads"]))
    part = kernels.ndarray((max(runs, 1),), dtype=ti.f64)
    p, r, d, hd, g0 = (kernels.ndarray((n,)) for _ in range(5))
    c_start = gradient()  # the gradient at start: the residual's first value, r = -g(start)
    costs = [c_start]
    if not math.isfinite(c_start):
        return _failed(costs, 0, "cg")
    _negate_into(field.grads, r, n)
    p.copy_from(field.params)
    if np.any(start):  # a warm field: the gradient at zero too
        field.params.fill(0.0)
        gradient()
    g0.copy_from(field.grads)
    rr = _dot(r, r, part, runs, n, runs == 0)
    _copy(r, d, field.params, n)
    k = 0
    while k < steps and rr > 0 and (k < min_steps or not plateau(costs, tol, window)):
        c = gradient()
        dhd = _curvature(field.grads, g0, d, hd, part, runs, n, runs == 0)  # hd = H d; d.H.d
        if not (math.isfinite(c) and math.isfinite(dhd)) or dhd <= 0:
            if not (math.isfinite(c) and math.isfinite(dhd)):
                costs.append(c if not math.isfinite(c) else dhd)
                return _failed(costs, k, "cg")
            break  # no curvature left along d (rounding): the minimum
        a = rr / dhd
        rr_new = _advance(p, r, d, hd, a, part, runs, n, runs == 0)
        costs.append(costs[-1] - 0.5 * a * rr)
        _turn(r, d, field.params, rr_new / rr, n)
        rr = rr_new
        k += 1
    field.params.copy_from(p)
    return {"steps": k, "cost_first": c_start, "cost_last": costs[-1], "solver": "cg"}


# ---- the conjugate gradients' vector kernels: sums over one run of the vector per CPU thread,
# then the runs' totals in order (the same bits on every run of one thread count), or one parallel
# reduction (the GPU's) ------------------------------------------------------------------------


@ti.func
def _bounds(ch, runs, n):
    per = (n + runs - 1) // runs
    return ch * per, ti.min(ch * per + per, n)


@launch.fast
@ti.kernel
def _dot(
    a: ti.types.ndarray(ndim=1),
    b: ti.types.ndarray(ndim=1),
    part: ti.types.ndarray(ndim=1),
    runs: ti.i32,
    n: ti.i32,
    parallel: ti.template(),
) -> ti.f64:
    tot = ti.f64(0.0)
    if ti.static(parallel):
        for i in range(n):
            tot += ti.cast(a[i], ti.f64) * b[i]
    else:
        for ch, lane in ti.ndrange(runs, kernels.CPU_TASK_ITEMS):
            if lane == 0:
                lo, hi = _bounds(ch, runs, n)
                s = ti.f64(0.0)
                for i in range(lo, hi):
                    s += ti.cast(a[i], ti.f64) * b[i]
                part[ch] = s
        ti.loop_config(serialize=True)
        for ch in range(runs):
            tot += part[ch]
    return tot


@launch.fast
@ti.kernel
def _curvature(
    g: ti.types.ndarray(ndim=1),
    g0: ti.types.ndarray(ndim=1),
    d: ti.types.ndarray(ndim=1),
    hd: ti.types.ndarray(ndim=1),
    part: ti.types.ndarray(ndim=1),
    runs: ti.i32,
    n: ti.i32,
    parallel: ti.template(),
) -> ti.f64:
    """hd = g - g0 (H d); returns d . hd."""
    tot = ti.f64(0.0)
    if ti.static(parallel):
        for i in range(n):
            h = g[i] - g0[i]
            hd[i] = h
            tot += ti.cast(d[i], ti.f64) * h
    else:
        for ch, lane in ti.ndrange(runs, kernels.CPU_TASK_ITEMS):
            if lane == 0:
                lo, hi = _bounds(ch, runs, n)
                s = ti.f64(0.0)
                for i in range(lo, hi):
                    h = g[i] - g0[i]
                    hd[i] = h
                    s += ti.cast(d[i], ti.f64) * h
                part[ch] = s
        ti.loop_config(serialize=True)
        for ch in range(runs):
            tot += part[ch]
    return tot


@launch.fast
@ti.kernel
def _advance(
    p: ti.types.ndarray(ndim=1),
    r: ti.types.ndarray(ndim=1),
    d: ti.types.ndarray(ndim=1),
    hd: ti.types.ndarray(ndim=1),
    a: float,
    part: ti.types.ndarray(ndim=1),
    runs: ti.i32,
    n: ti.i32,
    parallel: ti.template(),
) -> ti.f64:
    """p += a d, r -= a hd; returns r . r."""
    tot = ti.f64(0.0)
    if ti.static(parallel):
        for i in range(n):
            p[i] += a * d[i]
            ri = r[i] - a * hd[i]
            r[i] = ri
            tot += ti.cast(ri, ti.f64) * ri
    else:
        for ch, lane in ti.ndrange(runs, kernels.CPU_TASK_ITEMS):
            if lane == 0:
                lo, hi = _bounds(ch, runs, n)
                s = ti.f64(0.0)
                for i in range(lo, hi):
                    p[i] += a * d[i]
                    ri = r[i] - a * hd[i]
                    r[i] = ri
                    s += ti.cast(ri, ti.f64) * ri
                part[ch] = s
        ti.loop_config(serialize=True)
        for ch in range(runs):
            tot += part[ch]
    return tot


@launch.fast
@ti.kernel
def _turn(
    r: ti.types.ndarray(ndim=1),
    d: ti.types.ndarray(ndim=1),
    q: ti.types.ndarray(ndim=1),
    beta: float,
    n: ti.i32,
):
    """d = r + beta d, copied into q (the field's parameters)."""
    for i in range(n):
        di = r[i] + beta * d[i]
        d[i] = di
        q[i] = di


@launch.fast
@ti.kernel
def _copy(
    a: ti.types.ndarray(ndim=1),
    b: ti.types.ndarray(ndim=1),
    c: ti.types.ndarray(ndim=1),
    n: ti.i32,
):
    for i in range(n):
        b[i] = a[i]
        c[i] = a[i]


@launch.fast
@ti.kernel
def _negate_into(a: ti.types.ndarray(ndim=1), b: ti.types.ndarray(ndim=1), n: ti.i32):
    for i in range(n):
        b[i] = -a[i]
