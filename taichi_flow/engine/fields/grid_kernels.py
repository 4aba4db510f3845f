"""The grid field's Taichi kernels: forward (general and static-cloud), backward, the fold of
the CPU backward's per-thread buffers, and the priors (see ``grid.py`` for the field's maths).

Segment tables. A batched launch evaluates S segments, each a row range of one array at its
own time and direction; its table is an (S, 8) int32 array (plus an (S, 2) real array of the
two frames' weights w0, w1) with these columns:

* the general forward/backward (``SEG_*``): x row offset, out row offset, first tape row,
  frame-level ids fl0 and fl1, parameter offset of the direction (0 for d = +1, 3 for d = -1),
  unused, hint row (-1 none);
* a static cloud's forward/backward (``STATIC_*``): x row offset, out row for d = +1 (-1 none),
  out row for d = -1 (-1 none), first launch row, fl0, fl1, known (the cell rows are already
  stored beside x), unused.
"""

import functools

import taichi as ti

from taichi_flow.engine import kernels, launch
from taichi_flow.engine.fields.grid_layout import COORD_MAX, EMPTY

# columns of the general segment table
SEG_X, SEG_OUT, SEG_FIRST, SEG_FL0, SEG_FL1, SEG_DOFS, SEG_HINT = 0, 1, 2, 3, 4, 5, 7
# columns of a static cloud's segment table
STATIC_X, STATIC_OUT_P, STATIC_OUT_M, STATIC_FIRST, STATIC_FL0, STATIC_FL1, STATIC_KNOWN = 0, 1, 2, 3, 4, 5, 6
SEG_COLUMNS = 8


@ti.func
def _lookup(keys: ti.template(), vals: ti.template(), mask, fl, i, j, k):
    """Row of cell (fl, i, j, k) in the cell table, or -1 when no corner of it is stored."""
    res = -1
    if 0 <= i < COORD_MAX and 0 <= j < COORD_MAX and 0 <= k < COORD_MAX:
        key = ((ti.cast(fl, ti.i64) * COORD_MAX + i) * COORD_MAX + j) * COORD_MAX + k
        h = (
            (ti.cast(i, ti.u32) * ti.u32(73856093))
            ^ (ti.cast(j, ti.u32) * ti.u32(19349663))
            ^ (ti.cast(k, ti.u32) * ti.u32(83492791))
            ^ (ti.cast(fl, ti.u32) * ti.u32(40503))
        )
        h ^= h >> ti.u32(16)
        h *= ti.u32(0x45D9F3B)
        h ^= h >> ti.u32(16)
        s = ti.cast(h & ti.cast(mask, ti.u32), ti.i32)
        while True:
            kk = keys[s]
            if kk == key:
                res = vals[s]
                break
            if kk == EMPTY:
                break
            s = (s + 1) & mask
    return res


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
def _corner_factors(f, c: ti.template()):
    """The three 1-D factors of corner c's trilinear weight at f (in cell units), and their
    derivatives' signs: corner c = (c & 1, c >> 1 & 1, c >> 2 & 1) of the cell; the weight is
    e[0] e[1] e[2], and d e[a] / d f[a] = s[a]. The forward and the backward share it."""
    a0, a1, a2 = ti.static(c & 1, (c >> 1) & 1, (c >> 2) & 1)
    e = ti.Vector([f[0] if a0 else 1.0 - f[0], f[1] if a1 else 1.0 - f[1], f[2] if a2 else 1.0 - f[2]])
    sg = ti.Vector([1.0 if a0 else -1.0, 1.0 if a1 else -1.0, 1.0 if a2 else -1.0])
    return e, sg


@ti.func
def _cell_sum(r, f, ws, cellv: ti.template(), params: ti.template(), dofs, K: ti.template()):
    """ws * the trilinear interpolation at f (in cell units) of parameters [dofs, dofs + K) of
    the corners of cell row r (a corner not stored adds nothing): one level and frame of f."""
    acc = ti.Vector([0.0] * K)
    for c in ti.static(range(8)):
        e, _ = _corner_factors(f, c)
        wt = e[0] * e[1] * e[2]
        v = cellv[r, c]
        if ti.static(K == 3):
            # branch-free: a missing corner reads vertex 0 with weight 0 (the branch is
            # unpredictable where cells lose corners); the static pass (K = 6) keeps the branch,
            # which is faster there (docs/history.md, s5)
            p = ti.max(v, 0) * 6 + dofs
            acc += (wt * ti.cast(v >= 0, float)) * ti.Vector([params[p + k] for k in ti.static(range(K))])
        else:
            if v >= 0:
                p = v * 6 + dofs
                acc += wt * ti.Vector([params[p + k] for k in ti.static(range(K))])
    return ws * acc


