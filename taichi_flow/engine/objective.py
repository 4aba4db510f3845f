"""The EulerFlow objective for one window of frames, with its backward pass written by hand.

Exactly docs/objective.md §2.4 by default (the authors' code, quirks included, §8): for a window of
W = 5 frames a..a+4 the cost is the plain sum of
  1. k = 1 forward   L_pc(P_t + f(P_t, t, +1), P_{t+1}) + S(f(P_t, t, +1)),  t = a..a+3
  2. k = 1 reverse   L_pc(P_t + f(P_t, t, -1), P_{t-1}) + S(f(P_t, t, -1)),  t = a+1..a+4
  3. k = 3 forward   sum_j L_pc(X^j, P_{t+j}), X^j = X^{j-1} + f(X^{j-1}, t, +1), t = a, a+1
  4. k = 3 reverse   the mirror image, t = a+3, a+4
  5. cycle           mean sigmoid(|Q + f(Q, t+1, -1) - P_t|), Q = P_t + f(P_t, t, +1), weight 1.0
The first steps f(P_t, t, ±1) are computed once and shared by terms 1, 3, 5 / 2, 4 (the loss is a
sum, so sharing changes nothing): 20 field evaluations per window instead of the authors' 28.
Likewise the first sub-step of a k-step rollout, L_pc(X^1, P_{t+d}), is term 1's (2's) own
Chamfer: it is searched once, its value counted in both terms and its gradient twice (16
Chamfers per window instead of 20).

Batches: the evaluations that do not depend on each other run together, each batch one field
launch (``Field.forward_segments``) and one Chamfer launch (``ChamferBatch``): the 8 first steps;
then per rollout sub-step j = 2..k its 4 evaluations; the 4 cycle evaluations. On the CPU every
parallel loop pays a thread-pool wake-up (benchmarks/thread_pool.py) that is
as large as a small evaluation, so a window costs about 10 parallel loops instead of about 60.
The clouds of a batch are row ranges of one stage buffer; the observed frames are stacked once
(``allP``).
Time in the k-step rollouts is frozen at the anchor unless ``advance_time`` (textbook Euler).
Windows shorter than 5 (sequences of 2-4 frames) use the terms that fit.
Optional rigidity priors and the rigid guide's pull (docs/objective.md §11, ``priors.py``; weights
0 = off, the default) act on the first steps' flows: their gradient joins the first steps' before the field's backward.

Backward: every term's gradient with respect to its warped cloud is formed during the forward
sweep; then the rollouts are run in reverse (adjoint a_{j-1} = dL_{j-1} + a_j + J_x^T a_j) and the
shared first steps are back-propagated once with the sum of all their adjoints.
"""

import math
from dataclasses import dataclass, asdict

import numpy as np
import taichi as ti

from taichi_flow.engine import kernels, launch
from taichi_flow.engine.chamfer import ChamferBatch, PointStack, cells_per_radius_for
from taichi_flow.engine.priors import PriorData
from taichi_flow.units import time_feature


