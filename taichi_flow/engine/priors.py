"""Rigidity priors on the first-step flows of a window, value and hand-written gradient
(docs/objective.md §11). Both act on the flows F = f(P_t, t, ±1) of the window's first steps and
add dC/dF into the first steps' gradient buffer (which is dC/dX for X = P + F), so the field's
backward carries them into its parameters like the Chamfer term's gradient.

* cluster consistency (Floxels): per frame, DBSCAN clusters c (``taichi_flow.engine.clusters``);
      C(F) = w / N_v * sum_c sum_{i in c} |F_i - m_c|^2,  m_c = mean_{i in c} F_i,
  N_v the frame's clustered (non-noise) points; dC/dF_i = 2 w (F_i - m_c) / N_v (the mean's own
  dependence cancels: sum_i (F_i - m_c) = 0).
* local rigidity (as-rigid-as-possible): per frame, kNN edges (i, j) of rest length
  l0 = |x_i - x_j|; with X = x + F and l = |X_i - X_j|,
      A(F) = w / E * sum_edges (l - l0)^2,  dA/dF_i = 2 w / E * sum_{j ~ i} (l - l0) (X_i - X_j) / l.
* guide (``taichi_flow.fitting.guides.rigid``: rigid clusters registered by ICP): per first step (t, d),
  guessed flows G_i with weights m_i = c_i k_i, the guess's confidence c_i (0/1 for a rigid
  guess) times its keep factor k_i (the guide's ``kf`` / ``kb``: > 1 on a small fast object's
  guesses, which the data cannot hold, ``rigid.keep_factors``; 1 without them),
      D(F) = w / N_t * sum_i m_i |F_i - G_i|^2,  dD/dF_i = 2 w m_i (F_i - G_i) / N_t.
* static hold: the points the guide and the Chamfer agree are still (``static_hold``: a guess
  of exactly zero with weight >= STATIC_CONFIDENCE, and a point of the other frame within
  ``static_margin``) are held at zero flow, h_i = 1 for them and 0 elsewhere,
      H(F) = w_s / N_t * sum_i h_i |F_i|^2,  dH/dF_i = 2 w_s h_i F_i / N_t
  (the guide's kernel with a zero guess). The field then carries the zero around them.

Layout: the tables come from ``clusters.cluster_table`` / ``edge_table`` (packed once per
sequence, ``PriorData``); each launch covers several segments (one per first step), rows of a
(S, 5) i32 table. Each item writes only its own rows' gradient, so the result does not depend
on thread order; on the CPU the loops run serially (cheap per point, ``kernels.serial_pointwise``).
"""

import numpy as np
import taichi as ti

from taichi_flow.engine import kernels, launch

# cluster segment table columns: flow row offset, first cluster, clusters, N_v, first item
CL_ROW, CL_C0, CL_NC, CL_NV, CL_FIRST = 0, 1, 2, 3, 4
# edge segment table columns: warped row offset, stacked point offset, points, E, first item
AR_ROW, AR_G0, AR_N, AR_E, AR_FIRST = 0, 1, 2, 3, 4
# guide segment table columns: flow row offset, guess row offset, points, first item (= points so far)
GD_ROW, GD_G0, GD_N, GD_FIRST = 0, 1, 2, 3
STATIC_CONFIDENCE = 0.5  # least guide weight of a zero guess the static hold takes


