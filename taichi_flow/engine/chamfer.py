"""Hashed sparse grid: exact truncated nearest neighbours and the truncated Chamfer loss.

Why a grid: every pair with squared distance >= tau contributes exactly 0 to the loss (value
and gradient, docs/objective.md §2.2, §9), so the nearest neighbour is only needed within radius
r = sqrt(tau). With cells of side h >= r, any point within r of a query lies in the query's
cell or one of its 26 neighbours: a 27-cell search is exact. (More generally, with side
h >= r / s, ``cells_per_radius = s``, a search of the (2s + 1)^3 cells around it is exact.)

Layout (all Taichi ndarrays owned by a ``PointGrid``; no dense bounding-box arrays, so any
coordinate range works):

- each point's integer cell ``floor(p / h)`` is computed in 64-bit integers and hashed
  (64-bit multiply-xor, then Fibonacci multiply-shift) into one of ``T`` buckets, ``T`` the
  power of two >= 2 N (at least 64);
- a counting sort (each point's bucket and rank in it, an exclusive prefix sum over the
  buckets, a scatter) stores the points bucket by bucket: ``start`` (T + 1,) i32 offsets,
  ``spts`` (N, 3) real sorted coordinates, ``sidx`` (N,) i32 original indices. Build is
  O(N + T) = O(N). One sort (``_sort``) builds every grid: a ``PointGrid``'s (one cloud) and
  the warped clouds' inside the ``ChamferBatch`` kernel (several clouds, each in its own rows
  and buckets); it runs as one serial pass per cloud on the CPU for small clouds (a parallel
  pass costs a thread-pool wake-up, more than such a sort), else as parallel passes.

``truncated_chamfer`` is a ``ChamferBatch`` of one pair: one Chamfer kernel serves both.

Hash collisions put points of several cells in one bucket. They cost time only: a query scans
the buckets of its neighbour cells and takes the nearest of every point it sees, and every
point within r is among them, so the answer stays exact. Neighbour cells are visited nearest
first (its own cell first); a cell whose box is farther than the best distance found so far is
skipped, and the search stops at the first cell that cannot be nearer.

Results of ``nearest``: squared distance and index of the nearest point with d2 < radius2
(strict); where none exists, ``idx = -1`` and ``d2 = radius2``. Among points at exactly equal
distance the smallest index wins, so results do not depend on thread order.

Float safety: cells are h = (r / s) * (1 + 1e-3) wide and the cell-skip test keeps a margin of
1e-3 h, which absorbs float32 rounding of coordinates up to about ±5,000 model units (far
beyond tabletop ±50 or LiDAR ±100 m); in float64 the limit is astronomically large.
Coordinates must be finite (a NaN point is never anyone's neighbour; a NaN query finds none).
"""

import math

import numpy as np
import taichi as ti

from taichi_flow.engine import kernels, launch, runtime

# 64-bit odd mixing constants (splitmix64 / Fibonacci hashing).
_K1 = 0x9E3779B97F4A7C15
_K2 = 0xC2B2AE3D27D4EB4F
_K3 = 0x165667B19E3779F9
_GOLD = 0xBF58476D1CE4E5B9
_CELL_GROW = 1.0 + 1e-3  # cell side = r * this (float rounding margin for the 27-cell search)
_SKIP_SLACK = 1e-3  # cell-skip margin, in units of the cell side
_MIN_BUCKETS = 64
# Cells per truncation radius: 1 = cells of side r and a 27-cell search (fastest at the
# tabletop density of ~6,000 points per frame); 2 = side r / 2 and a 125-cell search that
# stops early (faster for dense clouds, ~50,000 points per frame). See bench_chamfer.py.
CELLS_PER_RADIUS = 1
# An objective's stack takes finer cells where its clouds are dense at its radius
# (``cells_per_radius_for``): the fewest cells per radius s (at most MAX_CELLS_PER_RADIUS) at which
# a point's cell of side r / s holds, on average over the points, at most DENSE_CELL points,
# counting surfaces (r / s cells hold about 1 / s^2 of an r cell's points). A LiDAR sweep holds
# 190-800 at radii 1.4-2.9 m, where s = 2-3 take 25-35 % off a step; a tabletop frame of 6,000
# points ~60 at 4 cm (s = 1). The answers are the same at any s (an exact search).
DENSE_CELL, MAX_CELLS_PER_RADIUS = 100.0, 3
_SCAN_BLOCK = _MIN_BUCKETS  # buckets per block of the parallel prefix sum (divides every T)


# Clouds up to this many points (a batch's: all its warped clouds together) are sorted by serial
# passes on the CPU, where a parallel pass costs a thread-pool wake-up (benchmarks/thread_pool.py);
# on CUDA and for larger clouds the sort runs as parallel passes.
SERIAL_BUILD_MAX = 1 << 16


def _serial_build(n: int, build: str = "auto") -> bool:
    """Whether a sort of n points runs as serial passes: ``build`` "serial" / "parallel", or
    "auto": serial on the CPU paths for n <= SERIAL_BUILD_MAX (``runtime.gpu_paths()``: the
    parallel passes are the GPU's, and run on the CPU too when those paths are asked for)."""
    if build not in BUILDS:
        raise ValueError(f"build must be one of {', '.join(BUILDS)}, not {build!r}")
    if build != "auto":
        return build == "serial"
    return not runtime.gpu_paths() and n <= SERIAL_BUILD_MAX


BUILDS = ("auto", "serial", "parallel")


def cells_per_radius_for(clouds, radius2: float, dense: float = DENSE_CELL, most: int = MAX_CELLS_PER_RADIUS) -> int:
    """The cells per radius of a stack of ``clouds`` ((N, 3) model units) searched within
    sqrt(radius2): the least s <= ``most`` with occupancy / s^2 <= ``dense``, where the occupancy
    is the largest cloud's point-weighted mean count of points in a point's own cell of side r
    (what a query's first cell costs)."""
    sizes = [len(c) for c in clouds]
    if not sizes or max(sizes) == 0:
        return 1
    p = np.asarray(clouds[int(np.argmax(sizes))], np.float64).reshape(-1, 3)
    p = p[np.isfinite(p).all(1)]
    if len(p) == 0:
        return 1
    _, n = np.unique(np.floor(p / math.sqrt(radius2)).astype(np.int64), axis=0, return_counts=True)
    occupancy = float((n.astype(np.float64) ** 2).sum() / len(p))
    return next((s for s in range(1, most) if occupancy / s**2 <= dense), most)


# How the Y -> X direction's gradient reaches its rows (several targets may share a nearest
# warped point): "atomic" adds from every query at once (the GPU's; the order of the adds, and
# so the float rounding, changes from run to run), "fold": each query writes its term to a
# buffer of its own and one pass per pair adds them in query order (the CPU's default: the
# result is the same bit for bit on every run and every thread count).
SCATTERS = ("auto", "atomic", "fold")


