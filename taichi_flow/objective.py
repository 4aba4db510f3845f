"""The EulerFlow objective for one window of frames, with its backward pass written by hand.

Exactly EULERFLOW_SPEC §2.4 by default (the authors' code, quirks included, §8): for a window of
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
Time in the k-step rollouts is frozen at the anchor unless ``advance_time`` (textbook Euler).
Windows shorter than 5 (sequences of 2-4 frames) use the terms that fit.

Backward: every term's gradient with respect to its warped cloud is formed during the forward
sweep; then the rollouts are run in reverse (adjoint a_{j-1} = dL_{j-1} + a_j + J_x^T a_j) and the
shared first steps are back-propagated once with the sum of all their adjoints.
"""

from dataclasses import dataclass, asdict

import taichi as ti

from . import kernels
from .grid import PointGrid, truncated_chamfer
from .units import time_feature


@dataclass
class ObjectiveConfig:
    window: int = 5  # frames per optimiser step (the authors: 5)
    rollout: int = 3  # k of the long rollouts (the authors: 3; 1 turns them off)
    tau: float = 2.0  # truncation of the squared NN distance, model units^2
    speed_threshold: float = 6.0  # model units per frame (60 m/s at 10 Hz)
    cycle_weight: float = 1.0  # the weight the authors' code applies (it writes 0.01: §8.1)
    advance_time: bool = False  # textbook Euler in the k-step rollouts (authors: frozen, §8.2)

    def __post_init__(self):
        if self.window < 2:
            raise ValueError(f"window must be >= 2 frames, got {self.window}")
        if self.rollout < 1:
            raise ValueError(f"rollout must be >= 1, got {self.rollout}")
        if not self.tau > 0:
            raise ValueError(f"tau must be positive, got {self.tau}")

    def as_dict(self) -> dict:
        return asdict(self)


# ---- point-wise terms: value and gradient, side by side -----------------------------------

# On the CPU the point-wise terms run serially: they cost a few ns a point, less than the
# ~0.1 ms a parallel loop pays to wake the thread pool (kernels.serial_pointwise).

@ti.kernel
def speed_regularizer(flow: ti.types.ndarray(ndim=2), v: float, grad: ti.types.ndarray(ndim=2)) -> float:
    """S(F) = mean relu(|F| - v) + 0.5 mean relu(|F| - v)^2 over (N, 3) flow; grad += dS/dF."""
    n = flow.shape[0]
    total = 0.0
    ti.loop_config(serialize=ti.static(kernels.serial_pointwise()))
    for i in range(n):
        f = ti.Vector([flow[i, 0], flow[i, 1], flow[i, 2]])
        s = f.norm()
        r = s - v
        if r > 0:
            total += r + 0.5 * r * r
            g = (1.0 + r) / (s * n) * f
            for k in ti.static(range(3)):
                grad[i, k] += g[k]
    return total / ti.max(n, 1)


@ti.kernel
def sigmoid_cycle(returned: ti.types.ndarray(ndim=2), home: ti.types.ndarray(ndim=2), w: float,
                  grad: ti.types.ndarray(ndim=2)) -> float:
    """w * mean sigmoid(|R - P|) over (N, 3) round-trip points R and start points P; grad = d/dR
    (written, not added)."""
    n = returned.shape[0]
    total = 0.0
    ti.loop_config(serialize=ti.static(kernels.serial_pointwise()))
    for i in range(n):
        e = ti.Vector([returned[i, 0] - home[i, 0], returned[i, 1] - home[i, 1], returned[i, 2] - home[i, 2]])
        s = e.norm()
        sig = 1.0 / (1.0 + ti.exp(-s))
        total += sig
        g = ti.Vector([0.0, 0.0, 0.0])
        if s > 0:
            g = w * sig * (1.0 - sig) / (s * n) * e
        for k in ti.static(range(3)):
            grad[i, k] = g[k]
    return w * total / ti.max(n, 1)


def _sync_clock() -> float:
    import time
    ti.sync()
    return time.perf_counter()