@launch.fast
@ti.kernel
def cluster_consistency(
    flow: ti.types.ndarray(ndim=2),
    members: ti.types.ndarray(ndim=1),
    cptr: ti.types.ndarray(ndim=1),
    seg: ti.types.ndarray(ndim=2),
    S: ti.i32,
    N: ti.i32,
    w: float,
    grad: ti.types.ndarray(ndim=2),
) -> ti.f64:
    """sum over segments s (seg (S, 5) i32: CL_* columns; N = total clusters, the items) of
    w / N_v sum_c sum_{i in c} |F_i - m_c|^2 over flow (R, 3) rows row + members[...];
    grad (R, 3) += its gradient in the same rows."""
    total = ti.f64(0.0)
    ti.loop_config(serialize=ti.static(kernels.serial_pointwise()))
    for q in range(N):
        s, i = kernels.segment_of(q, seg, S, CL_FIRST)
        c = seg[s, CL_C0] + i
        row = seg[s, CL_ROW]
        nv = seg[s, CL_NV]
        lo, hi = cptr[c], cptr[c + 1]
        m = ti.Vector([0.0, 0.0, 0.0])
        for u in range(lo, hi):
            r = row + members[u]
            m += ti.Vector([flow[r, 0], flow[r, 1], flow[r, 2]])
        m /= hi - lo
        part = ti.f64(0.0)
        for u in range(lo, hi):
            r = row + members[u]
            e = ti.Vector([flow[r, 0], flow[r, 1], flow[r, 2]]) - m
            part += ti.cast(e.dot(e), ti.f64)
            g = 2.0 * w / nv * e
            for k in ti.static(range(3)):
                grad[r, k] += g[k]
        total += part * w / nv
    return total


@launch.fast
@ti.kernel
def local_rigidity(
    warped: ti.types.ndarray(ndim=2),
    nbr: ti.types.ndarray(ndim=1),
    rest: ti.types.ndarray(ndim=1),
    aptr: ti.types.ndarray(ndim=1),
    seg: ti.types.ndarray(ndim=2),
    S: ti.i32,
    N: ti.i32,
    w: float,
    grad: ti.types.ndarray(ndim=2),
) -> ti.f64:
    """sum over segments s (seg (S, 5) i32: AR_* columns; N = total points, the items) of
    w / E sum_edges (|X_i - X_j| - l0)^2 over warped (R, 3) rows row + i; each edge is stored
    at both ends (half its value at each); grad (R, 3) += d/dX in the same rows."""
    total = ti.f64(0.0)
    ti.loop_config(serialize=ti.static(kernels.serial_pointwise()))
    for q in range(N):
        s, i = kernels.segment_of(q, seg, S, AR_FIRST)
        row = seg[s, AR_ROW]
        g0 = seg[s, AR_G0] + i
        ne = seg[s, AR_E]
        a = row + i
        xa = ti.Vector([warped[a, 0], warped[a, 1], warped[a, 2]])
        g = ti.Vector([0.0, 0.0, 0.0])
        part = ti.f64(0.0)
        for u in range(aptr[g0], aptr[g0 + 1]):
            b = row + nbr[u]
            e = xa - ti.Vector([warped[b, 0], warped[b, 1], warped[b, 2]])
            ln = e.norm()
            r = ln - rest[u]
            part += ti.cast(r * r, ti.f64)
            if ln > 0:
                g += (2.0 * w / ne * r / ln) * e
        for k in ti.static(range(3)):
            grad[a, k] += g[k]
        total += 0.5 * part * w / ne
    return total


@launch.fast
@ti.kernel
def guide_pull(
    flow: ti.types.ndarray(ndim=2),
    guess: ti.types.ndarray(ndim=2),
    mask: ti.types.ndarray(ndim=1),
    seg: ti.types.ndarray(ndim=2),
    S: ti.i32,
    N: ti.i32,
    w: float,
    grad: ti.types.ndarray(ndim=2),
) -> ti.f64:
    """sum over segments s (seg (S, 4) i32: GD_* columns; N = total points, the items) of
    w / n sum_i m_i |F_i - G_i|^2 over flow (R, 3) rows row + i and guess (M, 3) / mask (M,) rows
    g0 + i; grad (R, 3) += its gradient in the flow's rows."""
    total = ti.f64(0.0)
    ti.loop_config(serialize=ti.static(kernels.serial_pointwise()))
    for q in range(N):
        s, i = kernels.segment_of(q, seg, S, GD_FIRST)
        r = seg[s, GD_ROW] + i
        j = seg[s, GD_G0] + i
        n = seg[s, GD_N]
        m = mask[j]
        if m > 0:
            e = ti.Vector([flow[r, 0] - guess[j, 0], flow[r, 1] - guess[j, 1], flow[r, 2] - guess[j, 2]])
            total += ti.cast(m * e.dot(e), ti.f64) * w / n
            g = (2.0 * w * m / n) * e
            for k in ti.static(range(3)):
                grad[r, k] += g[k]
    return total