def _scatter(scatter: str) -> str:
    if scatter not in SCATTERS:
        raise ValueError(f"scatter must be one of {', '.join(SCATTERS)}, not {scatter!r}")
    if scatter != "auto":
        return scatter
    return "atomic" if runtime.gpu_paths() else "fold"


def _next_pow2(n: int) -> int:
    return 1 << max(0, int(n - 1).bit_length())


# ---------------------------------------------------------------------------------------------
# Taichi functions shared by the build, the query and the Chamfer kernels
# ---------------------------------------------------------------------------------------------


@ti.func
def _cell(x, inv_h):
    """Integer cell (i64) of one coordinate."""
    return ti.cast(ti.floor(x * inv_h), ti.i64)


@ti.func
def _bucket(cx, cy, cz, shift):
    """Bucket index in [0, 2^(64 - shift)) of the cell (cx, cy, cz), all i64."""
    return _mix(
        (ti.cast(cx, ti.u64) * ti.u64(_K1)) ^ (ti.cast(cy, ti.u64) * ti.u64(_K2)) ^ (ti.cast(cz, ti.u64) * ti.u64(_K3)),
        shift,
    )


@ti.func
def _mix(u, shift):
    """The bucket of a cell from the xor of its coordinates' products with _K1, _K2, _K3 (u64)."""
    u ^= u >> ti.u64(31)
    u *= ti.u64(_GOLD)
    return ti.cast(u >> ti.cast(shift, ti.u64), ti.i32)


@ti.func
def _cell_gaps(q0, q1, q2, h, inv_h):
    """q's cell (i64) and the distances from q to its cell's low and high faces per axis, minus a
    margin so that rounding never skips a cell holding a closer point."""
    cx = _cell(q0, inv_h)
    cy = _cell(q1, inv_h)
    cz = _cell(q2, inv_h)
    slack = _SKIP_SLACK * h
    lo = ti.Vector(
        [
            ti.max(q0 - ti.cast(cx, float) * h - slack, 0.0),
            ti.max(q1 - ti.cast(cy, float) * h - slack, 0.0),
            ti.max(q2 - ti.cast(cz, float) * h - slack, 0.0),
        ]
    )
    hi = ti.Vector(
        [
            ti.max(ti.cast(cx + 1, float) * h - q0 - slack, 0.0),
            ti.max(ti.cast(cy + 1, float) * h - q1 - slack, 0.0),
            ti.max(ti.cast(cz + 1, float) * h - q2 - slack, 0.0),
        ]
    )
    return cx, cy, cz, lo, hi


@ti.func
def _scan(j0, j1, q0, q1, q2, best, bj, bi, spts: ti.template(), sidx: ti.template()):
    """The nearest of (best, bj, bi) and the points in rows [j0, j1) of spts (d2 <= best; among
    equal distances the smallest original index wins)."""
    for j in range(j0, j1):
        e0 = spts[j, 0] - q0
        e1 = spts[j, 1] - q1
        e2 = spts[j, 2] - q2
        d2 = e0 * e0 + e1 * e1 + e2 * e2
        if d2 <= best:
            i = sidx[j]
            if d2 < best or (i < bi):
                best = d2
                bj = j
                bi = i
    return best, bj, bi


@ti.func
def _search(
    q0,
    q1,
    q2,
    best0,
    spts: ti.template(),
    sidx: ti.template(),
    start: ti.template(),
    offs: ti.template(),
    h,
    inv_h,
    shift,
    boff,
):
    """Nearest point to q with d2 < best0 -> (d2, sorted position j, original index).

    (best0, -1, -1) when there is none. spts (N, 3) sorted points, sidx (N,) original
    indices, start (T + 1,) bucket offsets, offs (K, 4) i32 neighbour-cell offsets
    (dx, dy, dz, key) sorted by key = the least possible squared gap in cells; h, inv_h the
    cell side and its inverse; boff the grid's first entry in ``start`` (0 but in a stack of
    grids, whose ``start`` values are then rows of the stacked spts).
    """
    cx, cy, cz, lo, hi = _cell_gaps(q0, q1, q2, h, inv_h)
    lo0, lo1, lo2 = lo[0], lo[1], lo[2]
    hi0, hi1, hi2 = hi[0], hi[1], hi[2]
    h2 = (h * (1.0 - _SKIP_SLACK)) ** 2  # the early stop keeps the same rounding margin
    best = best0
    bj = -1
    bi = -1
    for k in range(offs.shape[0]):
        if ti.cast(offs[k, 3], float) * h2 > best:
            break  # this cell and all later ones lie farther than the best point found
        dx = offs[k, 0]
        dy = offs[k, 1]
        dz = offs[k, 2]
        g0 = 0.0 * best0
        g1 = 0.0 * best0
        g2 = 0.0 * best0
        if dx < 0:
            g0 = lo0 + ti.cast(-dx - 1, float) * h
        elif dx > 0:
            g0 = hi0 + ti.cast(dx - 1, float) * h
        if dy < 0:
            g1 = lo1 + ti.cast(-dy - 1, float) * h
        elif dy > 0:
            g1 = hi1 + ti.cast(dy - 1, float) * h
        if dz < 0:
            g2 = lo2 + ti.cast(-dz - 1, float) * h
        elif dz > 0:
            g2 = hi2 + ti.cast(dz - 1, float) * h
        if g0 * g0 + g1 * g1 + g2 * g2 <= best:
            b = boff + _bucket(cx + dx, cy + dy, cz + dz, shift)
            best, bj, bi = _scan(start[b], start[b + 1], q0, q1, q2, best, bj, bi, spts, sidx)
    return best, bj, bi


@ti.func
def _search27(q0, q1, q2, best0, spts: ti.template(), sidx: ti.template(), start: ti.template(), h, inv_h, shift, boff):
    """``_search`` for cells of side >= r (cells_per_radius = 1), its 27 neighbour cells unrolled
    at compile time, own cell first, then faces, edges, corners: the least squared gap to each
    axis' low / middle / high cell and each axis' part of the bucket hash are formed once, so a
    cell costs two adds and a compare to skip (the offsets are all key 0: no early stop)."""
    cx, cy, cz, lo, hi = _cell_gaps(q0, q1, q2, h, inv_h)
    zero = 0.0 * best0
    gx = ti.Vector([lo[0] * lo[0], zero, hi[0] * hi[0]])
    gy = ti.Vector([lo[1] * lo[1], zero, hi[1] * hi[1]])
    gz = ti.Vector([lo[2] * lo[2], zero, hi[2] * hi[2]])
    ux = ti.Vector([ti.cast(cx + e, ti.u64) * ti.u64(_K1) for e in ti.static((-1, 0, 1))])
    uy = ti.Vector([ti.cast(cy + e, ti.u64) * ti.u64(_K2) for e in ti.static((-1, 0, 1))])
    uz = ti.Vector([ti.cast(cz + e, ti.u64) * ti.u64(_K3) for e in ti.static((-1, 0, 1))])
    best = best0
    bj = -1
    bi = -1
    for m in ti.static(range(27)):
        a, b, c = ti.static(_ORDER27[m][0] + 1, _ORDER27[m][1] + 1, _ORDER27[m][2] + 1)
        if gx[a] + gy[b] + gz[c] <= best:
            bk = boff + _mix(ux[a] ^ uy[b] ^ uz[c], shift)
            best, bj, bi = _scan(start[bk], start[bk + 1], q0, q1, q2, best, bj, bi, spts, sidx)
    return best, bj, bi


