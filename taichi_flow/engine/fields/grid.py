"""A sparse space-time grid flow field (``--field grid``): EulerFlow's "fast mode".

Form (one job: f(x, t, d) from stored vertex displacements)::

    f(x, t, d) = gain * sum_l [ (1 - w) V_l(x; k0, d) + w V_l(x; k0 + 1, d) ]

* levels l = 0..L-1 with cell sizes ``cells`` (model units, coarse to fine, default 2.8, 1.4,
  0.7 = 8, 4, 2 cm at scale 35): the coarse levels carry the smoothness the MLP gave
  for free, the fine ones the detail (each level is regularised by its own finite-difference
  gradient, scaled by 1/h^2, so detail costs more at fine levels);
* per frame k and level l, displacement vectors (3 for d = +1, 3 for d = -1) at the vertices of
  the voxels occupied by frames k-reach..k+reach (the points the rollouts anchored at frame k
  can reach), dilated by ``margin`` cells; V_l(x; k, d) is their trilinear interpolation;
* time: s = (t + 0.5)(T - 1) is the fractional frame index, k0 = floor(s), w = s - k0 (the
  objective's integer times touch one frame, the tracker's fractional times two; times outside
  the sequence use its end frames).

Outside the stored vertices: a vertex that is not stored is a constant zero, so a corner of a
query's cell that is missing contributes zero flow and no gradient; a query with no stored
corner at any level gets zero flow, zero parameter gradient and zero gradient with respect to
the query point. The flow is continuous everywhere (it decays to zero across the boundary
cell of the stored region) and exactly zero beyond it.

Lookup: an open-addressing hash (linear probing, load <= 0.5) over ndarrays, keyed by the cell
(frame * L + level, i, j, k) packed into an int64, built once at construction in NumPy; it
gives a row of a (M, 8) table of the cell's corner vertex ids (-1 where a corner is not stored),
so a query costs one probe per level and frame instead of eight. Every cell with at least one
stored corner is in the table, which makes the cell lookup equal to the per-vertex rule above.
A saved evaluation keeps its query points and the cell row it found per level and frame
(written by the forward in the same launch), so the backward makes no hash probes.
Batches: ``forward_segments`` evaluates many segments (row ranges of one array, each at its
own time and direction) in one launch, and its backward is one launch too. Two ways to skip
probes: a ``static`` cloud (the objective's stacked frames) keeps the rows found on its first
evaluation beside it (and a range of it asked for in both directions at one time is evaluated
in one pass: a vertex's 6 parameters are adjacent), and ``like`` hints say that a segment's
points are displaced copies of a static cloud's rows at the same frames (a rollout's points),
or lie near given points of it (the cycle's points, near their nearest target point), so a
point still in its hint point's cell takes that row.
Memory: 6 parameters per stored vertex plus the tables, proportional to the occupied cells
(never to the bounding box). The parameter gradient is a scatter: on CUDA with atomic adds; on
the CPU (where float atomics are CAS loops, measured about 2x slower than plain adds on 2
cores) each thread takes a run of the points and adds into a buffer of its own (thread 0 into
``grads``), and ``finish_backward`` folds the buffers into ``grads`` once per step, over the
parameters of the frames the step's evaluations touched: 6 V reals per extra thread.

Priors (``regularizer()`` over every frame; the objective's step, through
``finish_backward(with_prior=True)``, over the frames its window evaluates, the only ones
its data terms give gradient: so a step's cost follows its window, not the sequence's length,
and the optimiser skips the other frames' parameters, see ``touched_params``). Value
returned, gradient ADDED into ``grads``, all means over the observed points per frame
``n_ref`` so that they weigh like the Chamfer terms (which are means):

* spatial  ``smooth``   * sum_l sum_{edges (a, b) of level l} |u_a - u_b|^2 / h_l^2 / n_ref
* temporal ``temporal`` * sum_{same vertex in frames k, k+1} |u_k - u_{k+1}|^2 / n_ref
* size     ``decay``    * sum_l sum_v |u_v|^2 / (h_l / h_0) / n_ref    (finer levels cost more)

with u = gain * params, edges between stored vertices one cell apart along x, y or z, both
directions d included. Weights are dimensionless multipliers of these model-unit sums.

Parameter layout: params[(v * 2 + dir) * 3 + c], dir 0 for d = +1 and 1 for d = -1.
"""

import functools
import math

import numpy as np
import taichi as ti

from .. import kernels, launch, runtime
from .base import Field

_COORD_BITS = 15  # i, j, k in [0, 2^15): 32768 cells per axis per level
_COORD_MAX = 1 << _COORD_BITS
_EMPTY = -1

DEFAULTS = {
    # measured on the synthetic tabletop (tests/test_field_grid.py, benchmarks/bench_grid_field.py)
    "cells": [2.8, 1.4, 0.7],  # model units, coarse to fine (8, 4, 2 cm at scale 35)
    "reach": 2,  # frames either side whose points frame k's vertices cover (k-step rollouts: k-1)
    "margin": 0,  # voxels of dilation around occupied voxels, at every level (1 measured worse, 2x memory)
    "smooth": 10.0,
    "temporal": 100.0,
    "decay": 0.0,
    # flow = gain * params: Adam moves every parameter by about lr per step, so the step in flow
    # units is gain * lr; 62.5 makes the loop's default lr (8e-5, tuned for the MLP) a step of
    # 5e-3 model units, the best measured for the grid
    "gain": 62.5,
}


# ---- hashing (identical in NumPy and Taichi) ----------------------------------------------

def _hash_np(fl, i, j, k, mask):
    """uint32 mixing hash of (fl, i, j, k) int arrays -> slots in [0, mask]."""
    u = np.uint32
    with np.errstate(over="ignore"):
        h = (i.astype(u) * u(73856093)) ^ (j.astype(u) * u(19349663)) ^ (k.astype(u) * u(83492791)) \
            ^ (fl.astype(u) * u(40503))
        h ^= h >> u(16)
        h *= u(0x45D9F3B)
        h ^= h >> u(16)
    return (h & u(mask)).astype(np.int64)


def _pack_np(fl, i, j, k):
    fl, i, j, k = (np.asarray(a, np.int64) for a in (fl, i, j, k))
    return ((fl * _COORD_MAX + i) * _COORD_MAX + j) * _COORD_MAX + k


@ti.func
def _lookup(keys: ti.template(), vals: ti.template(), mask, fl, i, j, k):
    """Row of cell (fl, i, j, k) in the cell table, or -1 when no corner of it is stored."""
    res = -1
    if 0 <= i < _COORD_MAX and 0 <= j < _COORD_MAX and 0 <= k < _COORD_MAX:
        key = ((ti.cast(fl, ti.i64) * _COORD_MAX + i) * _COORD_MAX + j) * _COORD_MAX + k
        h = (ti.cast(i, ti.u32) * ti.u32(73856093)) ^ (ti.cast(j, ti.u32) * ti.u32(19349663)) \
            ^ (ti.cast(k, ti.u32) * ti.u32(83492791)) ^ (ti.cast(fl, ti.u32) * ti.u32(40503))
        h ^= h >> ti.u32(16)
        h *= ti.u32(0x45D9F3B)
        h ^= h >> ti.u32(16)
        s = ti.cast(h & ti.cast(mask, ti.u32), ti.i32)
        while True:
            kk = keys[s]
            if kk == key:
                res = vals[s]
                break
            if kk == _EMPTY:
                break
            s = (s + 1) & mask
    return res


