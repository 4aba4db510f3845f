"""Adam over a field's flat parameter vector (PyTorch's defaults and update formula), and
learning-rate schedules."""

import math

import numpy as np
import taichi as ti

from taichi_flow.engine import kernels, launch, runtime


_LANES = 8  # parameters per iteration of the Adam kernel


@ti.func
def _adam_lane(pi, gi, mi, vi, lr, b1, b2, eps, bc1, bc2_sqrt, wd):
    # torch.optim.Adam (non-amsgrad): p -= lr/bc1 * m / (sqrt(v)/sqrt(bc2) + eps)
    gi += wd * pi
    mi = b1 * mi + (1.0 - b1) * gi
    vi = b2 * vi + (1.0 - b2) * gi * gi
    return pi - (lr / bc1) * mi / (ti.sqrt(vi) / bc2_sqrt + eps), mi, vi


@launch.fast
@ti.kernel
def _adam_step(
    p: ti.types.ndarray(ndim=1),
    g: ti.types.ndarray(ndim=1),
    m: ti.types.ndarray(ndim=1),
    v: ti.types.ndarray(ndim=1),
    keep: ti.types.ndarray(ndim=1),
    lr: float,
    b1: float,
    b2: float,
    eps: float,
    bc1: float,
    bc2_sqrt: float,
    wd: float,
    lo: ti.i32,
    hi: ti.i32,
    with_keep: ti.template(),
    zero: ti.template(),
):
    """One Adam update of p[lo:hi]; with ``with_keep`` keep = p before it, with ``zero`` g = 0 after it.
    _LANES parameters per iteration, every load before every store (interleaved stores and
    loads are slow in a parallel CPU loop), the keep and zero writes fused in: one pass instead
    of three (benchmarks/store_order.py; BENCHMARKS.md, "Step cost: the parts")."""
    nb = (hi - lo) // _LANES
    for b in range(nb):
        o = lo + b * _LANES
        P = ti.Vector([p[o + c] for c in ti.static(range(_LANES))])
        G = ti.Vector([g[o + c] for c in ti.static(range(_LANES))])
        M = ti.Vector([m[o + c] for c in ti.static(range(_LANES))])
        V = ti.Vector([v[o + c] for c in ti.static(range(_LANES))])
        Pn, Mn, Vn = _adam_lane(P, G, M, V, lr, b1, b2, eps, bc1, bc2_sqrt, wd)
        for c in ti.static(range(_LANES)):
            m[o + c] = Mn[c]
        for c in ti.static(range(_LANES)):
            v[o + c] = Vn[c]
        if ti.static(with_keep):
            for c in ti.static(range(_LANES)):
                keep[o + c] = P[c]
        if ti.static(zero):
            for c in ti.static(range(_LANES)):
                g[o + c] = 0.0
        for c in ti.static(range(_LANES)):
            p[o + c] = Pn[c]
    for i in range(lo + nb * _LANES, hi):  # the last few
        pi = p[i]
        pn, mn, vn = _adam_lane(pi, g[i], m[i], v[i], lr, b1, b2, eps, bc1, bc2_sqrt, wd)
        m[i] = mn
        v[i] = vn
        if ti.static(with_keep):
            keep[i] = pi
        if ti.static(zero):
            g[i] = 0.0
        p[i] = pn


@launch.fast
@ti.kernel
def _finite_sq_norm(g: ti.types.ndarray(ndim=1), lo: ti.i32, hi: ti.i32) -> float:
    s = 0.0
    for i in range(lo, hi):
        s += g[i] * g[i]
    return s


@launch.fast
@ti.kernel
def _sq_norm_runs(
    g: ti.types.ndarray(ndim=1), part: ti.types.ndarray(ndim=1), runs: ti.i32, lo: ti.i32, hi: ti.i32
) -> float:
    """|g|^2 on the CPU: one run of g per thread, each a plain loop that LLVM vectorises (the
    parallel loop's reduction above does not vectorise; docs/history.md, s3),
    then the few run totals summed serially."""
    per = (hi - lo + runs - 1) // runs
    for ch, lane in ti.ndrange(runs, kernels.CPU_TASK_ITEMS):  # one task per run
        if lane == 0:
            s = 0.0
            for i in range(lo + ch * per, ti.min(lo + ch * per + per, hi)):
                s += g[i] * g[i]
            part[ch] = s
    tot = 0.0
    ti.loop_config(serialize=True)
    for ch in range(runs):
        tot += part[ch]
    return tot