@functools.lru_cache(maxsize=None)
def make_forward(save: bool, L: int, warp: bool, hinted: bool = False, indexed: bool = False):
    """The forward kernel over S segments (one launch): segment s evaluates f at rows
    [x_off, x_off + n) of x into the same number of rows of out from out_off, at its own
    frames (fl0, w0, fl1, w1) and direction (dofs); with ``warp`` also warped = x + f. With
    ``save`` it writes the tape in the same launch, compactly (tape row q = the segment's first
    row + i): the query point (N, 3) and the cell-table row found at every level and frame
    (N, 2L), -1 where none, so that the backward needs no hash probes (a static cloud has its
    own kernel, make_forward_static). ``hinted``: a segment with hint row h >= 0 (SEG_HINT) has
    points that are displaced copies of the static cloud's hx[h + i], at the frames whose cell
    rows hrows holds for it: where a point is still in that point's cell, its row is taken
    from there instead of probing. ``indexed``: the hint point of x row n is hx[h + hidx[n]]
    instead (none where hidx[n] < 0): a point near, not displaced from, a static cloud's."""

    @launch.fast
    @ti.kernel
    def _forward(
        x: ti.types.ndarray(ndim=2),  # (Rx, 3) real, model units
        out: ti.types.ndarray(ndim=2),  # (Ro, 3) real, model units per frame
        params: ti.types.ndarray(ndim=1),  # (6 V,) real
        keys: ti.types.ndarray(ndim=1),  # (C,) i64 hash keys of cells, -1 empty
        vals: ti.types.ndarray(ndim=1),  # (C,) i32 row in cellv
        cellv: ti.types.ndarray(ndim=2),  # (M, 8) i32 corner vertex ids, -1 not stored
        inv_cells: ti.types.ndarray(ndim=1),  # (L,) real, 1 / cell size
        xs: ti.types.ndarray(ndim=2),  # (N, 3) real: out, the saved queries (save)
        rows: ti.types.ndarray(ndim=2),  # (N, 2L) i32: out, the saved cell rows (save)
        warped: ti.types.ndarray(ndim=2),  # (Ro, 3) real: out, x + f (warp)
        seg: ti.types.ndarray(ndim=2),  # (S, 8) i32: SEG_* columns
        hx: ti.types.ndarray(ndim=2),  # (Rh, 3) real: the static cloud of the hints (hinted)
        hrows: ti.types.ndarray(ndim=2),  # (Rh, 2L) i32: its stored cell rows (hinted)
        hidx: ti.types.ndarray(ndim=1),  # (Rx,) i32: hint point per x row (indexed)
        segw: ti.types.ndarray(ndim=2),  # (S, 2) real: w0, w1
        S: ti.i32,
        N: ti.i32,
        o0: float,
        o1: float,
        o2: float,  # grid origin, model units
        mask: ti.i32,
        gain: float,
    ):
        for q in range(N):
            sg, i = kernels.segment_of(q, seg, S, SEG_FIRST)
            n = seg[sg, SEG_X] + i
            no = seg[sg, SEG_OUT] + i
            fl0, fl1, dofs = seg[sg, SEG_FL0], seg[sg, SEG_FL1], seg[sg, SEG_DOFS]
            w0, w1 = segw[sg, 0], segw[sg, 1]
            hint = -1
            if ti.static(hinted):
                if seg[sg, SEG_HINT] >= 0:
                    if ti.static(indexed):
                        j = hidx[n]
                        if j >= 0:
                            hint = seg[sg, SEG_HINT] + j
                    else:
                        hint = seg[sg, SEG_HINT] + i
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
                        same = (
                            ti.cast(bh, ti.i32)[0] == bi[0]
                            and ti.cast(bh, ti.i32)[1] == bi[1]
                            and ti.cast(bh, ti.i32)[2] == bi[2]
                        )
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
def make_forward_static(L: int, warp: bool):
    """The forward over a static cloud (one launch): entry s of the table evaluates rows
    [x_off, x_off + n) of x at its frames (fl0, w0, fl1, w1) in up to two directions, into the
    out rows from out_p (d = +1) and out_m (d = -1), -1 for a direction not asked for: the cell
    rows and weights are found once for both, and a vertex's 6 parameters (both directions)
    are adjacent. A known entry reads its cell rows from ``rows`` (beside x: row n for x[n]),
    the others probe and store them. No copy of x is saved: the tape is x itself."""

    @launch.fast
    @ti.kernel
    def _forward_static(
        x: ti.types.ndarray(ndim=2),  # (Rx, 3) real, model units
        out: ti.types.ndarray(ndim=2),  # (Ro, 3) real, model units per frame
        params: ti.types.ndarray(ndim=1),
        keys: ti.types.ndarray(ndim=1),
        vals: ti.types.ndarray(ndim=1),
        cellv: ti.types.ndarray(ndim=2),
        inv_cells: ti.types.ndarray(ndim=1),
        rows: ti.types.ndarray(ndim=2),  # (Rx, 2L) i32: the cell rows beside x
        warped: ti.types.ndarray(ndim=2),  # (Ro, 3) real: out, x + f (warp)
        seg: ti.types.ndarray(ndim=2),  # (S, 8) i32: STATIC_* columns
        segw: ti.types.ndarray(ndim=2),  # (S, 2) real: w0, w1
        S: ti.i32,
        N: ti.i32,
        o0: float,
        o1: float,
        o2: float,
        mask: ti.i32,
        gain: float,
    ):
        for q in range(N):
            sg, i = kernels.segment_of(q, seg, S, STATIC_FIRST)
            n = seg[sg, STATIC_X] + i
            fl0, fl1, known = seg[sg, STATIC_FL0], seg[sg, STATIC_FL1], seg[sg, STATIC_KNOWN]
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
                ro = seg[sg, STATIC_OUT_P + h]
                if ro >= 0:
                    for k in ti.static(range(3)):
                        fk = gain * (acc_p[k] if h == 0 else acc_m[k])
                        out[ro + i, k] = fk
                        if ti.static(warp):
                            warped[ro + i, k] = xn[k] + fk

    return _forward_static