# ---- kernels -------------------------------------------------------------------------------

@ti.func
def _cell_of_v(xn, o0, o1, o2, ih):
    """A point (3-vector, model units) in cells of side 1 / ih from the origin: (the cell's low
    corner, floored, and the fractional position inside it), both vectors in cell units."""
    q = ti.Vector([(xn[0] - o0) * ih, (xn[1] - o1) * ih, (xn[2] - o2) * ih])
    b = ti.floor(q)
    return b, q - b


@ti.func
def _cell_of(x: ti.template(), n, o0, o1, o2, ih):
    """_cell_of_v for point n of x."""
    return _cell_of_v(ti.Vector([x[n, 0], x[n, 1], x[n, 2]]), o0, o1, o2, ih)


@ti.func
def _cell_sum(r, f, ws, cellv: ti.template(), params: ti.template(), dofs, K: ti.template()):
    """ws * the trilinear interpolation at f (in cell units) of parameters [dofs, dofs + K) of
    the corners of cell row r (a corner not stored adds nothing): one level and frame of f."""
    acc = ti.Vector([0.0] * K)
    for c in ti.static(range(8)):
        a0, a1, a2 = c & 1, (c >> 1) & 1, (c >> 2) & 1
        wt = (f[0] if a0 else 1.0 - f[0]) * (f[1] if a1 else 1.0 - f[1]) * (f[2] if a2 else 1.0 - f[2])
        v = cellv[r, c]
        if ti.static(K == 3):
            # branch-free: a missing corner reads vertex 0 with weight 0. The branch, unpredictable
            # where cells lose corners, made the rollouts' and the cycle's forward 15-30 % slower;
            # the static pass (K = 6) measured faster with it (BENCHMARKS.md, fifth session)
            p = ti.max(v, 0) * 6 + dofs
            acc += (wt * ti.cast(v >= 0, float)) * ti.Vector([params[p + k] for k in ti.static(range(K))])
        else:
            if v >= 0:
                p = v * 6 + dofs
                acc += wt * ti.Vector([params[p + k] for k in ti.static(range(K))])
    return ws * acc


@functools.lru_cache(maxsize=None)
def _make_forward(save: bool, L: int, warp: bool, hinted: bool = False, indexed: bool = False):
    """The forward kernel over S segments (one launch): segment s evaluates f at rows
    [x_off, x_off + n) of x into the same number of rows of out from out_off, at its own
    frames (fl0, w0, fl1, w1) and direction (dofs); with ``warp`` also warped = x + f. With
    ``save`` it writes the tape in the same launch, compactly (tape row q = the segment's first
    row + i): the query point (N, 3) and the cell-table row found at every level and frame
    (N, 2L), -1 where none, so that the backward needs no hash probes (a static cloud has its
    own kernel, _make_forward_static). ``hinted``: a segment with hint row h >= 0 (seg column 7) has
    points that are displaced copies of the static cloud's hx[h + i], at the frames whose cell
    rows hrows holds for it: where a point is still in that point's cell, its row is taken
    from there instead of probing. ``indexed``: the hint point of x row n is hx[h + hidx[n]]
    instead (none where hidx[n] < 0): a point near, not displaced from, a static cloud's."""

    @launch.fast
    @ti.kernel
    def _forward(x: ti.types.ndarray(ndim=2),  # (Rx, 3) real, model units
                 out: ti.types.ndarray(ndim=2),  # (Ro, 3) real, model units per frame
                 params: ti.types.ndarray(ndim=1),  # (6 V,) real
                 keys: ti.types.ndarray(ndim=1),  # (C,) i64 hash keys of cells, -1 empty
                 vals: ti.types.ndarray(ndim=1),  # (C,) i32 row in cellv
                 cellv: ti.types.ndarray(ndim=2),  # (M, 8) i32 corner vertex ids, -1 not stored
                 inv_cells: ti.types.ndarray(ndim=1),  # (L,) real, 1 / cell size
                 xs: ti.types.ndarray(ndim=2),  # (N, 3) real: out, the saved queries (save)
                 rows: ti.types.ndarray(ndim=2),  # (N, 2L) i32: out, the saved cell rows (save)
                 warped: ti.types.ndarray(ndim=2),  # (Ro, 3) real: out, x + f (warp)
                 seg: ti.types.ndarray(ndim=2),  # (S, 8) i32: x_off, out_off, first tape row, fl0, fl1, dofs, 0, hint
                 hx: ti.types.ndarray(ndim=2),  # (Rh, 3) real: the static cloud of the hints (hinted)
                 hrows: ti.types.ndarray(ndim=2),  # (Rh, 2L) i32: its stored cell rows (hinted)
                 hidx: ti.types.ndarray(ndim=1),  # (Rx,) i32: hint point per x row (indexed)
                 segw: ti.types.ndarray(ndim=2),  # (S, 2) real: w0, w1
                 S: ti.i32, N: ti.i32,
                 o0: float, o1: float, o2: float,  # grid origin, model units
                 mask: ti.i32, gain: float):
        for q in range(N):
            sg, i = kernels.segment_of(q, seg, S, 2)
            n = seg[sg, 0] + i
            no = seg[sg, 1] + i
            fl0, fl1, dofs = seg[sg, 3], seg[sg, 4], seg[sg, 5]
            w0, w1 = segw[sg, 0], segw[sg, 1]
            hint = -1
            if ti.static(hinted):
                if seg[sg, 7] >= 0:
                    if ti.static(indexed):
                        j = hidx[n]
                        if j >= 0:
                            hint = seg[sg, 7] + j
                    else:
                        hint = seg[sg, 7] + i
            # every load first, every store at the end (interleaving stores with later loads slows
            # a parallel CPU loop here: benchmarks/store_order.py)
            xn = ti.Vector([x[n, 0], x[n, 1], x[n, 2]])
            found = ti.Vector([-1] * (2 * L), ti.i32)
            acc = ti.Vector([0.0, 0.0, 0.0])
            for l in ti.static(range(L)):
                ih = inv_cells[l]
                b, f = _cell_of_v(xn, o0, o1, o2, ih)
                bi = ti.cast(b, ti.i32)
                same = False
                if ti.static(hinted):
                    if hint >= 0:
                        bh, _ = _cell_of(hx, hint, o0, o1, o2, ih)
                        same = ti.cast(bh, ti.i32)[0] == bi[0] and ti.cast(bh, ti.i32)[1] == bi[1] and \
                            ti.cast(bh, ti.i32)[2] == bi[2]
                for s in ti.static(range(2)):
                    ws = w0 if s == 0 else w1
                    fl = (fl0 if s == 0 else fl1) + l
                    r = -1
                    if same:
                        r = hrows[hint, 2 * l + s]
                    elif ws != 0.0:
                        r = _lookup(keys, vals, mask, fl, bi[0], bi[1], bi[2])
                    found[2 * l + s] = r
                    if r >= 0:
                        acc += _cell_sum(r, f, ws, cellv, params, dofs, 3)
            if ti.static(save):
                for m in ti.static(range(2 * L)):
                    rows[q, m] = found[m]
            for k in ti.static(range(3)):
                fk = gain * acc[k]
                out[no, k] = fk
                if ti.static(save):
                    xs[q, k] = xn[k]
                if ti.static(warp):
                    warped[no, k] = xn[k] + fk

    return _forward