@ti.func
def _find(
    q0,
    q1,
    q2,
    best0,
    spts: ti.template(),
    sidx: ti.template(),
    start: ti.template(),
    offs: ti.template(),
    h,
    inv_h,
    shift,
    s1: ti.template(),
    boff=0,
):
    """The search for the grid's cells_per_radius: unrolled for 1 (``s1``), else by ``offs``."""
    r0, r1, r2 = best0, -1, -1
    if ti.static(s1):
        r0, r1, r2 = _search27(q0, q1, q2, best0, spts, sidx, start, h, inv_h, shift, boff)
    else:
        r0, r1, r2 = _search(q0, q1, q2, best0, spts, sidx, start, offs, h, inv_h, shift, boff)
    return r0, r1, r2


def _offsets(s: int) -> np.ndarray:
    """(K, 4) int32 neighbour offsets (dx, dy, dz, key) of the cube [-s, s]^3, sorted by key =
    sum over axes of (|d| - 1)_+^2: the least squared gap, in cells, from any point of the
    centre cell to that cell (so a search may stop at the first key beyond its best)."""
    r = np.arange(-s, s + 1)
    d = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
    key = (np.maximum(np.abs(d) - 1, 0) ** 2).sum(1)
    order = np.lexsort((np.abs(d).sum(1), key))
    return np.c_[d, key][order].astype(np.int32)


_ORDER27 = tuple(tuple(int(v) for v in row[:3]) for row in _offsets(1))  # (dx, dy, dz), own cell first


# ---------------------------------------------------------------------------------------------
# The counting sort: the three steps, and ``_sort``, which runs them serially or in passes
# ---------------------------------------------------------------------------------------------


@ti.func
def _bin(i, boff, shift, inv_h, x: ti.template(), pbucket: ti.template(), prank: ti.template(), count: ti.template()):
    """Step 1 for row i of x: its bucket (among the cloud's, which start at ``boff``) and its rank
    among the bucket's points so far (count[b] += 1)."""
    b = boff + _bucket(_cell(x[i, 0], inv_h), _cell(x[i, 1], inv_h), _cell(x[i, 2], inv_h), shift)
    pbucket[i] = b
    prank[i] = ti.atomic_add(count[b], 1)


@ti.func
def _prefix(b0, b1, run, count: ti.template(), start: ti.template()):
    """Step 2 over buckets [b0, b1): start[b] = run + the counts of the buckets before b, which
    are cleared (count is zero between builds: no separate zeroing pass)."""
    for b in range(b0, b1):
        c = count[b]
        count[b] = 0
        start[b] = run
        run += c


@ti.func
def _place(
    i,
    x_off,
    x: ti.template(),
    spts: ti.template(),
    sidx: ti.template(),
    pbucket: ti.template(),
    prank: ti.template(),
    start: ti.template(),
):
    """Step 3 for row i of x (a cloud starting at row x_off): its row in bucket order."""
    j = start[pbucket[i]] + prank[i]
    for c in ti.static(range(3)):
        spts[j, c] = x[i, c]
    sidx[j] = i - x_off


@ti.func
def _sort(
    x: ti.template(),
    spts: ti.template(),
    sidx: ti.template(),
    pbucket: ti.template(),
    prank: ti.template(),
    count: ti.template(),
    start: ti.template(),
    bsum: ti.template(),
    seg: ti.template(),
    qcum: ti.template(),
    bcum: ti.template(),
    S,
    inv_h,
    grad: ti.template(),
    zero_grad: ti.template(),
    serial: ti.template(),
):
    """Counting sort of S clouds into their grids (a ``_table``'s seg, qcum, bcum describe them).

    Cloud s is rows [x_off, x_off + n) of x (seg[s, 0], seg[s, 1]), sorted into the same rows of
    spts (sidx: the index within the cloud); its T_s = 2^(64 - seg[s, 6]) buckets are entries
    [boff, boff + T_s) of start (boff = seg[s, 5]), whose values are rows of spts, and
    start[boff + T_s] = x_off + n. ``count`` zero on entry and on exit; pbucket, prank (rows of
    x) and bsum (blocks) scratch. ``serial``: each cloud sorted by one serial pass, the clouds
    spread over the CPU threads (one task each); else parallel passes over all points and all
    _SCAN_BLOCK-bucket blocks. ``zero_grad``: grad's rows of the clouds are zeroed on the way
    (the Chamfer kernel's, without a pass of its own)."""
    if ti.static(serial):
        for s, lane in ti.ndrange(S, kernels.CPU_TASK_ITEMS):  # one task per cloud (CPU_TASK_ITEMS)
            if lane == 0:
                x_off, n, boff, shift = seg[s, 0], seg[s, 1], seg[s, 5], seg[s, 6]
                for i in range(x_off, x_off + n):
                    _bin(i, boff, shift, inv_h, x, pbucket, prank, count)
                    if ti.static(zero_grad):
                        for c in ti.static(range(3)):
                            grad[i, c] = 0.0
                nb = 1 << (64 - shift)
                _prefix(boff, boff + nb, x_off, count, start)
                start[boff + nb] = x_off + n
                for i in range(x_off, x_off + n):
                    _place(i, x_off, x, spts, sidx, pbucket, prank, start)
    else:
        for q in range(qcum[S, 0]):
            s, li = kernels.segment_of(q, qcum, S, 0)
            i = seg[s, 0] + li
            _bin(i, seg[s, 5], seg[s, 6], inv_h, x, pbucket, prank, count)
            if ti.static(zero_grad):
                for c in ti.static(range(3)):
                    grad[i, c] = 0.0
        for g in range(bcum[S, 0]):  # block totals
            s, k = kernels.segment_of(g, bcum, S, 0)
            b0 = seg[s, 5] + _SCAN_BLOCK * k
            t = 0
            for b in range(b0, b0 + _SCAN_BLOCK):
                t += count[b]
            bsum[g] = t
        for s in range(S):  # each cloud's block offsets, from its first row; its end sentinel
            run = seg[s, 0]
            for g in range(bcum[s, 0], bcum[s + 1, 0]):
                c = bsum[g]
                bsum[g] = run
                run += c
            start[seg[s, 5] + (1 << (64 - seg[s, 6]))] = seg[s, 0] + seg[s, 1]
        for g in range(bcum[S, 0]):  # the prefix sum inside each block, from its offset
            s, k = kernels.segment_of(g, bcum, S, 0)
            b0 = seg[s, 5] + _SCAN_BLOCK * k
            _prefix(b0, b0 + _SCAN_BLOCK, bsum[g], count, start)
        for q in range(qcum[S, 0]):
            s, li = kernels.segment_of(q, qcum, S, 0)
            _place(seg[s, 0] + li, seg[s, 0], x, spts, sidx, pbucket, prank, start)