@ti.func
def _backward_point(
    q,
    x: ti.template(),
    rows: ti.template(),
    g_out: ti.template(),
    params: ti.template(),
    grads: ti.template(),
    part: ti.template(),
    ch,
    grad_x: ti.template(),
    want_x,
    through,
    cellv: ti.template(),
    inv_cells: ti.template(),
    seg: ti.template(),
    segw: ti.template(),
    S,
    o0,
    o1,
    o2,
    gain,
    L: ti.template(),
    atomic: ti.template(),
    static: ti.template(),
):
    """The backward of tape row q (query x[q], cell rows rows[q]; its segment gives the rows of
    g_out and grad_x): the parameter gradient goes into ``grads`` with atomic adds (``atomic``)
    or, for run ``ch``, with plain adds into ``grads`` (ch = 0) or ``part[ch - 1]``; grad_x +=
    the gradient with respect to the point when want_x (plus g_out itself when ``through``: the
    identity path of x + f(x)). ``static``: a static cloud's evaluation (make_forward_static's
    table: the tape is the cloud and its rows, row nx, and a point has up to two out rows, d = +1
    and d = -1, whose 6 parameters per vertex are adjacent: both directions in one pass)."""
    K = ti.static(6 if static else 3)  # parameters per vertex this point's outputs touch
    col_first = ti.static(STATIC_FIRST if static else SEG_FIRST)
    col_x = ti.static(STATIC_X if static else SEG_X)
    sg, i = kernels.segment_of(q, seg, S, col_first)
    nx = seg[sg, col_x] + i
    tq = nx if ti.static(static) else q
    w0, w1 = segw[sg, 0], segw[sg, 1]
    g_own = ti.Vector([0.0] * K)  # dC/d out, per out row
    dofs = 0
    if ti.static(static):
        for h in ti.static(range(2)):
            ro = seg[sg, STATIC_OUT_P + h]
            if ro >= 0:
                for k in ti.static(range(3)):
                    g_own[3 * h + k] = g_out[ro + i, k]
    else:
        dofs = seg[sg, SEG_DOFS]
        for k in ti.static(range(3)):
            g_own[k] = g_out[seg[sg, SEG_OUT] + i, k]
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
                    e, sgn = _corner_factors(f, c)
                    e0, e1, e2 = e[0], e[1], e[2]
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
                            gx += ws * dot * ih * ti.Vector([sgn[0] * e1 * e2, e0 * sgn[1] * e2, e0 * e1 * sgn[2]])
    if want_x:
        if through:
            for h in ti.static(range(K // 3)):
                gx += ti.Vector([g_own[3 * h + k] for k in ti.static(range(3))])
        for k in ti.static(range(3)):
            grad_x[nx, k] += gx[k]


@functools.lru_cache(maxsize=None)
def make_backward(L: int, chunks: int, static: bool = False):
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
    def _backward(
        x: ti.types.ndarray(ndim=2),  # (N, 3) real, the saved query points
        rows: ti.types.ndarray(ndim=2),  # (N, 2L) i32, the saved cell rows
        g_out: ti.types.ndarray(ndim=2),  # (Ro, 3) real, dC/d out (the forward's out rows)
        params: ti.types.ndarray(ndim=1),
        grads: ti.types.ndarray(ndim=1),  # (6 V,)
        part: ti.types.ndarray(ndim=2),  # (chunks - 1, 6 V) real, zero between calls (CPU)
        grad_x: ti.types.ndarray(ndim=2),  # (Rx, 3) real, ADDED into when want_x (x's rows)
        want_x: ti.i32,
        through: ti.i32,
        cellv: ti.types.ndarray(ndim=2),
        inv_cells: ti.types.ndarray(ndim=1),
        seg: ti.types.ndarray(ndim=2),
        segw: ti.types.ndarray(ndim=2),
        S: ti.i32,
        N: ti.i32,
        o0: float,
        o1: float,
        o2: float,
        gain: float,
    ):
        if ti.static(chunks == 0):
            for q in range(N):
                _backward_point(
                    q,
                    x,
                    rows,
                    g_out,
                    params,
                    grads,
                    part,
                    0,
                    grad_x,
                    want_x,
                    through,
                    cellv,
                    inv_cells,
                    seg,
                    segw,
                    S,
                    o0,
                    o1,
                    o2,
                    gain,
                    L,
                    True,
                    static,
                )
        else:
            per = (N + chunks - 1) // chunks
            for ch, lane in ti.ndrange(chunks, kernels.CPU_TASK_ITEMS):  # one task per run
                if lane == 0:
                    for q in range(ch * per, ti.min(ch * per + per, N)):
                        _backward_point(
                            q,
                            x,
                            rows,
                            g_out,
                            params,
                            grads,
                            part,
                            ch,
                            grad_x,
                            want_x,
                            through,
                            cellv,
                            inv_cells,
                            seg,
                            segw,
                            S,
                            o0,
                            o1,
                            o2,
                            gain,
                            L,
                            False,
                            static,
                        )

    return _backward


@functools.lru_cache(maxsize=None)
def make_fold(chunks: int):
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
def make_prior(bufs: int):
    """The kernel of the three priors (module docstring): returns their value and adds their
    gradient into grads; with ``bufs`` > 0 it also folds the CPU backward's per-run buffers
    part[:bufs] into grads and zeroes them (``finish_backward(with_prior=True)``: one pass over
    the vertices instead of two)."""

    @launch.fast
    @ti.kernel
    def _prior(
        nbr: ti.types.ndarray(ndim=2),  # (V, 8) i32: -x +x -y +y -z +z neighbours, frame k-1, k+1; -1 none
        inv_h2: ti.types.ndarray(ndim=1),  # (V,) real: 1 / (h_l^2 n_ref) of the vertex's level
        dec_w: ti.types.ndarray(ndim=1),  # (V,) real: (h_0 / h_l) / n_ref
        params: ti.types.ndarray(ndim=1),
        grads: ti.types.ndarray(ndim=1),  # (6 V,)
        part: ti.types.ndarray(ndim=2),  # (>= bufs, 6 V) real: the per-run buffers (bufs > 0)
        v_lo: ti.i32,
        v_hi: ti.i32,  # the vertices of whole frames: the priors of those frames
        w_s: float,
        w_t: float,
        w_d: float,
        gain2: float,
    ) -> float:
        """Gathered per vertex (each edge is seen from both ends: half its value each, the full
        gradient at each end), so no atomics are needed. Over the vertices [v_lo, v_hi) of whole
        frames: a temporal edge to a frame outside is left out (spatial edges stay in a frame).
        Every load comes before the stores (interleaved stores and loads are slow in a parallel
        CPU loop: benchmarks/store_order.py; docs/history.md, s4)."""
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