@dataclass
class ObjectiveConfig:
    window: int = 5  # frames per optimiser step (the authors: 5)
    rollout: int = 3  # k of the long rollouts (the authors: 3; 1 turns them off)
    tau: float = 2.0  # truncation of the squared NN distance, model units^2
    speed_threshold: float = 6.0  # model units per frame (60 m/s at 10 Hz)
    cycle_weight: float = 1.0  # the weight the authors' code applies (it writes 0.01: §8.1)
    advance_time: bool = False  # textbook Euler in the k-step rollouts (authors: frozen, §8.2)
    # rigidity priors on the first-step flows (§11; not the authors'): weight 0 = off
    cluster_weight: float = 0.0  # cluster consistency (Floxels): w * mean |F_i - mean_cluster F|^2
    cluster_eps: float = 0.5  # DBSCAN radius, model units (1.4 cm at scale 35, 0.5 m at scale 1)
    cluster_min_points: int = 5  # DBSCAN core-point neighbourhood size
    rigidity_weight: float = 0.0  # local rigidity (ARAP): w * mean over kNN edges of (|dX| - |dx|)^2
    rigidity_k: int = 8  # neighbours per point of the edge graph
    rigidity_radius: float = 1.0  # edges at least this long (model units) are left out
    # the rigid guide's pull (taichi_flow/fitting/guides/rigid.py; not the authors'): w * mean m |F - G|^2
    guide_weight: float = 0.0
    # the static hold (priors.static_hold; not the authors'): w * mean h |F|^2 over the points whose
    # guess is exactly zero and that have a point of the other frame within static_margin (model units)
    static_weight: float = 0.0
    static_margin: float = 0.2

    def __post_init__(self):
        if self.window < 2:
            raise ValueError(f"window must be >= 2 frames, got {self.window}")
        if self.rollout < 1:
            raise ValueError(f"rollout must be >= 1, got {self.rollout}")
        if not self.tau > 0:
            raise ValueError(f"tau must be positive, got {self.tau}")
        for name in ("cluster_weight", "rigidity_weight", "guide_weight", "static_weight"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        for name in ("cluster_eps", "rigidity_radius", "static_margin"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not v > 0:
                raise ValueError(f"{name} must be a finite number > 0 (model units), got {v!r}")
        for name in ("cluster_min_points", "rigidity_k"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")

    def as_dict(self) -> dict:
        return asdict(self)


# ---- point-wise terms over segments: value and gradient, side by side ----------------------
# Their segment tables: the speed term's (S, 3) i32 rows are SPEED_* (row offset of the segment's
# flow rows, its point count n, its first item in the launch); the cycle term's (S, 4) rows are
# CYCLE_* (row offset in the round-trip points, row offset in the start points, n, first item).
SPEED_ROW, SPEED_N, SPEED_FIRST = 0, 1, 2
CYCLE_RETURNED, CYCLE_HOME, CYCLE_N, CYCLE_FIRST = 0, 1, 2, 3
# On the CPU they run serially: a few ns a point, less than a parallel loop pays to wake the
# thread pool (kernels.serial_pointwise).


@launch.fast
@ti.kernel
def speed_regularizer(
    flow: ti.types.ndarray(ndim=2),
    seg: ti.types.ndarray(ndim=2),
    S: ti.i32,
    N: ti.i32,
    v: float,
    grad: ti.types.ndarray(ndim=2),
) -> ti.f64:
    """sum over segments s (seg (S, 3) i32: SPEED_* columns) of S(F_s) = mean relu(|F| - v)
    + 0.5 mean relu(|F| - v)^2 over the segment's (n, 3) flow rows; grad += dS/dF, same rows."""
    total = ti.f64(0.0)
    ti.loop_config(serialize=ti.static(kernels.serial_pointwise()))
    for q in range(N):
        s, i = kernels.segment_of(q, seg, S, SPEED_FIRST)
        r_ = seg[s, SPEED_ROW] + i
        n = seg[s, SPEED_N]
        f = ti.Vector([flow[r_, 0], flow[r_, 1], flow[r_, 2]])
        sp = f.norm()
        r = sp - v
        if r > 0:
            total += ti.cast(r + 0.5 * r * r, ti.f64) / n
            g = (1.0 + r) / (sp * n) * f
            for k in ti.static(range(3)):
                grad[r_, k] += g[k]
    return total


@launch.fast
@ti.kernel
def sigmoid_cycle(
    returned: ti.types.ndarray(ndim=2),
    home: ti.types.ndarray(ndim=2),
    seg: ti.types.ndarray(ndim=2),
    S: ti.i32,
    N: ti.i32,
    w: float,
    grad: ti.types.ndarray(ndim=2),
) -> ti.f64:
    """sum over segments s (seg (S, 4) i32: CYCLE_* columns) of w * mean sigmoid(|R - P|) over the round-trip points R and start points P; grad =
    d/dR in R's rows (written, not added)."""
    total = ti.f64(0.0)
    ti.loop_config(serialize=ti.static(kernels.serial_pointwise()))
    for q in range(N):
        s, i = kernels.segment_of(q, seg, S, CYCLE_FIRST)
        a = seg[s, CYCLE_RETURNED] + i
        b = seg[s, CYCLE_HOME] + i
        n = seg[s, CYCLE_N]
        e = ti.Vector([returned[a, 0] - home[b, 0], returned[a, 1] - home[b, 1], returned[a, 2] - home[b, 2]])
        sn = e.norm()
        sig = 1.0 / (1.0 + ti.exp(-sn))
        total += ti.cast(w * sig, ti.f64) / n
        g = ti.Vector([0.0, 0.0, 0.0])
        if sn > 0:
            g = w * sig * (1.0 - sig) / (sn * n) * e
        for k in ti.static(range(3)):
            grad[a, k] = g[k]
    return total


def _sync_clock() -> float:
    import time

    ti.sync()
    return time.perf_counter()


def _table(rows, columns) -> "ti.Ndarray":
    """A kernel's segment table from rows of {column index: value} -> (len(rows), len(columns))
    i32 ndarray (one unused row when empty); ``columns`` names the table's columns in order."""
    a = np.zeros((max(len(rows), 1), len(columns)), np.int64)
    for r, row in enumerate(rows):
        for c, v in row.items():
            a[r, c] = v
    return kernels.from_numpy(a.astype(np.int32), dtype=ti.i32)


class Objective:
    """Window cost and gradient for a field over fixed observed frames.

    frames: list of T ndarrays (N_t, 3) in model units (the observed clouds; they are stacked and
    their target grids built once, here). ``window_cost(a)`` returns the cost of the window
    starting at frame a and, when ``backward``, adds its gradient into ``field.grads`` (the
    caller zeroes them and resets the field's tape).
    """

    def __init__(
        self, field, frames, config: ObjectiveConfig | None = None, frame_positions=None, guide=None, stack=None
    ):
        self.field = field
        self.frames = list(frames)
        self.T = len(self.frames)
        # the frames' places on the recording's frame axis (``Units.frame_positions``; None = evenly
        # spaced): a frame skipped as empty is a real time gap in the field's time input
        self.frame_positions = frame_positions
        if frame_positions is not None and len(frame_positions) != self.T:
            raise ValueError(f"frame_positions has {len(frame_positions)} entries for {self.T} frames")
        if self.T < 2:
            raise ValueError(f"the objective needs at least 2 frames, got {self.T}")
        self.cfg = config or ObjectiveConfig()
        self.W = min(self.cfg.window, self.T)
        self.K = self.cfg.rollout
        self.sizes = [int(p.shape[0]) for p in self.frames]
        self.foff = [0]
        for n in self.sizes:
            self.foff.append(self.foff[-1] + n)
        clouds = [p.to_numpy() if isinstance(p, ti.Ndarray) else np.asarray(p) for p in self.frames]
        # stack: the frames' PointStack at radius2 = tau when the caller has built it (a stream)
        self.stack = (
            stack
            if stack is not None
            else PointStack(clouds, radius2=self.cfg.tau, cells_per_radius=cells_per_radius_for(clouds, self.cfg.tau))
        )
        self.allP = self.stack.points  # the frames stacked in their own order
        self.chamfer = ChamferBatch(self.stack)
        self.priors = (
            PriorData(clouds, self.cfg, guide)
            if self.cfg.cluster_weight > 0
            or self.cfg.rigidity_weight > 0
            or self.cfg.guide_weight > 0
            or (self.cfg.static_weight > 0 and guide is not None)
            else None
        )
        self._bufs: dict = {}
        self._plans: dict = {}
        self.last_terms: dict = {}
        self.profile: dict | None = None  # set to {} to accumulate seconds per part (synchronising)

    @property
    def num_windows(self) -> int:
        return self.T - self.W + 1

    def _tf(self, idx):
        return time_feature(idx, self.T, self.frame_positions)

    def _stage(self, name, rows):
        """(F, X, G) (rows, 3) buffers of one batch: flows, warped points, their gradient (one
        set per batch kind, sized to its largest window: at most 8 frames' points each)."""
        rows = max(rows, 1)
        b = self._bufs.get(name)
        if b is None or b[0].shape[0] < rows:
            b = self._bufs[name] = tuple(kernels.ndarray((rows, 3)) for _ in range(3))
        return b

    def _plan(self, a: int) -> dict:
        """The batches of window a: segments, Chamfer pairs and tables (cached per window)."""
        plan = self._plans.get(a)
        if plan is not None:
            return plan
        if len(self._plans) >= 512:
            self._plans.clear()
        cfg, K, n_, fo = self.cfg, self.K, self.sizes, self.foff
        last = a + self.W - 1
        # the first steps by frame, so that both directions at one frame (which read the same
        # field vertices) run one after the other in the batch
        base = [(t, d) for t in range(a, last + 1) for d in (+1, -1) if a <= t + d <= last]
        roll = ([(t, +1) for t in range(a, last - K + 1)] + [(t, -1) for t in range(a + K, last + 1)]) if K > 1 else []
        oA, o = {}, 0
        for t, d in base:
            oA[(t, d)] = o
            o += n_[t]
        plan = {
            "NA": o,
            "A_seg": [(fo[t], oA[(t, d)], n_[t], self._tf(t), float(d)) for t, d in base],
            "A_pairs": self.chamfer.table(
                [
                    (oA[(t, d)], n_[t], t + d, 2.0 if (t, d) in roll else 1.0, 1.0 if (t, d) in roll else 0.0)
                    for t, d in base
                ]
            ),
            "A_speed": _table(
                [{SPEED_ROW: oA[(t, d)], SPEED_N: n_[t], SPEED_FIRST: oA[(t, d)]} for t, d in base],
                (SPEED_ROW, SPEED_N, SPEED_FIRST),
            ),
            "A_S": len(base),
        }
        if self.priors is not None:
            plan["A_priors"] = self.priors.plan([(oA[(t, d)], t, d) for t, d in base])
        oR, o = {}, 0
        for t, d in roll:
            oR[(t, d)] = o
            o += n_[t]
        plan["NR"] = o
        plan["steps"] = []
        for j in range(
            2, K + 1 if roll else 2
        ):  # sub-step j: X^j = X^{j-1} + f(X^{j-1}, t_j, d), scored against P_{t+jd}
            segs = [
                (
                    (oA[(t, d)] if j == 2 else oR[(t, d)]),
                    oR[(t, d)],
                    n_[t],
                    self._tf(t + (j - 1) * d if cfg.advance_time else t),
                    float(d),
                )
                for t, d in roll
            ]
            pairs = self.chamfer.table([(oR[(t, d)], n_[t], t + j * d, 1.0, 0.0) for t, d in roll])
            like = (self.allP, [fo[t] for t, d in roll])  # X^{j-1} started from P_t (a hint)
            plan["steps"].append((segs, pairs, like))
        cyc = list(range(a, last)) if cfg.cycle_weight != 0 else []
        oC, o = {}, 0
        for t in cyc:
            oC[t] = o
            o += n_[t]
        plan["NC"] = o
        plan["C_seg"] = [(oA[(t, +1)], oC[t], n_[t], self._tf(t + 1), -1.0) for t in cyc]
        # hints: X1 = P_t + f lies near its nearest point of P_{t+1} (the k = 1 Chamfer's search)
        plan["C_like"] = [(fo[t + 1], n_[t + 1]) for t in cyc]
        plan["C_tab"] = _table(
            [{CYCLE_RETURNED: oC[t], CYCLE_HOME: fo[t], CYCLE_N: n_[t], CYCLE_FIRST: oC[t]} for t in cyc],
            (CYCLE_RETURNED, CYCLE_HOME, CYCLE_N, CYCLE_FIRST),
        )
        plan["C_S"] = len(cyc)
        self._plans[a] = plan
        return plan

    def _nearest(self, rows):
        """(rows,) i32 buffer of the first steps' nearest target points (ChamferBatch.run)."""
        b = self._bufs.get("nearest")
        if b is None or b.shape[0] < max(rows, 1):
            b = self._bufs["nearest"] = kernels.ndarray((max(rows, 1),), dtype=ti.i32)
        return b

    def _pc(self, X, table, grad, nearest=None):
        """ChamferBatch.run, timed into ``profile`` when profiling."""
        if self.profile is None:
            return self.chamfer.run(X, table, grad, nearest=nearest)
        t0 = _sync_clock()
        v = self.chamfer.run(X, table, grad, nearest=nearest)
        self.profile["chamfer"] = self.profile.get("chamfer", 0.0) + _sync_clock() - t0
        return v

    def window_cost(self, a: int, backward: bool = True) -> float:
        if not 0 <= a <= self.T - self.W:
            raise IndexError(f"window start {a} out of range 0..{self.T - self.W}")
        f, cfg, plan = self.field, self.cfg, self._plan(a)
        terms = {"k1": 0.0, "speed": 0.0, "kstep": 0.0, "cycle": 0.0}
        # 1, 2: the shared first steps, k = 1 terms (with each rollout's first sub-step, the same
        # Chamfer: tagged, counted twice) and the speed regulariser
        FA, XA, GA = self._stage("A", plan["NA"])
        hA = f.forward_segments(self.allP, FA, plan["A_seg"], save=backward, warped=XA, static=True)
        nearest = self._nearest(plan["NA"]) if plan["C_S"] else None
        tot, tagged = self._pc(XA, plan["A_pairs"], GA if backward else None, nearest)
        terms["k1"] += tot
        terms["kstep"] += tagged
        terms["speed"] += float(
            speed_regularizer(FA, plan["A_speed"], plan["A_S"], plan["NA"], cfg.speed_threshold, GA)
        )
        if self.priors is not None:  # rigidity priors (§11) on the first steps' flows
            for k, v in self.priors.run(plan["A_priors"], FA, XA, GA if backward else None).items():
                terms[k] = v
        # 3, 4: k-step rollouts, sub-steps j = 2..k, each scored
        hs, prev = [], (XA, GA)
        for j, (segs, pairs, like) in enumerate(plan["steps"], start=2):
            Fj, Xj, Gj = self._stage(("R", j), plan["NR"])
            hs.append((f.forward_segments(prev[0], Fj, segs, save=backward, warped=Xj, like=like), Gj, prev[1]))
            terms["kstep"] += self._pc(Xj, pairs, Gj if backward else None)[0]
            prev = (Xj, Gj)
        # 5: cycle consistency, forward then reverse
        hC = None
        if plan["C_S"]:
            FC, RC, GC = self._stage("C", plan["NC"])
            hC = f.forward_segments(
                XA, FC, plan["C_seg"], save=backward, warped=RC, like=(self.allP, plan["C_like"], nearest)
            )
            terms["cycle"] += float(
                sigmoid_cycle(RC, self.allP, plan["C_tab"], plan["C_S"], plan["NC"], cfg.cycle_weight, GC)
            )
        terms["field_prior"] = 0.0  # the field's prior comes with the backward's last pass
        self.last_terms = terms
        if not backward:
            return sum(terms.values())
        # backward: cycles (R = X1 + f(X1)): dX1 += gR + J^T gR
        if hC is not None:
            f.backward_segments(hC, GC, GA, through=True)
        # rollouts in reverse: the adjoint of X^j is complete once all later steps are folded in;
        # params and J^T a_j go into X^{j-1}'s adjoint, plus a_j itself (X^j = X^{j-1} + ...)
        for h, Gj, Gprev in reversed(hs):
            f.backward_segments(h, Gj, Gprev, through=True)
        # shared first steps: X1 = P + F with P constant, so dC/dF = dC/dX1
        f.backward_segments(hA, GA, None)
        terms["field_prior"] = f.finish_backward(with_prior=True)
        return sum(terms.values())