# ---------------------------------------------------------------------------------------------
# Kernels
# ---------------------------------------------------------------------------------------------


@ti.kernel
def _build(
    points: ti.types.ndarray(ndim=2),  # (N, 3) real, model units
    spts: ti.types.ndarray(ndim=2),  # (cap, 3) real: out, points sorted by bucket
    sidx: ti.types.ndarray(ndim=1),  # (cap,) i32: out, original index of spts rows
    pbucket: ti.types.ndarray(ndim=1),  # (cap,) i32 scratch: bucket of each point
    prank: ti.types.ndarray(ndim=1),  # (cap,) i32 scratch: rank inside its bucket
    count: ti.types.ndarray(ndim=1),  # (Tcap,) i32 scratch: bucket sizes, zero between builds
    start: ti.types.ndarray(ndim=1),  # (Tcap,) i32: out, bucket offsets (T + 1 used)
    bsum: ti.types.ndarray(ndim=1),  # (blocks,) i32 scratch of the parallel passes
    seg: ti.types.ndarray(ndim=2),
    qcum: ti.types.ndarray(ndim=2),
    bcum: ti.types.ndarray(ndim=2),
    inv_h: float,
    serial: ti.template(),
):
    """PointGrid.build: the counting sort of one cloud (``_table([(0, N)])``)."""
    _sort(points, spts, sidx, pbucket, prank, count, start, bsum, seg, qcum, bcum, 1, inv_h, points, False, serial)


@ti.kernel
def _nearest(
    queries: ti.types.ndarray(ndim=2),  # (M, 3) real
    d2_out: ti.types.ndarray(ndim=1),  # (M,) real: out
    idx_out: ti.types.ndarray(ndim=1),  # (M,) i32: out
    spts: ti.types.ndarray(ndim=2),
    sidx: ti.types.ndarray(ndim=1),
    start: ti.types.ndarray(ndim=1),
    offs: ti.types.ndarray(ndim=2),
    m: ti.i32,
    radius2: float,
    h: float,
    inv_h: float,
    shift: ti.i32,
    s1: ti.template(),
):
    for i in range(m):
        d2, j, k = _find(
            queries[i, 0], queries[i, 1], queries[i, 2], radius2, spts, sidx, start, offs, h, inv_h, shift, s1
        )
        d2_out[i] = d2
        idx_out[i] = k


@ti.kernel
def _fill_none(d2_out: ti.types.ndarray(ndim=1), idx_out: ti.types.ndarray(ndim=1), m: ti.i32, radius2: float):
    for i in range(m):
        d2_out[i] = radius2
        idx_out[i] = -1


@launch.fast  # called every optimiser step
@ti.kernel
def _chamfer_batch(
    x: ti.types.ndarray(ndim=2),  # (R, 3) real: rows of the warped clouds X_s
    grad: ti.types.ndarray(ndim=2),  # (R, 3) real: sum_s weight_s dL_s/dX_s, same rows
    seg: ti.types.ndarray(ndim=2),  # (S, 8) i32 per pair: x_off nx ny y_boff y_shift x_boff x_shift y_poff
    segw: ti.types.ndarray(ndim=2),  # (S, 2) real per pair: gradient weight, value tag
    qcum: ti.types.ndarray(ndim=2),  # (S + 1, 2) i32: cumulative nx, ny
    y_spts: ti.types.ndarray(ndim=2),
    y_sidx: ti.types.ndarray(ndim=1),
    y_start: ti.types.ndarray(ndim=1),
    offs: ti.types.ndarray(ndim=2),
    y_pts: ti.types.ndarray(ndim=2),  # (sum N, 3) the stack's clouds (any order within each)
    x_spts: ti.types.ndarray(ndim=2),
    x_sidx: ti.types.ndarray(ndim=1),
    x_start: ti.types.ndarray(ndim=1),
    x_pbucket: ti.types.ndarray(ndim=1),
    x_prank: ti.types.ndarray(ndim=1),
    x_count: ti.types.ndarray(ndim=1),
    x_bsum: ti.types.ndarray(ndim=1),  # (blocks,) i32 scratch of the parallel sort
    bcum: ti.types.ndarray(ndim=2),  # (S + 1, 1) i32: cumulative bucket blocks per pair
    nearest: ti.types.ndarray(ndim=1),  # (R,) i32: out (with_nn), see ChamferBatch.run
    qval: ti.types.ndarray(ndim=1),  # (QX + QY,) f64 scratch (fold): each query's term
    yrow: ti.types.ndarray(ndim=1),  # (QY,) i32 scratch (fold): a Y query's grad row, or -1
    ygrad: ti.types.ndarray(ndim=2),  # (QY, 3) real scratch (fold): its gradient
    ptot: ti.types.ndarray(ndim=1),  # (S,) f64 scratch (fold): each pair's L_s
    S: ti.i32,
    tau: float,
    h: float,
    inv_h: float,
    with_grad: ti.template(),
    zero_grad: ti.template(),
    s1: ti.template(),
    serial: ti.template(),
    with_nn: ti.template(),
    fold: ti.template(),
) -> ti.types.vector(2, ti.f64):
    """S truncated Chamfers L_s = D(X_s -> Y_s) + D(Y_s -> X_s) in one launch (the Y_s clouds of
    a ``PointStack``): every X_s's grid is built first (``_sort``; grad's rows zeroed on the way
    when ``zero_grad``), then one parallel loop runs all the searches of both directions (each
    parallel loop costs a thread-pool wake-up). Without ``fold`` (the GPU's scatter) the
    gradients are added atomically and the values summed by the loop's reduction, both in an
    order that changes from run to run. With ``fold`` an X -> Y query adds into its own row
    only (no other query of that loop does), a Y -> X query writes its term and gradient to
    its own scratch rows, and then one task per pair adds its Y -> X gradients in query order
    and sums its terms in query order, and the pairs' sums are added in pair order: the same
    bits on every run and thread count (the pairs' X rows are disjoint: ``table``). Returns
    (sum_s L_s, sum_s tag_s L_s)."""
    _sort(
        x,
        x_spts,
        x_sidx,
        x_pbucket,
        x_prank,
        x_count,
        x_start,
        x_bsum,
        seg,
        qcum,
        bcum,
        S,
        inv_h,
        grad,
        ti.static(with_grad and zero_grad),
        serial,
    )
    tot = ti.f64(0.0)
    tagged = ti.f64(0.0)
    QX = qcum[S, 0]
    for q in range(QX + qcum[S, 1]):
        # one term, either direction: a pair's warped point w and target point y at squared
        # distance d2 < tau add d2 / n to L_s and 2 weight (w - y) / n to w's row of grad
        s, d2, found, n, row = 0, 0.0 * tau, False, 1, 0
        w = ti.Vector([0.0, 0.0, 0.0])
        y = ti.Vector([0.0, 0.0, 0.0])
        if q < QX:  # X_s -> Y_s: the warped point is the query, n = |X_s|
            s, li = kernels.segment_of(q, qcum, S, 0)
            i = seg[s, 0] + li
            d2_, j, k = _find(
                x[i, 0], x[i, 1], x[i, 2], tau, y_spts, y_sidx, y_start, offs, h, inv_h, seg[s, 4], s1, seg[s, 3]
            )
            if j >= 0:
                d2, found, n, row = d2_, True, seg[s, 1], i
                w = ti.Vector([x[i, 0], x[i, 1], x[i, 2]])
                y = ti.Vector([y_spts[j, 0], y_spts[j, 1], y_spts[j, 2]])
            if ti.static(with_nn):
                nearest[i] = k if j >= 0 else -1
        else:  # Y_s -> X_s: the target is the query (in its cloud's own, spatially coherent order)
            s, r = kernels.segment_of(q - QX, qcum, S, 1)
            jy = seg[s, 7] + r
            d2_, j, k = _find(
                y_pts[jy, 0],
                y_pts[jy, 1],
                y_pts[jy, 2],
                tau,
                x_spts,
                x_sidx,
                x_start,
                offs,
                h,
                inv_h,
                seg[s, 6],
                s1,
                seg[s, 5],
            )
            if j >= 0:
                d2, found, n, row = d2_, True, seg[s, 2], seg[s, 0] + k
                w = ti.Vector([x_spts[j, 0], x_spts[j, 1], x_spts[j, 2]])
                y = ti.Vector([y_pts[jy, 0], y_pts[jy, 1], y_pts[jy, 2]])
        if ti.static(fold):
            g = 2.0 * segw[s, 0] / n * (w - y)
            qval[q] = ti.cast(d2, ti.f64) / n if found else ti.f64(0.0)
            if q < QX:
                if ti.static(with_grad):
                    if found:
                        for c in ti.static(range(3)):
                            grad[row, c] += g[c]
            else:
                yrow[q - QX] = row if found else -1
                if ti.static(with_grad):
                    for c in ti.static(range(3)):
                        ygrad[q - QX, c] = g[c]
        elif found:
            v = ti.cast(d2, ti.f64) / n
            tot += v
            tagged += v * ti.cast(segw[s, 1], ti.f64)
            if ti.static(with_grad):
                g = 2.0 * segw[s, 0] / n * (w - y)
                for c in ti.static(range(3)):
                    ti.atomic_add(grad[row, c], g[c])
    if ti.static(fold):
        for s, lane in ti.ndrange(S, kernels.CPU_TASK_ITEMS):  # one task per pair (CPU_TASK_ITEMS)
            if lane == 0:
                t = ti.f64(0.0)
                for q in range(qcum[s, 0], qcum[s + 1, 0]):
                    t += qval[q]
                for r in range(qcum[s, 1], qcum[s + 1, 1]):
                    t += qval[QX + r]
                    if ti.static(with_grad):
                        row = yrow[r]
                        if row >= 0:
                            for c in ti.static(range(3)):
                                grad[row, c] += ygrad[r, c]
                ptot[s] = t
        ti.loop_config(serialize=True)
        for s in range(S):
            tot += ptot[s]
            tagged += ptot[s] * ti.cast(segw[s, 1], ti.f64)
    return ti.Vector([tot, tagged])