@functools.lru_cache(maxsize=None)
def _make_forward_static(L: int, warp: bool):
    """The forward over a static cloud (one launch): entry s of the table evaluates rows
    [x_off, x_off + n) of x at its frames (fl0, w0, fl1, w1) in up to two directions, into the
    out rows from out_p (d = +1) and out_m (d = -1), -1 for a direction not asked for: the cell
    rows and weights are found once for both, and a vertex's 6 parameters (both directions)
    are adjacent. A known entry reads its cell rows from ``rows`` (beside x: row n for x[n]),
    the others probe and store them. No copy of x is saved: the tape is x itself."""

    @launch.fast
    @ti.kernel
    def _forward_static(x: ti.types.ndarray(ndim=2),  # (Rx, 3) real, model units
                        out: ti.types.ndarray(ndim=2),  # (Ro, 3) real, model units per frame
                        params: ti.types.ndarray(ndim=1), keys: ti.types.ndarray(ndim=1),
                        vals: ti.types.ndarray(ndim=1), cellv: ti.types.ndarray(ndim=2),
                        inv_cells: ti.types.ndarray(ndim=1),
                        rows: ti.types.ndarray(ndim=2),  # (Rx, 2L) i32: the cell rows beside x
                        warped: ti.types.ndarray(ndim=2),  # (Ro, 3) real: out, x + f (warp)
                        seg: ti.types.ndarray(ndim=2),  # (S, 8) i32: x_off, out_p, out_m, first row, fl0, fl1, known, 0
                        segw: ti.types.ndarray(ndim=2),  # (S, 2) real: w0, w1
                        S: ti.i32, N: ti.i32, o0: float, o1: float, o2: float, mask: ti.i32, gain: float):
        for q in range(N):
            sg, i = kernels.segment_of(q, seg, S, 3)
            n = seg[sg, 0] + i
            fl0, fl1, known = seg[sg, 4], seg[sg, 5], seg[sg, 6]
            w0, w1 = segw[sg, 0], segw[sg, 1]
            xn = ti.Vector([x[n, 0], x[n, 1], x[n, 2]])
            found = ti.Vector([-1] * (2 * L), ti.i32)
            acc_p = ti.Vector([0.0, 0.0, 0.0])
            acc_m = ti.Vector([0.0, 0.0, 0.0])
            for l in ti.static(range(L)):
                ih = inv_cells[l]
                b, f = _cell_of_v(xn, o0, o1, o2, ih)
                bi = ti.cast(b, ti.i32)
                for s in ti.static(range(2)):
                    ws = w0 if s == 0 else w1
                    r = -1
                    if known != 0:
                        r = rows[n, 2 * l + s]
                    elif ws != 0.0:
                        r = _lookup(keys, vals, mask, (fl0 if s == 0 else fl1) + l, bi[0], bi[1], bi[2])
                    found[2 * l + s] = r
                    if r >= 0:  # both directions' parameters: one cache line per corner
                        u = _cell_sum(r, f, ws, cellv, params, 0, 6)
                        acc_p += ti.Vector([u[0], u[1], u[2]])
                        acc_m += ti.Vector([u[3], u[4], u[5]])
            if known == 0:  # every load above, every store below (benchmarks/store_order.py)
                for m in ti.static(range(2 * L)):
                    rows[n, m] = found[m]
            for h in ti.static(range(2)):
                ro = seg[sg, 1 + h]
                if ro >= 0:
                    for k in ti.static(range(3)):
                        fk = gain * (acc_p[k] if h == 0 else acc_m[k])
                        out[ro + i, k] = fk
                        if ti.static(warp):
                            warped[ro + i, k] = xn[k] + fk

    return _forward_static