class PriorData:
    """The priors' per-sequence tables (built once) and per-window segment tables.

    frames: T arrays (N_t, 3), model units; cfg: an ``ObjectiveConfig`` (its cluster_*,
    rigidity_* and guide_weight fields); guide: a ``rigid_guide.Guide`` of the same frames (model
    units), used when guide_weight > 0 or static_weight > 0 (the static hold, ``static_hold``). A prior with weight 0 builds nothing."""

    def __init__(self, frames, cfg, guide=None):
        from taichi_flow.engine import clusters

        self.cfg = cfg
        self.sizes = [len(p) for p in frames]
        self.goff = np.concatenate([[0], np.cumsum(self.sizes)]).astype(int)
        self.clusters = self.edges = self.guide = None
        hold = getattr(cfg, "static_weight", 0.0) > 0 and guide is not None
        if cfg.guide_weight > 0 or hold:
            if guide is None:
                raise ValueError("guide_weight > 0 needs a guide (taichi_flow.fitting.guides.rigid) of the frames")
            if [len(f) for f in guide.forward] != self.sizes:
                raise ValueError(
                    f"the guide has {[len(f) for f in guide.forward]} points per frame, the frames {self.sizes}"
                )
            # rows: forward guesses of frame t at goff[t], reverse ones at goff[T] + goff[t]
            self.guide = guide
            self._guess = kernels.from_numpy(np.concatenate(guide.forward + guide.backward))
            self._gmask = kernels.from_numpy(np.concatenate(pull_weights(guide)).astype(np.float64))
            self.hold = static_hold(frames, guide, cfg.static_margin) if hold else None
            if hold:
                h = np.concatenate(self.hold["forward"] + self.hold["backward"]).astype(np.float64)
                self._hmask = kernels.from_numpy(h)
                self._zero = kernels.from_numpy(np.zeros((len(h), 3)))
        if cfg.cluster_weight > 0:
            t = clusters.cluster_table(frames, cfg.cluster_eps, cfg.cluster_min_points)
            self.clusters = t
            self._members = kernels.from_numpy(np.concatenate([t["members"], [0]]).astype(np.int32), dtype=ti.i32)
            self._cptr = kernels.from_numpy(t["cptr"].astype(np.int32), dtype=ti.i32)
        if cfg.rigidity_weight > 0:
            t = clusters.edge_table(frames, cfg.rigidity_k, cfg.rigidity_radius)
            self.edges = t
            self._nbr = kernels.from_numpy(np.concatenate([t["nbr"], [0]]).astype(np.int32), dtype=ti.i32)
            self._rest = kernels.from_numpy(np.concatenate([t["rest"], [0.0]]))
            self._aptr = kernels.from_numpy(t["aptr"].astype(np.int32), dtype=ti.i32)

    def plan(self, segments) -> dict:
        """Tables of one batch of first steps: segments = [(row offset, frame t, direction d)]."""
        out = {}
        if self.clusters is not None:
            cf, nv = self.clusters["cfirst"], self.clusters["nvalid"]
            rows, first = [], 0
            for row, t, _ in segments:
                nc = int(cf[t + 1] - cf[t])
                if nc and nv[t]:
                    rows.append([row, int(cf[t]), nc, int(nv[t]), first])
                    first += nc
            out["cluster"] = (_i32(rows), len(rows), first)
        if self.edges is not None:
            ne = self.edges["nedges"]
            rows, first = [], 0
            for row, t, _ in segments:
                if ne[t]:
                    rows.append([row, int(self.goff[t]), self.sizes[t], int(ne[t]), first])
                    first += self.sizes[t]
            out["rigidity"] = (_i32(rows), len(rows), first)
        if self.guide is not None:
            rows, first = [], 0
            for row, t, d in segments:
                g0 = int(self.goff[t]) + (0 if d > 0 else int(self.goff[-1]))
                rows.append([row, g0, self.sizes[t], first])
                first += self.sizes[t]
            out["guide"] = (_i32(rows, 4), len(rows), first)
        return out

    def run(self, plan, F, X, grad) -> dict:
        """The priors' values {"cluster": .., "rigidity": .., "guide": ..} over one batch (``plan``) of first
        steps: flows F and warped points X = P + F (R, 3); grad (R, 3) += their gradient (or
        None: value only, into a scratch)."""
        vals = {}
        g = grad if grad is not None else self._scratch(F)
        if "cluster" in plan and plan["cluster"][1]:
            tab, S, N = plan["cluster"]
            vals["cluster"] = float(
                cluster_consistency(F, self._members, self._cptr, tab, S, N, self.cfg.cluster_weight, g)
            )
        if "rigidity" in plan and plan["rigidity"][1]:
            tab, S, N = plan["rigidity"]
            vals["rigidity"] = float(
                local_rigidity(X, self._nbr, self._rest, self._aptr, tab, S, N, self.cfg.rigidity_weight, g)
            )
        if "guide" in plan and plan["guide"][1]:
            tab, S, N = plan["guide"]
            if self.cfg.guide_weight > 0:
                vals["guide"] = float(guide_pull(F, self._guess, self._gmask, tab, S, N, self.cfg.guide_weight, g))
            if self.hold is not None:
                vals["static"] = float(guide_pull(F, self._zero, self._hmask, tab, S, N, self.cfg.static_weight, g))
        return vals

    def _scratch(self, F):
        s = getattr(self, "_g", None)
        if s is None or s.shape[0] < F.shape[0]:
            s = self._g = kernels.ndarray(tuple(F.shape))
        return s