# ---------------------------------------------------------------------------------------------
# Python API
# ---------------------------------------------------------------------------------------------


def _to_ndarray(x: np.ndarray):
    """(M, 3) NumPy -> a new ndarray of runtime.real()."""
    a = ti.ndarray(runtime.real(), x.shape)
    a.from_numpy(np.ascontiguousarray(x, dtype=runtime.np_real()))
    return a


def _num_rows(a) -> int:
    return 0 if a is None else int(a.shape[0])


def _buckets(n: int) -> int:
    """T, the number of buckets of a grid on n points: the power of two >= 2 n, at least 64."""
    return max(_next_pow2(2 * n), _MIN_BUCKETS)


def _hash_shift(nbuckets: int) -> int:
    """The hash's shift for a power-of-two bucket count: 64 - log2 T."""
    return 64 - (nbuckets.bit_length() - 1)


def _table(spans, targets=None) -> dict:
    """The description of S clouds for ``_sort`` (and of S Chamfer pairs for ``_chamfer_batch``).

    spans [(x_off, n), ...]: the clouds' row ranges of one (R, 3) array; their buckets follow each
    other in ``start`` (T_s entries and a sentinel each). targets (ChamferBatch), per cloud
    (ny, y_boff, y_shift, y_poff, grad_weight, tag): its pair's target in a PointStack.
    Returns ndarrays seg (S, 8) i32 (x_off nx ny y_boff y_shift x_boff x_shift y_poff),
    qcum (S + 1, 2) i32 (cumulative nx, ny), bcum (S + 1, 1) i32 (cumulative bucket blocks),
    segw (S, 2) real (grad_weight, tag) with targets; and the sizes S, rows (the rows needed),
    buckets, blocks, points (sum of n).
    """
    S = len(spans)
    seg = np.zeros((max(S, 1), 8), np.int64)
    qcum = np.zeros((max(S, 1) + 1, 2), np.int64)
    bcum = np.zeros((max(S, 1) + 1, 1), np.int64)
    b = rows = 0
    for s, (x_off, n) in enumerate(spans):
        nb = _buckets(n)
        seg[s, [0, 1, 5, 6]] = x_off, n, b, _hash_shift(nb)
        qcum[s + 1, 0] = qcum[s, 0] + n
        bcum[s + 1, 0] = bcum[s, 0] + nb // _SCAN_BLOCK
        b += nb + 1
        rows = max(rows, x_off + n)
    t = {"S": S, "rows": rows, "buckets": b, "blocks": int(bcum[S, 0]), "points": int(qcum[S, 0])}
    if targets is not None:
        segw = np.zeros((max(S, 1), 2))
        for s, (ny, y_boff, y_shift, y_poff, w, tag) in enumerate(targets):
            seg[s, [2, 3, 4, 7]] = ny, y_boff, y_shift, y_poff
            segw[s] = w, tag
            qcum[s + 1, 1] = qcum[s, 1] + ny
        t["segw"] = kernels.from_numpy(segw)
        t["ypoints"] = int(qcum[S, 1])
    for k, a in (("seg", seg), ("qcum", qcum), ("bcum", bcum)):
        t[k] = kernels.from_numpy(a.astype(np.int32), ti.i32)
    return t