class Objective:
    """Window cost and gradient for a field over fixed observed frames.

    frames: list of T ndarrays (N_t, 3) in model units (the observed clouds; target grids are
    built on them once, here). ``window_cost(a)`` returns the cost of the window starting at
    frame a and, when ``backward``, adds its gradient into ``field.grads`` (the caller zeroes
    them and resets the field's tape).
    """

    def __init__(self, field, frames, config: ObjectiveConfig | None = None, buffer_budget_bytes: int = 1 << 30):
        self.field = field
        self.frames = list(frames)
        self.T = len(self.frames)
        if self.T < 2:
            raise ValueError(f"the objective needs at least 2 frames, got {self.T}")
        self.cfg = config or ObjectiveConfig()
        self.W = min(self.cfg.window, self.T)
        self.K = self.cfg.rollout
        self.targets = []
        for p in self.frames:
            g = PointGrid(radius2=self.cfg.tau)
            g.build(p)
            self.targets.append(g)
        self.warped_grid = PointGrid(radius2=self.cfg.tau)
        self._bufs: dict = {}
        self._bytes = 0
        self._budget = buffer_budget_bytes
        self.last_terms: dict = {}
        self.profile: dict | None = None  # set to {} to accumulate seconds per part (synchronising)

    @property
    def num_windows(self) -> int:
        return self.T - self.W + 1

    # scratch (N, 3) buffers keyed by role and size, reused across steps within a budget
    def _buf(self, role, n, zero=True):
        key = (role, n)
        b = self._bufs.get(key)
        if b is None:
            if self._bytes + n * 3 * 8 > self._budget:
                self._bufs.clear()
                self._bytes = 0
            b = kernels.ndarray((n, 3))
            self._bufs[key] = b
            self._bytes += n * 3 * 8
        elif zero:
            b.fill(0)
        return b

    def _tf(self, idx):
        return time_feature(idx, self.T)

    def _pc(self, X, t, grad, accumulate=True, times=1):
        """L_pc(X, P_t); grad += times * dL/dX (grad = times * dL/dX when not ``accumulate``)."""
        args = (X, self.warped_grid, self.frames[t], self.targets[t])
        kw = dict(grad_X=grad, tau=self.cfg.tau, accumulate=accumulate, grad_weight=float(times))
        if self.profile is None:
            return truncated_chamfer(*args, **kw)
        t0 = _sync_clock()
        v = truncated_chamfer(*args, **kw)
        self.profile["chamfer"] = self.profile.get("chamfer", 0.0) + _sync_clock() - t0
        return v

    def window_cost(self, a: int, backward: bool = True) -> float:
        if not 0 <= a <= self.T - self.W:
            raise IndexError(f"window start {a} out of range 0..{self.T - self.W}")
        f, P, cfg, K = self.field, self.frames, self.cfg, self.K
        last = a + self.W - 1
        terms = {"k1": 0.0, "speed": 0.0, "kstep": 0.0, "cycle": 0.0}
        base = {}  # (t, d) -> (handle, X1 = P_t + f, g1 = dC/dF = dC/dX1)
        roll_anchors = ([(t, +1) for t in range(a, last - K + 1)]
                        + [(t, -1) for t in range(a + K, last + 1)]) if K > 1 else []
        # 1, 2: shared first steps, k = 1 terms (with a rollout's first sub-step, the same
        # Chamfer: counted twice) and the speed regulariser
        for d, anchors in ((+1, range(a, last)), (-1, range(a + 1, last + 1))):
            for t in anchors:
                n = P[t].shape[0]
                F = self._buf(("F1", d, t - a), n, zero=False)
                X1 = self._buf(("X1", d, t - a), n, zero=False)
                h = f.forward(P[t], self._tf(t), float(d), F, save=backward, warped=X1, static=True)
                g1 = self._buf(("g1", d, t - a), n, zero=False)  # the Chamfer writes it first
                twice = (t, d) in roll_anchors
                v = self._pc(X1, t + d, g1 if backward else None, accumulate=False, times=2 if twice else 1)
                terms["k1"] += v
                if twice:
                    terms["kstep"] += v
                terms["speed"] += speed_regularizer(F, cfg.speed_threshold, g1)
                base[(t, d)] = (h, X1, g1)
        # 3, 4: k-step rollouts scoring every sub-step (the first is scored above)
        rollouts = []
        if K > 1:
            for t, d in roll_anchors:
                h1, X1, g1 = base[(t, d)]
                n = P[t].shape[0]
                steps = []  # (handle of f(X^{j-1}), X^{j-1}, dC/dX^{j-1} local, X^j, local grad of X^j)
                Xprev, gprev = X1, g1
                for j in range(2, K + 1):
                    tj = t + (j - 1) * d if cfg.advance_time else t
                    F = self._buf(("Fk", d, t - a, j), n, zero=False)
                    Xj = self._buf(("Xk", d, t - a, j), n, zero=False)
                    h = f.forward(Xprev, self._tf(tj), float(d), F, save=backward, warped=Xj)
                    gj = self._buf(("gk", d, t - a, j), n, zero=False)  # written first here
                    terms["kstep"] += self._pc(Xj, t + j * d, gj if backward else None, accumulate=False)
                    steps.append((h, gprev, gj))
                    Xprev, gprev = Xj, gj
                rollouts.append(steps)
        # 5: cycle consistency, forward then reverse
        cycles = []
        if cfg.cycle_weight != 0:
            for t in range(a, last):
                h1, X1, g1 = base[(t, +1)]
                n = P[t].shape[0]
                F = self._buf(("Fc", t - a), n, zero=False)
                R = self._buf(("R", t - a), n, zero=False)
                h = f.forward(X1, self._tf(t + 1), -1.0, F, save=backward, warped=R)
                gR = self._buf(("gR", t - a), n, zero=False)  # sigmoid_cycle writes it
                terms["cycle"] += sigmoid_cycle(R, P[t], cfg.cycle_weight, gR)
                cycles.append((h, gR, g1))
        terms["field_prior"] = f.regularizer() if backward else 0.0
        self.last_terms = terms
        total = sum(terms.values())
        if not backward:
            return total
        # backward: cycles (R = X1 + f(X1)): dX1 += gR + J^T gR
        for h, gR, g1 in cycles:
            f.backward(h, gR, g1, through=True)
        # rollouts in reverse: adjoint of X^j is its buffer once all later steps are folded in;
        # params and J^T a_j go into X^{j-1}'s adjoint, plus a_j itself (X^j = X^{j-1} + ...)
        for steps in rollouts:
            for h, gprev, gj in reversed(steps):
                f.backward(h, gj, gprev, through=True)
        # shared first steps: X1 = P + F with P constant, so dC/dF = dC/dX1
        for (t, d), (h, X1, g1) in base.items():
            f.backward(h, g1, None)
        f.finish_backward()
        return total