def pull_weights(guide) -> list:
    """The guide term's per-point weights, forward frames then backward ones: the confidences
    wf, wb times the keep factors kf, kb where the guide has them."""
    out = []
    for ws, ks in ((guide.wf, getattr(guide, "kf", None)), (guide.wb, getattr(guide, "kb", None))):
        ws = [np.asarray(w, np.float64) for w in ws]
        out += ws if ks is None else [w * np.asarray(k, np.float64) for w, k in zip(ws, ks)]
    return out


def static_hold(frames, guide, margin: float) -> dict:
    """The points held at zero flow, per frame and direction: {"forward": T masks (N_t,) bool
    (False for the last frame), "backward": T masks (False for the first)}. A point is held in
    direction d when its guess is exactly zero with weight >= STATIC_CONFIDENCE (the guide calls
    it still) and the frame t + d has a point within ``margin`` of it (model units: the Chamfer
    agrees, its nearest neighbour does not pull it away). A mover the guide called static (a
    cluster merged with a wall) leaves its old place empty and is not held."""
    from scipy.spatial import cKDTree

    T = len(frames)
    out = {"forward": [], "backward": []}
    trees = [cKDTree(np.asarray(p, np.float64)) if len(p) else None for p in frames]
    for key, G, W, d in (("forward", guide.forward, guide.wf, 1), ("backward", guide.backward, guide.wb, -1)):
        for t in range(T):
            p = np.asarray(frames[t], np.float64)
            m = np.zeros(len(p), bool)
            if 0 <= t + d < T and len(p) and trees[t + d] is not None:
                m = (np.asarray(W[t]) >= STATIC_CONFIDENCE) & ~np.any(np.asarray(G[t]) != 0, axis=1)
                if m.any():
                    dist = trees[t + d].query(p[m], distance_upper_bound=margin)[0]
                    m[np.flatnonzero(m)] = dist <= margin
            out[key].append(m)
    return out


def _i32(rows, cols=5):
    a = np.zeros((max(len(rows), 1), cols), np.int32)
    if rows:
        a[: len(rows)] = np.asarray(rows, np.int32)
    return kernels.from_numpy(a, dtype=ti.i32)