class Adam:
    """Adam over the flat ``params`` (P,) with gradient ``grads`` (P,), both ndarrays.
    ``norm_runs``: how ``grad_norm`` sums |g|^2: 0 = one parallel reduction (the GPU's), n >= 1
    = n serial runs and their totals (the CPU's, one run per thread); default by
    ``runtime.gpu_paths()``."""

    def __init__(
        self, params, grads, lr=8e-5, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.0, norm_runs: int | None = None
    ):
        self.params, self.grads = params, grads
        self.lr, self.betas, self.eps, self.weight_decay = lr, betas, eps, weight_decay
        n = params.shape[0]
        self.m = kernels.ndarray((n,))
        self.v = kernels.ndarray((n,))
        self.t = 0
        info = runtime.info()
        if norm_runs is None:
            norm_runs = 0 if runtime.gpu_paths() else max(1, int(info["cpu_threads"]))
        if int(norm_runs) < 0:
            raise ValueError(f"Adam: norm_runs must be >= 0, got {norm_runs}")
        self._runs = int(norm_runs)
        self._part = kernels.ndarray((max(self._runs, 1),))

    def _range(self, rows):
        n = int(self.params.shape[0])
        lo, hi = (0, n) if rows is None else (int(rows[0]), int(rows[1]))
        if not 0 <= lo <= hi <= n:
            raise ValueError(f"Adam: parameter range {rows} outside 0..{n}")
        return lo, hi

    def grad_norm(self, rows=None) -> float:
        """|g|_2 (NaN/inf when the gradient is not finite), over ``rows`` = [lo, hi) only when
        given (the gradient is zero outside: Field.touched_params)."""
        lo, hi = self._range(rows)
        s = (
            _sq_norm_runs(self.grads, self._part, self._runs, lo, hi)
            if self._runs
            else _finite_sq_norm(self.grads, lo, hi)
        )
        return math.sqrt(s) if s >= 0 else float("nan")

    def step(self, lr: float | None = None, keep=None, zero_grad: bool = False, rows=None) -> None:
        """One update at ``lr`` (default the constructor's). ``keep``: an ndarray of the params'
        shape that receives the params from before the update (a fit loop's last good weights);
        ``zero_grad``: zero the gradient after using it. Both are fused into the update's pass.
        ``rows`` = [lo, hi): update only those parameters, whose gradient is the step's only
        nonzero one (Field.touched_params; the grid field's other frames). The others keep
        their weights and moments, as in the lazy Adam of sparse embeddings and hash grids
        (Instant-NGP skips the entries whose gradient is zero); the step count is global."""
        if keep is not None and tuple(keep.shape) != tuple(self.params.shape):
            raise ValueError(f"Adam.step: keep has shape {tuple(keep.shape)}, the params {tuple(self.params.shape)}")
        lo, hi = self._range(rows)
        self.t += 1
        b1, b2 = self.betas
        _adam_step(
            self.params,
            self.grads,
            self.m,
            self.v,
            self.params if keep is None else keep,
            self.lr if lr is None else lr,
            b1,
            b2,
            self.eps,
            1.0 - b1**self.t,
            math.sqrt(1.0 - b2**self.t),
            self.weight_decay,
            lo,
            hi,
            keep is not None,
            bool(zero_grad),
        )

    def state(self) -> dict:
        return {"adam_m": self.m.to_numpy(), "adam_v": self.v.to_numpy(), "adam_t": np.array(self.t)}

    def load_state(self, st: dict) -> None:
        self.m.from_numpy(st["adam_m"].astype(self.m.to_numpy().dtype))
        self.v.from_numpy(st["adam_v"].astype(self.v.to_numpy().dtype))
        self.t = int(st["adam_t"])


SCHEDULES = ("constant", "cosine", "warmup-cosine", "step")


def learning_rate(
    schedule: str,
    base_lr: float,
    step: int,
    total_steps: int | None,
    *,
    min_lr: float = 0.0,
    warmup: int = 0,
    decay_every: int = 0,
    gamma: float = 0.5,
) -> float:
    """lr at optimiser step ``step`` (0-based). ``constant`` is the authors' (lr 8e-5)."""
    if schedule == "constant":
        return base_lr
    if schedule == "step":
        return base_lr * gamma ** (step // decay_every) if decay_every > 0 else base_lr
    if schedule in ("cosine", "warmup-cosine"):
        if not total_steps:
            raise ValueError(f"the {schedule} schedule needs a step budget (--max-steps)")
        w = warmup if schedule == "warmup-cosine" else 0
        if step < w:
            return base_lr * (step + 1) / w
        frac = min(1.0, (step - w) / max(1, total_steps - w))
        return min_lr + 0.5 * (base_lr - min_lr) * (1.0 + math.cos(math.pi * frac))
    raise ValueError(f"unknown learning-rate schedule {schedule!r}; choose from {', '.join(SCHEDULES)}")