@ti.func
def _backward_point(q, x: ti.template(), rows: ti.template(), g_out: ti.template(), params: ti.template(),
                    grads: ti.template(), part: ti.template(), ch, grad_x: ti.template(), want_x, through,
                    cellv: ti.template(), inv_cells: ti.template(), seg: ti.template(), segw: ti.template(), S,
                    o0, o1, o2, gain, L: ti.template(), atomic: ti.template(), static: ti.template()):
    """The backward of tape row q (query x[q], cell rows rows[q]; its segment gives the rows of
    g_out and grad_x): the parameter gradient goes into ``grads`` with atomic adds (``atomic``)
    or, for run ``ch``, with plain adds into ``grads`` (ch = 0) or ``part[ch - 1]``; grad_x +=
    the gradient with respect to the point when want_x (plus g_out itself when ``through``: the
    identity path of x + f(x)). ``static``: a static cloud's evaluation (_make_forward_static's
    table: the tape is the cloud and its rows, row nx, and a point has up to two out rows, d = +1
    and d = -1, whose 6 parameters per vertex are adjacent: both directions in one pass)."""
    K = ti.static(6 if static else 3)  # parameters per vertex this point's outputs touch
    col = ti.static(3 if static else 2)
    sg, i = kernels.segment_of(q, seg, S, col)
    nx = seg[sg, 0] + i
    tq = nx if ti.static(static) else q
    w0, w1 = segw[sg, 0], segw[sg, 1]
    g_own = ti.Vector([0.0] * K)  # dC/d out, per out row
    dofs = 0
    if ti.static(static):
        for h in ti.static(range(2)):
            ro = seg[sg, 1 + h]
            if ro >= 0:
                for k in ti.static(range(3)):
                    g_own[3 * h + k] = g_out[ro + i, k]
    else:
        dofs = seg[sg, 5]
        for k in ti.static(range(3)):
            g_own[k] = g_out[seg[sg, 1] + i, k]
    go = gain * g_own
    gx = ti.Vector([0.0, 0.0, 0.0])
    for l in ti.static(range(L)):
        ih = inv_cells[l]
        b, f = _cell_of(x, tq, o0, o1, o2, ih)
        for s in ti.static(range(2)):
            ws = w0 if s == 0 else w1
            r = rows[tq, 2 * l + s]
            if r >= 0:
                for c in ti.static(range(8)):
                    a0, a1, a2 = c & 1, (c >> 1) & 1, (c >> 2) & 1
                    e0 = f[0] if a0 else 1.0 - f[0]
                    e1 = f[1] if a1 else 1.0 - f[1]
                    e2 = f[2] if a2 else 1.0 - f[2]
                    v = cellv[r, c]
                    if v >= 0:
                        p = v * 6 + dofs
                        wt = ws * e0 * e1 * e2
                        add = wt * go
                        if ti.static(atomic):
                            for k in ti.static(range(K)):
                                ti.atomic_add(grads[p + k], add[k])
                        elif ch == 0:
                            add += ti.Vector([grads[p + k] for k in ti.static(range(K))])
                            for k in ti.static(range(K)):
                                grads[p + k] = add[k]
                        else:
                            add += ti.Vector([part[ch - 1, p + k] for k in ti.static(range(K))])
                            for k in ti.static(range(K)):
                                part[ch - 1, p + k] = add[k]
                        if want_x:
                            dot = go.dot(ti.Vector([params[p + k] for k in ti.static(range(K))]))
                            s0 = 1.0 if a0 else -1.0
                            s1 = 1.0 if a1 else -1.0
                            s2 = 1.0 if a2 else -1.0
                            gx += ws * dot * ih * ti.Vector([s0 * e1 * e2, e0 * s1 * e2, e0 * e1 * s2])
    if want_x:
        if through:
            for h in ti.static(range(K // 3)):
                gx += ti.Vector([g_own[3 * h + k] for k in ti.static(range(3))])
        for k in ti.static(range(3)):
            grad_x[nx, k] += gx[k]


@functools.lru_cache(maxsize=None)
def _make_backward(L: int, chunks: int, static: bool = False):
    """The backward kernel of one saved (segmented) forward, reading the cell rows it saved (no
    hash probes).

    ``chunks == 0`` (CUDA): one thread per point, the parameter gradient scattered with atomic
    adds. ``chunks >= 1`` (CPU): the points are cut into ``chunks`` runs, one per CPU thread,
    each run adding with plain loads and stores (float atomics are CAS loops on the CPU) into
    its own buffer: run 0 straight into ``grads``, run c into ``part[c - 1]``; ``_fold`` later
    adds ``part`` into ``grads`` over the parameters of the frames the step's evaluations
    touched (the only ones they can have written) and zeroes it again. The segments' grad_x
    rows must not overlap (each point adds into its own row without atomics), except for the
    two directions of a static range, which one point's pass handles together."""

    @launch.fast
    @ti.kernel
    def _backward(x: ti.types.ndarray(ndim=2),  # (N, 3) real, the saved query points
                  rows: ti.types.ndarray(ndim=2),  # (N, 2L) i32, the saved cell rows
                  g_out: ti.types.ndarray(ndim=2),  # (Ro, 3) real, dC/d out (the forward's out rows)
                  params: ti.types.ndarray(ndim=1), grads: ti.types.ndarray(ndim=1),  # (6 V,)
                  part: ti.types.ndarray(ndim=2),  # (chunks - 1, 6 V) real, zero between calls (CPU)
                  grad_x: ti.types.ndarray(ndim=2),  # (Rx, 3) real, ADDED into when want_x (x's rows)
                  want_x: ti.i32, through: ti.i32,
                  cellv: ti.types.ndarray(ndim=2),
                  inv_cells: ti.types.ndarray(ndim=1),
                  seg: ti.types.ndarray(ndim=2), segw: ti.types.ndarray(ndim=2), S: ti.i32, N: ti.i32,
                  o0: float, o1: float, o2: float, gain: float):
        if ti.static(chunks == 0):
            for q in range(N):
                _backward_point(q, x, rows, g_out, params, grads, part, 0, grad_x, want_x, through, cellv,
                                inv_cells, seg, segw, S, o0, o1, o2, gain, L, True, static)
        else:
            per = (N + chunks - 1) // chunks
            for ch, lane in ti.ndrange(chunks, kernels.CPU_TASK_ITEMS):  # one task per run
                if lane == 0:
                    for q in range(ch * per, ti.min(ch * per + per, N)):
                        _backward_point(q, x, rows, g_out, params, grads, part, ch, grad_x, want_x, through, cellv,
                                        inv_cells, seg, segw, S, o0, o1, o2, gain, L, False, static)

    return _backward


@functools.lru_cache(maxsize=None)
def _make_fold(chunks: int):
    """grads[p] += sum of the per-run buffers part[:, p] over [p_lo, p_hi), which are zeroed."""

    @launch.fast
    @ti.kernel
    def _fold(part: ti.types.ndarray(ndim=2), grads: ti.types.ndarray(ndim=1), p_lo: ti.i32, p_hi: ti.i32):
        for p in range(p_lo, p_hi):
            s = grads[p]
            for c in ti.static(range(chunks - 1)):
                s += part[c, p]
            for c in ti.static(range(chunks - 1)):
                part[c, p] = 0.0
            grads[p] = s

    return _fold


@functools.lru_cache(maxsize=None)
def _make_prior(bufs: int):
    """The kernel of the three priors (module docstring): returns their value and adds their
    gradient into grads; with ``bufs`` > 0 it also folds the CPU backward's per-run buffers
    part[:bufs] into grads and zeroes them (``finish_backward(with_prior=True)``: one pass over
    the vertices instead of two)."""

    @launch.fast
    @ti.kernel
    def _prior(nbr: ti.types.ndarray(ndim=2),  # (V, 8) i32: -x +x -y +y -z +z neighbours, frame k-1, k+1; -1 none
               inv_h2: ti.types.ndarray(ndim=1),  # (V,) real: 1 / (h_l^2 n_ref) of the vertex's level
               dec_w: ti.types.ndarray(ndim=1),  # (V,) real: (h_0 / h_l) / n_ref
               params: ti.types.ndarray(ndim=1), grads: ti.types.ndarray(ndim=1),  # (6 V,)
               part: ti.types.ndarray(ndim=2),  # (>= bufs, 6 V) real: the per-run buffers (bufs > 0)
               v_lo: ti.i32, v_hi: ti.i32,  # the vertices of whole frames: the priors of those frames
               w_s: float, w_t: float, w_d: float, gain2: float) -> float:
        """Gathered per vertex (each edge is seen from both ends: half its value each, the full
        gradient at each end), so no atomics are needed. Over the vertices [v_lo, v_hi) of whole
        frames: a temporal edge to a frame outside is left out (spatial edges stay in a frame).
        Every load comes before the stores (interleaving each += with the next load made this
        pass 2.8 ms instead of 2.0 at 110k vertices: benchmarks/store_order.py shows the
        pattern)."""
        total = 0.0
        for v in range(v_lo, v_hi):
            ws = w_s * inv_h2[v] * gain2
            wt = w_t * gain2  # w_t arrives divided by n_ref
            wd = w_d * dec_w[v] * gain2
            pv = ti.Vector([params[v * 6 + c] for c in ti.static(range(6))])
            val = wd * pv.dot(pv)
            g = 2.0 * wd * pv
            for m in ti.static(range(8)):  # a neighbour's 6 parameters are contiguous: one line
                b = nbr[v, m]
                if v_lo <= b < v_hi:
                    w = ws if m < 6 else wt
                    dlt = pv - ti.Vector([params[b * 6 + c] for c in ti.static(range(6))])
                    val += 0.5 * w * dlt.dot(dlt)
                    g += 2.0 * w * dlt
            total += val
            g += ti.Vector([grads[v * 6 + c] for c in ti.static(range(6))])
            for r in ti.static(range(bufs)):
                g += ti.Vector([part[r, v * 6 + c] for c in ti.static(range(6))])
            for r in ti.static(range(bufs)):
                for c in ti.static(range(6)):
                    part[r, v * 6 + c] = 0.0
            for c in ti.static(range(6)):
                grads[v * 6 + c] = g[c]
        return total

    return _prior


# ---- layout (NumPy, built once) ------------------------------------------------------------

_CORNERS = np.array([[a, b, c] for c in (0, 1) for b in (0, 1) for a in (0, 1)], np.int64)


def _dilation(m: int) -> np.ndarray:
    r = np.arange(-m, m + 1)
    return np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)


def build_vertices(frames, cells, reach: int, margin: int):
    """Stored vertices of every (frame, level): voxels occupied by frames k-reach..k+reach,
    dilated by ``margin`` voxels, and their 8 corners.

    frames: list of T (N_i, 3) float64 model units. Returns (origin (3,) float64, ijk (V, 3)
    int32, fl (V,) int32 = frame * L + level), sorted by packed key.
    """
    T, L = len(frames), len(cells)
    allp = np.concatenate([np.asarray(p, np.float64).reshape(-1, 3) for p in frames])
    if len(allp) == 0:
        raise ValueError("GridField: the frames hold no points")
    if not np.isfinite(allp).all():
        raise ValueError("GridField: the frames hold non-finite coordinates")
    # origin: far enough below every point that dilated coordinates stay >= 0 at every level
    origin = allp.min(0) - (margin + 2) * max(cells)
    ext = allp.max(0) - origin
    for h in cells:
        if np.ceil(ext.max() / h) + margin + 2 >= _COORD_MAX:
            raise ValueError(f"GridField: cell size {h} model units gives more than {_COORD_MAX} cells "
                             f"across the sequence's extent {ext.max():.1f}: use larger cells or a smaller scale")
    dil = _dilation(margin)
    ijk_all, fl_all = [], []
    for l, h in enumerate(cells):
        occ = [np.unique(np.floor((np.asarray(p, np.float64).reshape(-1, 3) - origin) / h).astype(np.int64), axis=0)
               for p in frames]
        for k in range(T):
            cells_k = np.unique(np.concatenate(occ[max(0, k - reach): k + reach + 1]), axis=0)
            cells_k = np.unique((cells_k[:, None, :] + dil[None]).reshape(-1, 3), axis=0)
            verts = np.unique((cells_k[:, None, :] + _CORNERS[None]).reshape(-1, 3), axis=0)
            ijk_all.append(verts)
            fl_all.append(np.full(len(verts), k * L + l, np.int64))
    ijk = np.concatenate(ijk_all)
    fl = np.concatenate(fl_all)
    order = np.argsort(_pack_np(fl, ijk[:, 0], ijk[:, 1], ijk[:, 2]), kind="stable")
    return origin, ijk[order].astype(np.int32), fl[order].astype(np.int32)


def build_hash(keys: np.ndarray, fl, ijk):
    """Open-addressing table for unique packed int64 cell ``keys`` (M,) with their (fl, ijk) ->
    (table_keys (C,) int64, -1 empty; table_vals (C,) int32 row in the cell table; mask = C - 1);
    C = power of two >= 2 M; linear probing, filled in rounds (one winner per free slot)."""
    V = len(keys)
    C = 1 << max(4, int(math.ceil(math.log2(max(2 * V, 2)))))
    mask = C - 1
    tk = np.full(C, _EMPTY, np.int64)
    tv = np.full(C, -1, np.int32)
    home = _hash_np(fl, ijk[:, 0], ijk[:, 1], ijk[:, 2], mask)
    pending = np.arange(V)
    probe = 0
    while len(pending):
        slot = (home[pending] + probe) & mask
        free = tk[slot] == _EMPTY
        cand, cslot = pending[free], slot[free]
        # one winner per free slot this round; the rest probe on
        _, first = np.unique(cslot, return_index=True)
        win = cand[first]
        tk[cslot[first]] = keys[win]
        tv[cslot[first]] = win
        placed = np.zeros(V, bool)
        placed[win] = True
        pending = pending[~placed[pending]]
        probe += 1
    return tk, tv, mask


def _find(keys: np.ndarray, fl, ijk) -> np.ndarray:
    """Index of each packed (fl, ijk) in the sorted unique ``keys``, -1 where absent."""
    kk = _pack_np(fl, ijk[:, 0], ijk[:, 1], ijk[:, 2])
    pos = np.minimum(np.searchsorted(keys, kk), len(keys) - 1)
    return np.where(keys[pos] == kk, pos, -1)


def build_cells(keys: np.ndarray, fl, ijk):
    """Lookup cells: every cell with at least one stored corner (so the zero-outside rule is
    continuous), as (cell_fl (M,), cell_ijk (M, 3), corner vertex ids (M, 8) int32, -1 where
    that corner is not stored), corner c = (c & 1, c >> 1 & 1, c >> 2 & 1)."""
    cand_ijk = (ijk[:, None, :].astype(np.int64) - _CORNERS[None]).reshape(-1, 3)
    cand_fl = np.repeat(fl.astype(np.int64), 8)
    ckeys, first = np.unique(_pack_np(cand_fl, cand_ijk[:, 0], cand_ijk[:, 1], cand_ijk[:, 2]), return_index=True)
    cfl, cijk = cand_fl[first], cand_ijk[first]
    ok = (cijk >= 0).all(1)
    cfl, cijk, ckeys = cfl[ok], cijk[ok], ckeys[ok]
    corners = np.stack([_find(keys, cfl, cijk + _CORNERS[c]) for c in range(8)], 1)
    return ckeys, cfl, cijk, corners.astype(np.int32)


def neighbour_table(keys: np.ndarray, fl, ijk, L: int) -> np.ndarray:
    """(V, 8) int32 neighbours of each vertex: -x, +x, -y, +y, -z, +z in its (frame, level),
    then the same vertex in frames k-1 and k+1; -1 where not stored."""
    cols = []
    for ax in range(3):
        for step in (-1, 1):
            nb = ijk.astype(np.int64).copy()
            nb[:, ax] += step
            cols.append(_find(keys, fl, nb))
    for step in (-L, L):
        cols.append(_find(keys, fl.astype(np.int64) + step, ijk))
    return np.stack(cols, 1).astype(np.int32)


# ---- the field -----------------------------------------------------------------------------

def _validate(options: dict) -> dict:
    """The field's options with defaults filled in, checked (a ValueError names the problem)."""
    unknown = set(options) - set(DEFAULTS)
    if unknown:
        raise ValueError(f"GridField: unknown option(s) {sorted(unknown)}; known: {sorted(DEFAULTS)}")
    opt = {**DEFAULTS, **options}
    try:
        cells = [float(h) for h in opt["cells"]]
    except (TypeError, ValueError):
        raise ValueError(f"GridField: cells must be a list of cell sizes in model units, "
                         f"got {opt['cells']!r}") from None
    if not cells or any(not (h > 0 and math.isfinite(h)) for h in cells):
        raise ValueError(f"GridField: cells must be positive cell sizes in model units, got {opt['cells']}")
    for name in ("smooth", "temporal", "decay"):
        if not float(opt[name]) >= 0:
            raise ValueError(f"GridField: {name} must be >= 0, got {opt[name]}")
    if not float(opt["gain"]) > 0:
        raise ValueError(f"GridField: gain must be > 0, got {opt['gain']}")
    if int(opt["reach"]) < 0 or int(opt["margin"]) < 0:
        raise ValueError(f"GridField: reach and margin must be >= 0, got {opt['reach']}, {opt['margin']}")
    return {"cells": cells, "reach": int(opt["reach"]), "margin": int(opt["margin"]),
            "smooth": float(opt["smooth"]), "temporal": float(opt["temporal"]),
            "decay": float(opt["decay"]), "gain": float(opt["gain"])}


class GridField(Field):
    """Sparse multi-level space-time grid field (see the module docstring)."""

    kind = "grid"

    def __init__(self, num_frames: int, origin, vertex_ijk, vertex_fl, n_ref: float, **options):
        self.options = _validate(options)
        self.cells = self.options["cells"]
        self.T = int(num_frames)
        self.L = len(self.cells)
        self.gain = self.options["gain"]
        self.origin = np.asarray(origin, np.float64).reshape(3)
        ijk = np.asarray(vertex_ijk, np.int64).reshape(-1, 3)
        fl = np.asarray(vertex_fl, np.int64).reshape(-1)
        if len(ijk) != len(fl) or len(fl) == 0:
            raise ValueError(f"GridField: vertex arrays disagree or are empty ({len(ijk)} vs {len(fl)})")
        if fl.min() < 0 or fl.max() >= self.T * self.L:
            raise ValueError(f"GridField: vertex frame/level ids outside 0..{self.T * self.L - 1}: "
                             "the state does not match this configuration")
        self.n_ref = float(n_ref)
        keys = _pack_np(fl, ijk[:, 0], ijk[:, 1], ijk[:, 2])
        if np.any(np.diff(keys) <= 0):
            order = np.argsort(keys)
            ijk, fl, keys = ijk[order], fl[order], keys[order]
            if np.any(np.diff(keys) <= 0):
                raise ValueError("GridField: duplicate vertices in the state")
        self.vertex_ijk, self.vertex_fl = ijk.astype(np.int32), fl.astype(np.int32)
        self.num_vertices = V = len(keys)
        ckeys, cfl, cijk, corners = build_cells(keys, fl, ijk)
        tk, tv, self.mask = build_hash(ckeys, cfl, cijk)
        self.num_cells = len(ckeys)
        self._keys = kernels.from_numpy(tk, dtype=ti.i64)
        self._vals = kernels.from_numpy(tv, dtype=ti.i32)
        self._cellv = kernels.from_numpy(corners, dtype=ti.i32)
        self._inv_cells = kernels.from_numpy(1.0 / np.asarray(self.cells))
        self.params = kernels.ndarray((6 * V,))  # zero flow at the start
        self.grads = kernels.ndarray((6 * V,))
        level = fl % self.L
        h = np.asarray(self.cells)
        n = max(self.n_ref, 1.0)
        nbr = neighbour_table(keys, fl, ijk, self.L)
        self.num_space_pairs = int((nbr[:, :6] >= 0).sum()) // 2
        self.num_time_pairs = int((nbr[:, 6:] >= 0).sum()) // 2
        self._nbr = kernels.from_numpy(nbr, dtype=ti.i32)
        self._inv_h2 = kernels.from_numpy(1.0 / h[level] ** 2 / n)
        self._dec_w = kernels.from_numpy(h[0] / h[level] / n)
        self._tape: list = []
        self._touched = (1 << 62, 0)
        self._pool: dict = {}
        self._used: dict = {}
        self._dummy = kernels.ndarray((1, 3))
        self._dummy_rows = kernels.ndarray((1, 2 * self.L), dtype=ti.i32)
        self._dummy_idx = kernels.ndarray((1,), dtype=ti.i32)
        self._tables: dict = {}  # segment tables by their contents
        self._static: dict = {}  # forward_segments(static=True): id(x) -> (x, rows beside x, stored segments)
        # the backward's per-thread partial gradients (CPU; see _make_backward) and the parameter
        # range of each frame's vertices (vertices are sorted by frame, then level, then cell)
        info = runtime.info()
        self.set_backward_runs(0 if info["arch"] == "cuda" else max(1, int(info["cpu_threads"])))
        self._frame_p = 6 * np.searchsorted(self.vertex_fl, np.arange(self.T + 1) * self.L)

    def set_backward_runs(self, runs: int) -> None:
        """How the backward scatters the parameter gradient: ``runs`` >= 1 runs of points, each
        adding into a buffer of its own (the CPU default: one per CPU thread), or 0 for atomic
        adds from every point at once (the CUDA default; correct on the CPU too, slower)."""
        runs = int(runs)
        if runs < 0:
            raise ValueError(f"GridField.set_backward_runs: runs must be >= 0, got {runs}")
        if getattr(self, "_dirty", (0, 0))[1] > 0:
            self.finish_backward()  # fold what the old buffers hold before replacing them
        self._chunks = runs
        self._part = kernels.ndarray((max(runs - 1, 1), 6 * self.num_vertices if runs > 1 else 1))
        self._dirty = (1 << 62, 0)  # parameter range [lo, hi) the buffers hold gradient in

    # ---- construction ----------------------------------------------------------------
    @classmethod
    def from_config(cls, config: dict, seed: int = 0, frames=None, state=None) -> "GridField":
        """Build from ``config()`` and either the observed ``frames`` (list of (N_i, 3) model
        units) or a saved ``state`` (field.npz arrays). ``seed`` is unused: the field starts at
        zero flow."""
        runtime.real()  # a clear error when runtime.init() has not been called
        opts = {k: v for k, v in config.items() if k not in ("kind", "num_frames")}
        if state is not None and "vertex_ijk" in state:
            for key in ("vertex_ijk", "vertex_fl", "origin", "n_ref"):
                if key not in state:
                    raise ValueError(f"GridField: the saved state lacks {key!r}")
            T = int(config.get("num_frames", 0))
            if T < 1:
                raise ValueError("GridField: the config lacks num_frames")
            return cls(T, state["origin"], state["vertex_ijk"], state["vertex_fl"], float(state["n_ref"]), **opts)
        if frames is None:
            raise ValueError("GridField: needs the observed frames (a fit) or a saved state (field.npz) to build")
        frames = [np.asarray(p, np.float64).reshape(-1, 3) for p in frames]
        if "num_frames" in config and int(config["num_frames"]) != len(frames):
            raise ValueError(f"GridField: config says {config['num_frames']} frames, {len(frames)} were given")
        o = _validate(opts)
        origin, ijk, fl = build_vertices(frames, o["cells"], o["reach"], o["margin"])
        n_ref = float(np.mean([len(p) for p in frames]))
        return cls(len(frames), origin, ijk, fl, n_ref, **opts)

    def config(self) -> dict:
        return {"kind": self.kind, "num_frames": self.T, **self.options}

    def state(self) -> dict:
        return {"params": self.params.to_numpy(), "vertex_ijk": self.vertex_ijk, "vertex_fl": self.vertex_fl,
                "origin": self.origin, "n_ref": np.array(self.n_ref)}

    def memory_bytes(self) -> int:
        """Device bytes held by the field's persistent arrays (params, grads, hash, priors)."""
        V, C = self.num_vertices, self.mask + 1
        real = 8 if runtime.info()["fp"] == 64 else 4
        part = 6 * V * real * max(self._chunks - 1, 0)  # the CPU backward's per-thread buffers
        return 2 * 6 * V * real + C * 12 + self.num_cells * 32 + V * (32 + 2 * real) + part

    # ---- time ------------------------------------------------------------------------
    def _frames_at(self, t: float):
        """(fl0, w0, fl1, w1): frame-level ids and weights of the two frames around time t."""
        if self.T == 1:
            return 0, 1.0, 0, 0.0
        s = (float(t) + 0.5) * (self.T - 1)
        s = min(max(s, 0.0), float(self.T - 1))  # times outside the sequence use its end frames
        k0 = int(math.floor(s + 1e-9))
        w = s - k0
        if w < 1e-9:  # an integer frame time (up to rounding): one frame
            w = 0.0
        if k0 >= self.T - 1:
            k0, w = self.T - 1, 0.0
        if w == 0.0:
            return k0 * self.L, 1.0, k0 * self.L, 0.0
        return k0 * self.L, 1.0 - w, (k0 + 1) * self.L, w

    # ---- the Field contract ----------------------------------------------------------
    def zero_grad(self) -> None:
        if self._dirty[1] > 0:  # the per-run buffers hold gradient: clear them too
            self.finish_backward()
        self.grads.fill(0)

    def reset_tape(self) -> None:
        self._tape = []
        self._touched = (1 << 62, 0)  # parameter range [lo, hi) the backwards since gave gradient
        for shape, used in self._used.items():
            self._pool.setdefault(shape, []).extend(used)
        self._used = {}

    def _take(self, shape, dtype=None):
        key = (shape, dtype)
        free = self._pool.get(key)
        b = free.pop() if free else kernels.ndarray(shape, dtype=dtype)
        self._used.setdefault(key, []).append(b)
        return b

    def _check(self, x, out, where):
        if len(x.shape) != 2 or x.shape[1] != 3 or tuple(out.shape) != tuple(x.shape):
            raise ValueError(f"GridField.{where}: needs x and out of the same (N, 3) shape, got {tuple(x.shape)}, "
                             f"{tuple(out.shape)}")

    def _table(self, segments, hints=None):
        """_make_forward's segment table (cached: the objective repeats the same batches)."""
        rows, first = [], 0
        for s_, (x_off, out_off, n, t, d) in enumerate(segments):
            fl0, w0, fl1, w1 = self._frames_at(t)
            rows.append((int(x_off), int(out_off), first, fl0, fl1, 0 if d > 0 else 3, 0,
                         hints[s_] if hints else -1, w0, w1))
            first += int(n)
        # the rows hold each segment's start; first is now the total
        return self._cached_table((tuple(rows), first), rows, first, 3)

    def _cached_table(self, key, rows, first, fl_col):
        """(seg (S, 8) i32, segw (S, 2) real, S, points, parameter range of the rows' frames) for
        table rows of 10 values (8 ints, then w0, w1; fl0 and fl1 in columns fl_col, fl_col + 1),
        cached under ``key``."""
        hit = self._tables.get(key)
        if hit is None:
            if len(self._tables) >= 1024:
                self._tables.clear()
            arr = np.array(rows, np.float64).reshape(-1, 10) if rows else np.zeros((1, 10))  # S = 0: unused
            frames = [(r[fl_col] // self.L, r[fl_col + 1] // self.L) for r in rows]
            p_range = (int(self._frame_p[min(min(f) for f in frames)]),
                       int(self._frame_p[max(max(f) for f in frames) + 1])) if rows else (0, 0)
            hit = self._tables[key] = (kernels.from_numpy(arr[:, :8].astype(np.int32), dtype=ti.i32),
                                       kernels.from_numpy(arr[:, 8:]), len(rows), first, p_range)
        return hit

    def _static_table(self, segments, known):
        """_make_forward_static's table (cached like _table): the segments grouped by x range and
        time, each group with its d = +1 and d = -1 out rows (a second segment of the same
        direction starts a new group)."""
        groups, index = [], {}
        for (x_off, out_off, n, t, d), k in zip(segments, known):
            h = 0 if d > 0 else 1
            g = index.get((int(x_off), int(n), float(t)))
            if g is None or groups[g][1 + h] >= 0:
                fl0, w0, fl1, w1 = self._frames_at(t)
                index[(int(x_off), int(n), float(t))] = g = len(groups)
                groups.append([int(x_off), -1, -1, int(n), fl0, fl1, int(bool(k)), 0, w0, w1])
            groups[g][1 + h] = int(out_off)
        first = 0
        for row in groups:  # column 3: the group's first point in the launch
            row[3], first = first, first + row[3]
        return self._cached_table(("static", tuple(tuple(r) for r in groups), first), groups, first, 4)

    def _static_rows(self, x, segments):
        """(rows array aligned with x, known flag per segment) for a static cloud, or None when a
        segment overlaps rows stored for another segment or other frames (then the call is run
        as for any cloud)."""
        st = self._static.get(id(x))
        if st is None or st[0] is not x:
            if len(self._static) >= 16:
                self._static.clear()
            st = self._static[id(x)] = (x, kernels.ndarray((max(int(x.shape[0]), 1), 2 * self.L), dtype=ti.i32), {})
        _, srows, done = st
        known, new = [], {}
        for x_off, _, n, t, _ in segments:
            fl0, _, fl1, _ = self._frames_at(t)
            if new.setdefault((x_off, n), (fl0, fl1)) != (fl0, fl1):
                return None  # one range at two times in one call
            have = done.get((x_off, n))
            if have is not None:
                if have != (fl0, fl1):
                    return None
                known.append(True)
                continue
            if any(a < x_off + n and x_off < a + m for a, m in done) or any(
                    (a, m) != (x_off, n) and a < x_off + n and x_off < a + m for a, _, m, _, _ in segments):
                return None
            known.append(False)
        return srows, known, done

    def _hints(self, like, segments):
        """(hint cloud, its rows, hint row per segment or -1, per-point index or None) for
        ``like`` (see Field.forward_segments), or None: a segment gets its hint when the static
        cloud holds rows for that range at the segment's frames."""
        cloud, offs = like[0], like[1]
        index = like[2] if len(like) > 2 else None
        if index is not None and (len(index.shape) != 1 or index.dtype != ti.i32 or index.shape[0] < max(
                (a + n for a, _, n, _, _ in segments), default=0)):
            raise ValueError(f"GridField.forward_segments: like's index must be an i32 ndarray with a row per "
                             f"x row, got {tuple(index.shape)} {index.dtype}")
        st = self._static.get(id(cloud))
        if st is None or st[0] is not cloud or len(offs) != len(segments):
            return None
        hints = []
        for (_, _, n, t, _), h in zip(segments, offs):
            fl0, _, fl1, _ = self._frames_at(t)
            if index is not None:  # h = (first row, size) of the range the indices point into
                h, n = (None, n) if h is None else (int(h[0]), int(h[1]))
            hints.append(int(h) if h is not None and h >= 0 and st[2].get((int(h), n)) == (fl0, fl1) else -1)
        return (cloud, st[1], hints, index) if any(h >= 0 for h in hints) else None

    def forward_segments(self, x, out, segments, save: bool = True, warped=None, static: bool = False,
                         like=None):
        """All segments in one launch (see Field.forward_segments). ``static``: the cell rows of
        each segment are stored beside x on its first evaluation and reused after (no hash
        probes, no tape copies). ``like``: the hints of Field.forward_segments; a point still
        in its hint point's cell takes that cell's stored row instead of probing."""
        for a, name in ((x, "x"), (out, "out")) + (((warped, "warped"),) if warped is not None else ()):
            if len(a.shape) != 2 or a.shape[1] != 3:
                raise ValueError(f"GridField.forward_segments: {name} must be (R, 3), got {tuple(a.shape)}")
        if warped is not None and tuple(warped.shape) != tuple(out.shape):
            raise ValueError(f"GridField.forward_segments: warped {tuple(warped.shape)} must match out "
                             f"{tuple(out.shape)}")
        for x_off, out_off, n, t, d in segments:
            if n < 0 or x_off < 0 or out_off < 0 or x_off + n > x.shape[0] or out_off + n > out.shape[0]:
                raise ValueError(f"GridField.forward_segments: segment ({x_off}, {out_off}, {n}) outside x "
                                 f"{tuple(x.shape)} or out {tuple(out.shape)}")
        sr = self._static_rows(x, segments) if static else None
        hi = self._hints(like, segments) if (like is not None and sr is None) else None
        o = self.origin
        if sr is not None:  # both directions of one range in one pass, rows beside x
            seg, segw, S, N, p_range = self._static_table(segments, sr[1])
            xs, rows = x, sr[0]
            if S:
                _make_forward_static(self.L, warped is not None)(
                    x, out, self.params, self._keys, self._vals, self._cellv, self._inv_cells, rows,
                    warped if warped is not None else self._dummy, seg, segw, S, N,
                    float(o[0]), float(o[1]), float(o[2]), self.mask, self.gain)
        else:
            seg, segw, S, N, p_range = self._table(segments, hi[2] if hi else None)
            cap = 1 << max(4, (N - 1).bit_length())  # tape buffers in a few sizes, reused across steps
            xs = self._take((cap, 3)) if save else self._dummy
            rows = self._take((cap, 2 * self.L), ti.i32) if save else self._dummy_rows
            if S:
                indexed = hi is not None and hi[3] is not None
                _make_forward(bool(save), self.L, warped is not None, hi is not None, indexed)(
                    x, out, self.params, self._keys, self._vals, self._cellv, self._inv_cells, xs, rows,
                    warped if warped is not None else self._dummy, seg,
                    hi[0] if hi else self._dummy, hi[1] if hi else self._dummy_rows,
                    hi[3] if indexed else self._dummy_idx, segw, S, N,
                    float(o[0]), float(o[1]), float(o[2]), self.mask, self.gain)
        if sr is not None:
            for (x_off, _, n, t, _), k in zip(segments, sr[1]):
                if not k:
                    fl0, _, fl1, _ = self._frames_at(t)
                    sr[2][(x_off, n)] = (fl0, fl1)
        if not save:
            return None
        self._tape.append((xs, rows, seg, segw, S, N, sr is not None, p_range,
                           max((a + n for a, _, n, _, _ in segments), default=0),
                           max((b + n for _, b, n, _, _ in segments), default=0)))
        return len(self._tape) - 1

    def forward(self, x, t: float, d: float, out, save: bool = True, warped=None):
        self._check(x, out, "forward")
        if warped is not None:
            self._check(x, warped, "forward")
        return self.forward_segments(x, out, [(0, 0, int(x.shape[0]), t, d)], save, warped)

    def backward_segments(self, handle, grad_out, grad_x=None, through: bool = False) -> None:
        if handle is None or not 0 <= handle < len(self._tape):
            raise ValueError(f"GridField.backward: unknown tape handle {handle} (reset_tape() forgets them)")
        xs, rows, seg, segw, S, N, static, p_range, x_rows, out_rows = self._tape[handle]
        if len(grad_out.shape) != 2 or grad_out.shape[1] != 3 or grad_out.shape[0] < out_rows:
            raise ValueError(f"GridField.backward: grad_out has shape {tuple(grad_out.shape)}, the saved "
                             f"evaluation needs ({out_rows}, 3)")
        if grad_x is not None and (len(grad_x.shape) != 2 or grad_x.shape[1] != 3 or grad_x.shape[0] < x_rows):
            raise ValueError(f"GridField.backward: grad_x has shape {tuple(grad_x.shape)}, expected ({x_rows}, 3)")
        if S == 0 or N == 0:
            return
        o = self.origin
        _make_backward(self.L, self._chunks, static)(
            xs, rows, grad_out, self.params, self.grads, self._part,
            grad_x if grad_x is not None else self._dummy, int(grad_x is not None), int(bool(through)),
            self._cellv, self._inv_cells, seg, segw, S, N, float(o[0]), float(o[1]), float(o[2]), self.gain)
        lo, hi = self._touched
        self._touched = (min(lo, p_range[0]), max(hi, p_range[1]))
        if self._chunks > 1:  # part now holds gradient in this range: fold it in finish_backward
            lo, hi = self._dirty
            self._dirty = (min(lo, p_range[0]), max(hi, p_range[1]))

    def backward(self, handle, grad_out, grad_x=None, through: bool = False) -> None:
        if handle is not None and 0 <= handle < len(self._tape):
            n = self._tape[handle][5]
            if tuple(grad_out.shape) != (n, 3):
                raise ValueError(f"GridField.backward: grad_out has shape {tuple(grad_out.shape)}, the saved "
                                 f"evaluation ({n}, 3)")
            if grad_x is not None and tuple(grad_x.shape) != (n, 3):
                raise ValueError(f"GridField.backward: grad_x has shape {tuple(grad_x.shape)}, expected ({n}, 3)")
        self.backward_segments(handle, grad_out, grad_x, through)

    def finish_backward(self, with_prior: bool = False) -> float:
        """Fold the CPU backward's per-run buffers into ``grads`` (over the parameters of the
        frames touched since the last fold) and zero them. ``with_prior``: also add the gradient
        of the priors of the frames the evaluations since ``reset_tape`` touched (the objective's
        window: ``touched_params``) and return their value (one pass over their vertices for
        both). The other frames' parameters get no gradient, so a step costs work over its
        window's vertices, not over the sequence's."""
        o = self.options
        lo, hi = self._dirty
        t_lo, t_hi = self._touched
        if with_prior and t_hi > t_lo and (o["smooth"] != 0 or o["temporal"] != 0 or o["decay"] != 0):
            # the folded range lies inside the touched one: both come from the same evaluations
            value = self._prior(o["smooth"], o["temporal"], o["decay"], fold=hi > lo, p_range=(t_lo, t_hi))
            self._dirty = (1 << 62, 0)
            return value
        if hi > lo:
            _make_fold(self._chunks)(self._part, self.grads, lo, hi)
        self._dirty = (1 << 62, 0)
        return 0.0

    def touched_params(self) -> tuple:
        """[lo, hi): the parameters (whole frames) the evaluations since ``reset_tape`` touched,
        the only ones a step's backward and priors give gradient (empty: (0, 0))."""
        lo, hi = self._touched
        return (int(lo), int(hi)) if hi > lo else (0, 0)

    def _prior(self, w_s, w_t, w_d, fold: bool = False, p_range=None) -> float:
        n = max(self.n_ref, 1.0)
        bufs = self._chunks - 1 if fold and self._chunks > 1 else 0
        lo, hi = p_range if p_range is not None else (0, 6 * self.num_vertices)
        return float(_make_prior(bufs)(self._nbr, self._inv_h2, self._dec_w, self.params, self.grads, self._part,
                                       lo // 6, hi // 6, w_s, w_t / n, w_d, self.gain * self.gain))

    def regularizer(self) -> float:
        """The priors of every frame (value; gradient added into grads)."""
        o = self.options
        if o["smooth"] == 0 and o["temporal"] == 0 and o["decay"] == 0:
            return 0.0
        return self._prior(o["smooth"], o["temporal"], o["decay"])

    # ---- for tests and tools -----------------------------------------------------------
    def regularizer_terms(self) -> dict:
        """Each prior's value separately (adds their gradients into grads, like regularizer)."""
        o = self.options
        return {"smooth": self._prior(o["smooth"], 0.0, 0.0), "temporal": self._prior(0.0, o["temporal"], 0.0),
                "decay": self._prior(0.0, 0.0, o["decay"])}