def _check_cloud(a, what: str, where: str):
    shape = tuple(a.shape)
    if len(shape) != 2 or shape[1] != 3:
        raise ValueError(f"{where}: {what} must have shape (N, 3), got {shape}")
    if isinstance(a, ti.Ndarray) and a.dtype != runtime.real():
        raise ValueError(f"{where}: {what} must be an ndarray of {runtime.real()} (runtime.real()), got {a.dtype}")


class PointGrid:
    """Hashed grid over the occupied cells of one point cloud, for truncated NN queries.

    ``PointGrid(radius2=2.0)``: queries find the nearest point with squared distance
    < radius2 (model units squared). ``build(points)`` indexes an (M, 3) cloud in O(M);
    build again whenever the cloud changes (arrays grow when a larger cloud comes, and are
    reused otherwise). Needs ``runtime.init()`` first.
    """

    def __init__(self, radius2: float = 2.0, cells_per_radius: int = CELLS_PER_RADIUS, build: str = "auto"):
        runtime.real()  # raises a clear error when runtime.init() has not been called
        _serial_build(0, build)  # checks the name
        self.build_mode = build  # BUILDS: the sort's serial or parallel passes ("auto": by size and arch)
        radius2 = float(radius2)
        if not (radius2 > 0 and math.isfinite(radius2)):
            raise ValueError(f"PointGrid: radius2 must be a positive finite number, got {radius2}")
        self.radius2 = radius2
        s = int(cells_per_radius)
        if s < 1:
            raise ValueError(f"PointGrid: cells_per_radius must be >= 1, got {cells_per_radius}")
        self.cells_per_radius = s
        self.cell = math.sqrt(radius2) / s * _CELL_GROW  # model units
        offs = _offsets(s)
        self._offs = ti.ndarray(ti.i32, offs.shape)  # (K, 4) search order of neighbour cells
        self._offs.from_numpy(offs)
        self.inv_cell = 1.0 / self.cell
        self.points = None  # the ndarray last built on (a reference, not a copy)
        self.num_points = 0
        self._cap = self._bcap = self._blkcap = 0
        self._nbuckets = 0
        self._shift = 0

    # ---- storage ---------------------------------------------------------------------------
    def _reserve(self, rows: int, buckets: int, blocks: int) -> None:
        """Arrays for grids on ``rows`` points with ``buckets`` entries of start (buckets and
        sentinels) and ``blocks`` bucket blocks (``_table``'s sizes); they grow, to powers of
        two, and are reused otherwise. A ChamferBatch sorts its warped clouds into them too."""
        if rows > self._cap:
            cap = max(_next_pow2(rows), 16)
            self.spts = ti.ndarray(runtime.real(), (cap, 3))  # (cap, 3) points sorted by bucket
            self.sidx = ti.ndarray(ti.i32, (cap,))  # (cap,) original index of each sorted row
            self._pbucket = ti.ndarray(ti.i32, (cap,))
            self._prank = ti.ndarray(ti.i32, (cap,))
            self._cap = cap
        if buckets > self._bcap:
            cap = _next_pow2(buckets)
            self.start = ti.ndarray(ti.i32, (cap,))  # (T + 1 used) bucket offsets into spts
            self._count = ti.ndarray(ti.i32, (cap,))  # bucket sizes while building; zero between builds
            self._count.fill(0)
            self._bcap = cap
        if blocks > self._blkcap:
            self._bsum = ti.ndarray(ti.i32, (_next_pow2(max(blocks, 1)),))
            self._blkcap = int(self._bsum.shape[0])

    def build(self, points) -> "PointGrid":
        """Index ``points`` ((M, 3) ndarray of runtime.real(), model units; a NumPy array is
        copied into one). ``None`` or a NumPy array with 0 rows gives an empty grid."""
        if points is not None and not isinstance(points, ti.Ndarray):
            pts = np.asarray(points)
            _check_cloud(pts, "points", "PointGrid.build")
            points = _to_ndarray(pts) if len(pts) else None
        if points is not None:
            _check_cloud(points, "points", "PointGrid.build")
        if self._prepare(points):
            t = _table([(0, self.num_points)])
            _build(
                points,
                self.spts,
                self.sidx,
                self._pbucket,
                self._prank,
                self._count,
                self.start,
                self._bsum,
                t["seg"],
                t["qcum"],
                t["bcum"],
                self.inv_cell,
                _serial_build(self.num_points, self.build_mode),
            )
        return self

    def _prepare(self, points) -> bool:
        """Storage and sizes for a grid on ``points`` (a checked ndarray or None); False when
        there is nothing to build. The sort itself is ``_build``'s, or in ``truncated_chamfer``
        the Chamfer kernel's (its one pair's layout is this grid's)."""
        self.points = points
        n = _num_rows(points)
        self.num_points = n
        if n == 0:
            return False
        nb = _buckets(n)
        self._reserve(n, nb + 1, nb // _SCAN_BLOCK)
        self._nbuckets, self._shift = nb, _hash_shift(nb)
        return True

    # ---- queries ---------------------------------------------------------------------------
    def nearest(self, queries, d2_out, idx_out) -> None:
        """For each query row: d2_out[i] = squared distance to its nearest point within
        radius (d2 < radius2) and idx_out[i] its index in the built cloud; where there is none,
        idx_out[i] = -1 and d2_out[i] = radius2.

        queries (N, 3) real ndarray; d2_out (N,) real ndarray; idx_out (N,) i32 ndarray.
        """
        _check_cloud(queries, "queries", "PointGrid.nearest")
        m = int(queries.shape[0])
        if tuple(d2_out.shape) != (m,) or tuple(idx_out.shape) != (m,):
            raise ValueError(
                f"PointGrid.nearest: d2_out and idx_out must have shape ({m},), "
                f"got {tuple(d2_out.shape)} and {tuple(idx_out.shape)}"
            )
        if d2_out.dtype != runtime.real():
            raise ValueError(f"PointGrid.nearest: d2_out must be a {runtime.real()} ndarray, got {d2_out.dtype}")
        if idx_out.dtype != ti.i32:
            raise ValueError(f"PointGrid.nearest: idx_out must be an i32 ndarray, got {idx_out.dtype}")
        if self.num_points == 0:
            _fill_none(d2_out, idx_out, m, self.radius2)
            return
        _nearest(
            queries,
            d2_out,
            idx_out,
            self.spts,
            self.sidx,
            self.start,
            self._offs,
            m,
            self.radius2,
            self.cell,
            self.inv_cell,
            self._shift,
            self.cells_per_radius == 1,
        )

    def stats(self) -> dict:
        """Sizes, for logging: points, buckets, occupied buckets (one host copy: not for hot loops)."""
        if self.num_points == 0:
            return {"points": 0, "buckets": 0, "occupied_buckets": 0, "max_bucket": 0}
        st = self.start.to_numpy()[: self._nbuckets + 1]
        cnt = np.diff(st)
        return {
            "points": self.num_points,
            "buckets": self._nbuckets,
            "occupied_buckets": int((cnt > 0).sum()),
            "max_bucket": int(cnt.max()),
        }


def truncated_chamfer(
    X,
    Xgrid: PointGrid,
    Y,
    Ygrid: PointGrid,
    grad_X=None,
    tau: float = 2.0,
    accumulate: bool = True,
    grad_weight: float = 1.0,
) -> float:
    """Two-sided truncated Chamfer distance L = D(X->Y) + D(Y->X) (docs/objective.md §2.2).

    D(A->B) = (1/|A|) sum_a d2(a, B) [d2 < tau]: truncated points stay in the denominator.
    X (NX, 3) the warped cloud, Y (NY, 3) the target, real ndarrays in model units.
    ``Ygrid`` must already be built on Y (static per sequence); ``Xgrid`` is rebuilt on X here.
    Both grids need radius2 >= tau, and the same radius2 and cells_per_radius (one cell size
    serves both searches). When ``grad_X`` ((NX, 3) ndarray) is given, dL/dX is
    ADDED into it: 2 (x - nn_Y(x)) / |X| where d2 < tau, plus, for every y whose nearest warped
    point w has d2 < tau, 2 (w - y) / |Y| added into w's row; with ``accumulate=False`` it is
    overwritten with dL/dX instead (saves the caller a separate zeroing). ``grad_weight`` scales
    the gradient, not the value returned (a term that counts twice: one search, twice the
    gradient).
    Empty X or Y (None, or a grid with no points): returns 0.0 and adds no gradient (each
    direction is then either a mean over no points, taken as 0, or all truncated; with
    ``accumulate=False`` grad_X is zeroed).
    Returns a Python float (one reduction: the only host round trip). It is the ``ChamferBatch``
    of the one pair (X, Y), Xgrid's arrays holding the grid on X.
    """
    tau = float(tau)
    if not (tau > 0 and math.isfinite(tau)):
        raise ValueError(f"truncated_chamfer: tau must be a positive finite number, got {tau}")
    if Xgrid is Ygrid:
        raise ValueError(
            "truncated_chamfer: Xgrid and Ygrid must be two PointGrid objects "
            "(Xgrid is rebuilt on X, which would destroy the grid on Y)"
        )
    for g, name in ((Xgrid, "Xgrid"), (Ygrid, "Ygrid")):
        if tau > g.radius2 * (1 + 1e-12):
            raise ValueError(
                f"truncated_chamfer: tau = {tau} exceeds {name}.radius2 = "
                f"{g.radius2}: the grid search would not be exact"
            )
    if (Xgrid.radius2, Xgrid.cells_per_radius) != (Ygrid.radius2, Ygrid.cells_per_radius):
        raise ValueError(
            f"truncated_chamfer: Xgrid (radius2 {Xgrid.radius2}, cells_per_radius "
            f"{Xgrid.cells_per_radius}) and Ygrid (radius2 {Ygrid.radius2}, cells_per_radius "
            f"{Ygrid.cells_per_radius}) must have the same cells"
        )
    nx, ny = _num_rows(X), _num_rows(Y)
    if Ygrid.num_points != ny:
        raise ValueError(
            f"truncated_chamfer: Ygrid holds {Ygrid.num_points} points but Y has {ny}: build Ygrid on Y first"
        )
    if grad_X is not None and tuple(grad_X.shape) != (nx, 3):
        raise ValueError(f"truncated_chamfer: grad_X must have shape ({nx}, 3), got {tuple(grad_X.shape)}")
    if nx == 0 or ny == 0:
        if grad_X is not None and not accumulate and nx:
            grad_X.fill(0)
        return 0.0
    if not isinstance(X, ti.Ndarray):
        raise TypeError(f"truncated_chamfer: X must be a Taichi ndarray, got {type(X).__name__}")
    _check_cloud(X, "X", "truncated_chamfer")
    Xgrid._prepare(X)  # the one pair's X grid, sorted by the Chamfer kernel, is a grid on X
    batch = ChamferBatch(PointStack.of_grid(Ygrid), tau, xgrid=Xgrid)
    table = batch.table([(0, nx, 0, float(grad_weight), 0.0)])
    return batch.run(X, table, grad_X, accumulate=accumulate)[0]


class PointStack:
    """Grids on several fixed clouds (a sequence's observed frames) in one set of arrays, the
    targets of ``ChamferBatch``: cloud c is rows [poff[c], poff[c] + sizes[c]) of ``spts``
    (sorted by bucket; ``sidx`` the index within the cloud), its buckets entries
    [boff[c], boff[c] + 2^(64 - shift[c])] of ``start`` (whose values are rows of spts);
    ``points`` the same rows in each cloud's own order (the Y -> X queries'; spatially coherent).
    ``clouds``: (N_c, 3) ndarrays of runtime.real() or NumPy arrays, model units."""

    def __init__(self, clouds, radius2: float = 2.0, cells_per_radius: int = CELLS_PER_RADIUS, parts=None):
        """``parts``: per cloud, None or the ``parts`` entry a stack of the same radius2 and
        cells_per_radius built for that very cloud before (its grid, not rebuilt: a stream's
        frames stay in its window for several updates); ``self.parts`` holds every cloud's."""
        self.grid = g = PointGrid(radius2, cells_per_radius)  # the cell size, search order; builds each cloud
        self.radius2 = g.radius2
        spts, sidx, start = [], [], []
        self.sizes, self.poff, self.boff, self.shift = [], [], [], []
        self.parts = []
        p = b = 0
        for i, c in enumerate(clouds):
            part = parts[i] if parts is not None else None
            if part is None:
                g.build(c)
                n = g.num_points
                if n:
                    nb = g._nbuckets
                    part = (n, nb, g._shift, g.spts.to_numpy()[:n], g.sidx.to_numpy()[:n], g.start.to_numpy()[: nb + 1])
                else:
                    part = (0, _MIN_BUCKETS, _hash_shift(_MIN_BUCKETS), None, None, None)
            self.parts.append(part)
            n, nb, shift = part[:3]
            if n:
                spts.append(part[3])
                sidx.append(part[4])
                start.append(part[5].astype(np.int64) + p)
            else:
                start.append(np.full(nb + 1, p, np.int64))
            self.sizes.append(n)
            self.poff.append(p)
            self.boff.append(b)
            self.shift.append(shift)
            p += n
            b += nb + 1
        if p >= 2**31 or b >= 2**31:
            raise ValueError(f"PointStack: {p} points / {b} buckets exceed 32-bit indices")
        real = runtime.np_real()
        self.spts = _to_ndarray(np.concatenate(spts).astype(real) if spts else np.zeros((1, 3), real))
        own = [np.asarray(c.to_numpy() if isinstance(c, ti.Ndarray) else c, real).reshape(-1, 3) for c in clouds]
        self.points = _to_ndarray(np.concatenate(own) if p else np.zeros((1, 3), real))  # each cloud's own order
        self.sidx = ti.ndarray(ti.i32, (max(p, 1),))
        self.sidx.from_numpy(np.concatenate(sidx).astype(np.int32) if sidx else np.zeros(1, np.int32))
        self.start = ti.ndarray(ti.i32, (b,))
        self.start.from_numpy(np.concatenate(start).astype(np.int32))

    @classmethod
    def of_grid(cls, grid: PointGrid) -> "PointStack":
        """The stack of the one cloud a built, non-empty ``grid`` holds, on the grid's own arrays
        (no copy; its sorted points stand in for the cloud's order)."""
        st = cls.__new__(cls)
        st.grid, st.radius2 = grid, grid.radius2
        st.spts, st.sidx, st.start, st.points = grid.spts, grid.sidx, grid.start, grid.spts
        st.sizes, st.poff, st.boff, st.shift = [grid.num_points], [0], [0], [grid._shift]
        return st

    def __len__(self) -> int:
        return len(self.sizes)


class ChamferBatch:
    """Many truncated Chamfers in one launch: L_s = D(X_s -> Y_s) + D(Y_s -> X_s) (exactly
    ``truncated_chamfer``'s) for pairs s whose warped clouds X_s are row ranges of one (R, 3)
    ndarray and whose targets Y_s are clouds of a ``PointStack``.

    ``table(pairs)`` with pairs ``[(x_off, nx, cloud, grad_weight, tag), ...]`` makes the (small)
    description of one batch; ``run(X, table, grad)`` returns (sum_s L_s, sum_s tag_s L_s) and,
    when ``grad`` (R, 3) is given, writes sum_s grad_weight_s dL_s/dX_s into the pairs' rows (or
    adds it, with ``accumulate``). The X_s of one batch must not share rows. ``tau``: the
    truncation (default and at most: the stack's radius2). The X grids are sorted into the
    arrays of ``xgrid`` (default: a PointGrid of the stack's cells), which grow to the largest
    batch seen. ``scatter`` (``SCATTERS``: "atomic" the GPU's, "fold" the CPU's reproducible one,
    "auto" by ``runtime.gpu_paths()``) and ``build`` (``BUILDS``: the X grids' sort, serial or
    parallel passes) pick the kernel's strategies; every choice runs on every arch.
    """

    def __init__(
        self,
        stack: PointStack,
        tau: float | None = None,
        xgrid: PointGrid | None = None,
        scatter: str = "auto",
        build: str = "auto",
    ):
        self.fold = _scatter(scatter) == "fold"
        _serial_build(0, build)  # checks the name
        self.build_mode = build
        self._scratch_q = self._scratch_s = 0
        self._qval = self._yrow = self._ygrad = self._ptot = None
        self.stack = stack
        self.tau = stack.radius2 if tau is None else float(tau)
        if not 0 < self.tau <= stack.radius2 * (1 + 1e-12):
            raise ValueError(f"ChamferBatch: tau = {tau} must be in (0, radius2 = {stack.radius2}]")
        self.xgrid = xgrid if xgrid is not None else PointGrid(stack.grid.radius2, stack.grid.cells_per_radius)
        self._dummy_grad = ti.ndarray(runtime.real(), (1, 3))
        self._dummy_nn = ti.ndarray(ti.i32, (1,))

    def table(self, pairs) -> dict:
        st = self.stack
        for x_off, nx, cloud, w, tag in pairs:
            if not 0 <= cloud < len(st):
                raise IndexError(f"ChamferBatch.table: target cloud {cloud} outside 0..{len(st) - 1}")
        spans = sorted((int(p[0]), int(p[0]) + int(p[1])) for p in pairs if p[1] > 0)
        if any(a[1] > b_[0] for a, b_ in zip(spans, spans[1:])):
            raise ValueError("ChamferBatch.table: the warped clouds of one batch share rows")
        return _table(
            [(x_off, nx) for x_off, nx, *_ in pairs],
            [(st.sizes[c], st.boff[c], st.shift[c], st.poff[c], w, tag) for _, _, c, w, tag in pairs],
        )

    def run(self, X, table: dict, grad=None, accumulate: bool = False, nearest=None):
        """The batch's Chamfers (see the class). ``nearest``: an (R,) i32 ndarray that receives,
        for each row of every X_s, the index in Y_s of its nearest point within the truncation
        radius, or -1 (the X_s -> Y_s search's result; other rows are left as they are)."""
        if table["S"] == 0:
            return 0.0, 0.0
        _check_cloud(X, "X", "ChamferBatch.run")
        if int(X.shape[0]) < table["rows"]:
            raise ValueError(f"ChamferBatch.run: X has {X.shape[0]} rows, the batch needs {table['rows']}")
        if grad is not None and tuple(grad.shape) != tuple(X.shape):
            raise ValueError(f"ChamferBatch.run: grad must have X's shape {tuple(X.shape)}, got {tuple(grad.shape)}")
        if nearest is not None and (
            len(nearest.shape) != 1 or nearest.shape[0] < table["rows"] or nearest.dtype != ti.i32
        ):
            raise ValueError(
                f"ChamferBatch.run: nearest must be an i32 ndarray of at least {table['rows']} rows, "
                f"got {tuple(nearest.shape)} {nearest.dtype}"
            )
        st, g, xg = self.stack, self.stack.grid, self.xgrid
        xg._reserve(int(X.shape[0]), table["buckets"], table["blocks"])
        with_grad = grad is not None
        self._reserve_fold(table["points"] + table["ypoints"], table["S"])
        v = _chamfer_batch(
            X,
            grad if with_grad else self._dummy_grad,
            table["seg"],
            table["segw"],
            table["qcum"],
            st.spts,
            st.sidx,
            st.start,
            g._offs,
            st.points,
            xg.spts,
            xg.sidx,
            xg.start,
            xg._pbucket,
            xg._prank,
            xg._count,
            xg._bsum,
            table["bcum"],
            nearest if nearest is not None else self._dummy_nn,
            self._qval,
            self._yrow,
            self._ygrad,
            self._ptot,
            table["S"],
            self.tau,
            g.cell,
            g.inv_cell,
            with_grad,
            with_grad and not accumulate,
            g.cells_per_radius == 1,
            _serial_build(table["points"], self.build_mode),
            nearest is not None,
            self.fold,
        )
        return float(v[0]), float(v[1])

    def _reserve_fold(self, queries: int, pairs: int) -> None:
        """The fold's scratch for ``queries`` searches (both directions) and ``pairs`` pairs
        (grown to powers of two; one element each without the fold)."""
        q, s = (queries, pairs) if self.fold else (1, 1)
        if q > self._scratch_q:
            self._scratch_q = cap = _next_pow2(max(q, 16))
            self._qval = ti.ndarray(ti.f64, (cap,))
            self._yrow = ti.ndarray(ti.i32, (cap,))
            self._ygrad = ti.ndarray(runtime.real(), (cap, 3))
        if s > self._scratch_s:
            self._scratch_s = cap = _next_pow2(max(s, 16))
            self._ptot = ti.ndarray(ti.f64, (cap,))
