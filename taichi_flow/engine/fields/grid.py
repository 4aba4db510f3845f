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
  the sequence use its end frames). With ``frame_positions`` (frames skipped by the front end:
  ``units.time_feature``), s is ``units.frame_of_time``, the same map's inverse.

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
(never to the bounding box). The parameter gradient is a scatter: on CUDA (and with
``runtime.init(paths="gpu")`` on the CPU) with atomic adds; on the CPU (where float atomics are
CAS loops, slower than plain adds) each thread takes a run of the
points and adds into a buffer of its own (thread 0 into ``grads``), and ``finish_backward``
folds the buffers into ``grads`` once per step, in buffer order, over the parameters of the
frames the step's evaluations touched: 6 V reals per extra thread. The CPU's sums are the same
bits on every run of one thread count (tests/test_reproducible.py); the atomic adds' are not.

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

import math

import numpy as np
import taichi as ti

from taichi_flow.units import check_positions, frame_of_time
from taichi_flow.engine import kernels, runtime
from taichi_flow.engine.fields.base import Field
from taichi_flow.engine.fields.grid_kernels import (
    SEG_COLUMNS,
    SEG_DOFS,
    SEG_FIRST,
    SEG_FL0,
    SEG_FL1,
    SEG_HINT,
    SEG_OUT,
    SEG_X,
    STATIC_FIRST,
    STATIC_FL0,
    STATIC_FL1,
    STATIC_KNOWN,
    STATIC_OUT_M,
    STATIC_OUT_P,
    STATIC_X,
    make_backward,
    make_fold,
    make_forward,
    make_forward_static,
    make_prior,
)
from taichi_flow.engine.fields.grid_layout import build_cells, build_hash, build_vertices, neighbour_table, pack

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
        raise ValueError(
            f"GridField: cells must be a list of cell sizes in model units, got {opt['cells']!r}"
        ) from None
    if not cells or any(not (h > 0 and math.isfinite(h)) for h in cells):
        raise ValueError(f"GridField: cells must be positive cell sizes in model units, got {opt['cells']}")
    for name in ("smooth", "temporal", "decay"):
        if not float(opt[name]) >= 0:
            raise ValueError(f"GridField: {name} must be >= 0, got {opt[name]}")
    if not float(opt["gain"]) > 0:
        raise ValueError(f"GridField: gain must be > 0, got {opt['gain']}")
    if int(opt["reach"]) < 0 or int(opt["margin"]) < 0:
        raise ValueError(f"GridField: reach and margin must be >= 0, got {opt['reach']}, {opt['margin']}")
    return {
        "cells": cells,
        "reach": int(opt["reach"]),
        "margin": int(opt["margin"]),
        "smooth": float(opt["smooth"]),
        "temporal": float(opt["temporal"]),
        "decay": float(opt["decay"]),
        "gain": float(opt["gain"]),
    }


class GridField(Field):
    """Sparse multi-level space-time grid field (see the module docstring)."""

    kind = "grid"

    def __init__(
        self,
        num_frames: int,
        origin,
        vertex_ijk,
        vertex_fl,
        n_ref: float,
        frame_positions=None,
        layout=None,
        **options,
    ):
        """``layout``: (cell keys, cell fl, cell ijk, corner ids, neighbour table), what
        ``build_cells`` and ``neighbour_table`` give for these (sorted, unique) vertices, when the
        caller has them already (a stream assembles them from per-frame pieces); None: built here."""
        self.options = _validate(options)
        self.cells = self.options["cells"]
        self.T = int(num_frames)
        self.frame_positions = check_positions(frame_positions)  # None: evenly spaced frames
        if self.frame_positions is not None and len(self.frame_positions) != self.T:
            raise ValueError(f"GridField: frame_positions has {len(self.frame_positions)} entries for {self.T} frames")
        self.L = len(self.cells)
        self.gain = self.options["gain"]
        self.origin = np.asarray(origin, np.float64).reshape(3)
        ijk = np.asarray(vertex_ijk, np.int64).reshape(-1, 3)
        fl = np.asarray(vertex_fl, np.int64).reshape(-1)
        if len(ijk) != len(fl) or len(fl) == 0:
            raise ValueError(f"GridField: vertex arrays disagree or are empty ({len(ijk)} vs {len(fl)})")
        if fl.min() < 0 or fl.max() >= self.T * self.L:
            raise ValueError(
                f"GridField: vertex frame/level ids outside 0..{self.T * self.L - 1}: "
                "the state does not match this configuration"
            )
        self.n_ref = float(n_ref)
        keys = pack(fl, ijk[:, 0], ijk[:, 1], ijk[:, 2])
        if np.any(np.diff(keys) <= 0):
            order = np.argsort(keys)
            ijk, fl, keys = ijk[order], fl[order], keys[order]
            if np.any(np.diff(keys) <= 0):
                raise ValueError("GridField: duplicate vertices in the state")
        self.vertex_ijk, self.vertex_fl = ijk.astype(np.int32), fl.astype(np.int32)
        self.num_vertices = V = len(keys)
        if layout is not None:
            ckeys, cfl, cijk, corners, nbr = layout
        else:
            ckeys, cfl, cijk, corners = build_cells(keys, fl, ijk)
            nbr = neighbour_table(keys, fl, ijk, self.L)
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
        # the backward's per-thread partial gradients (CPU; see make_backward) and the parameter
        # range of each frame's vertices (vertices are sorted by frame, then level, then cell)
        info = runtime.info()
        self.set_backward_runs(0 if runtime.gpu_paths() else max(1, int(info["cpu_threads"])))
        self._frame_p = 6 * np.searchsorted(self.vertex_fl, np.arange(self.T + 1) * self.L)

    def set_backward_runs(self, runs: int) -> None:
        """How the backward scatters the parameter gradient: ``runs`` >= 1 runs of points, each
        adding into a buffer of its own (the CPU default: one per CPU thread), or 0 for atomic
        adds from every point at once (the default on CUDA and with ``runtime.gpu_paths()``;
        correct on the CPU too, slower, and its float rounding changes from run to run). The
        buffers are folded in a fixed order (grads, then part[0], part[1], ...), so ``runs``
        >= 1 gives the same bits on every run; a different ``runs`` rounds differently."""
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
        opts = {k: v for k, v in config.items() if k not in ("kind", "num_frames")}  # frame_positions passes on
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
        o = _validate({k: v for k, v in opts.items() if k != "frame_positions"})
        origin, ijk, fl = build_vertices(frames, o["cells"], o["reach"], o["margin"])
        n_ref = float(np.mean([len(p) for p in frames]))
        return cls(len(frames), origin, ijk, fl, n_ref, **opts)

    def config(self) -> dict:
        c = {"kind": self.kind, "num_frames": self.T, **self.options}
        if self.frame_positions is not None:
            c["frame_positions"] = list(self.frame_positions)
        return c

    def state(self) -> dict:
        return {
            "params": self.params.to_numpy(),
            "vertex_ijk": self.vertex_ijk,
            "vertex_fl": self.vertex_fl,
            "origin": self.origin,
            "n_ref": np.array(self.n_ref),
        }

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
        s = frame_of_time(t, self.T, self.frame_positions)  # clamped: times outside use the end frames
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
            raise ValueError(
                f"GridField.{where}: needs x and out of the same (N, 3) shape, got {tuple(x.shape)}, {tuple(out.shape)}"
            )

    def _table(self, segments, hints=None):
        """make_forward's segment table (cached: the objective repeats the same batches)."""
        rows, weights, first = [], [], 0
        for s_, (x_off, out_off, n, t, d) in enumerate(segments):
            fl0, w0, fl1, w1 = self._frames_at(t)
            row = [0] * SEG_COLUMNS
            row[SEG_X], row[SEG_OUT], row[SEG_FIRST] = int(x_off), int(out_off), first
            row[SEG_FL0], row[SEG_FL1], row[SEG_DOFS] = fl0, fl1, 0 if d > 0 else 3
            row[SEG_HINT] = hints[s_] if hints else -1
            rows.append(row)
            weights.append((w0, w1))
            first += int(n)
        return self._cached_table(
            ("general", tuple(map(tuple, rows)), tuple(weights), first), rows, weights, first, SEG_FL0, SEG_FL1
        )

    def _cached_table(self, key, rows, weights, first, c_fl0, c_fl1):
        """(seg (S, SEG_COLUMNS) i32, segw (S, 2) real (w0, w1), S, points, parameter range of the
        rows' frames) for a segment table whose frame-level ids are in columns c_fl0, c_fl1,
        cached under ``key``."""
        hit = self._tables.get(key)
        if hit is None:
            if len(self._tables) >= 1024:
                self._tables.clear()
            seg = np.array(rows, np.int32).reshape(-1, SEG_COLUMNS) if rows else np.zeros((1, SEG_COLUMNS), np.int32)
            segw = np.array(weights, np.float64).reshape(-1, 2) if rows else np.zeros((1, 2))  # S = 0: unused
            frames = [(r[c_fl0] // self.L, r[c_fl1] // self.L) for r in rows]
            p_range = (
                (int(self._frame_p[min(min(f) for f in frames)]), int(self._frame_p[max(max(f) for f in frames) + 1]))
                if rows
                else (0, 0)
            )
            hit = self._tables[key] = (
                kernels.from_numpy(seg, dtype=ti.i32),
                kernels.from_numpy(segw),
                len(rows),
                first,
                p_range,
            )
        return hit

    def _static_table(self, segments, known):
        """make_forward_static's table (cached like _table): the segments grouped by x range and
        time, each group with its d = +1 and d = -1 out rows (a second segment of the same
        direction starts a new group)."""
        groups, weights, sizes, index = [], [], [], {}
        for (x_off, out_off, n, t, d), k in zip(segments, known):
            out_col = STATIC_OUT_P if d > 0 else STATIC_OUT_M
            g = index.get((int(x_off), int(n), float(t)))
            if g is None or groups[g][out_col] >= 0:
                fl0, w0, fl1, w1 = self._frames_at(t)
                index[(int(x_off), int(n), float(t))] = g = len(groups)
                row = [0] * SEG_COLUMNS
                row[STATIC_X], row[STATIC_OUT_P], row[STATIC_OUT_M] = int(x_off), -1, -1
                row[STATIC_FL0], row[STATIC_FL1], row[STATIC_KNOWN] = fl0, fl1, int(bool(k))
                groups.append(row)
                weights.append((w0, w1))
                sizes.append(int(n))
            groups[g][out_col] = int(out_off)
        first = 0
        for row, n in zip(groups, sizes):  # the group's first point in the launch
            row[STATIC_FIRST], first = first, first + n
        return self._cached_table(
            ("static", tuple(map(tuple, groups)), tuple(weights), first), groups, weights, first, STATIC_FL0, STATIC_FL1
        )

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
                (a, m) != (x_off, n) and a < x_off + n and x_off < a + m for a, _, m, _, _ in segments
            ):
                return None
            known.append(False)
        return srows, known, done

    def _hints(self, like, segments):
        """(hint cloud, its rows, hint row per segment or -1, per-point index or None) for
        ``like`` (see Field.forward_segments), or None: a segment gets its hint when the static
        cloud holds rows for that range at the segment's frames."""
        cloud, offs = like[0], like[1]
        index = like[2] if len(like) > 2 else None
        if index is not None and (
            len(index.shape) != 1
            or index.dtype != ti.i32
            or index.shape[0] < max((a + n for a, _, n, _, _ in segments), default=0)
        ):
            raise ValueError(
                f"GridField.forward_segments: like's index must be an i32 ndarray with a row per "
                f"x row, got {tuple(index.shape)} {index.dtype}"
            )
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

    def forward_segments(self, x, out, segments, save: bool = True, warped=None, static: bool = False, like=None):
        """All segments in one launch (see Field.forward_segments). ``static``: the cell rows of
        each segment are stored beside x on its first evaluation and reused after (no hash
        probes, no tape copies). ``like``: the hints of Field.forward_segments; a point still
        in its hint point's cell takes that cell's stored row instead of probing."""
        for a, name in ((x, "x"), (out, "out")) + (((warped, "warped"),) if warped is not None else ()):
            if len(a.shape) != 2 or a.shape[1] != 3:
                raise ValueError(f"GridField.forward_segments: {name} must be (R, 3), got {tuple(a.shape)}")
        if warped is not None and tuple(warped.shape) != tuple(out.shape):
            raise ValueError(
                f"GridField.forward_segments: warped {tuple(warped.shape)} must match out {tuple(out.shape)}"
            )
        for x_off, out_off, n, t, d in segments:
            if n < 0 or x_off < 0 or out_off < 0 or x_off + n > x.shape[0] or out_off + n > out.shape[0]:
                raise ValueError(
                    f"GridField.forward_segments: segment ({x_off}, {out_off}, {n}) outside x "
                    f"{tuple(x.shape)} or out {tuple(out.shape)}"
                )
        sr = self._static_rows(x, segments) if static else None
        hi = self._hints(like, segments) if (like is not None and sr is None) else None
        o = self.origin
        if sr is not None:  # both directions of one range in one pass, rows beside x
            seg, segw, S, N, p_range = self._static_table(segments, sr[1])
            xs, rows = x, sr[0]
            if S:
                make_forward_static(self.L, warped is not None)(
                    x,
                    out,
                    self.params,
                    self._keys,
                    self._vals,
                    self._cellv,
                    self._inv_cells,
                    rows,
                    warped if warped is not None else self._dummy,
                    seg,
                    segw,
                    S,
                    N,
                    float(o[0]),
                    float(o[1]),
                    float(o[2]),
                    self.mask,
                    self.gain,
                )
        else:
            seg, segw, S, N, p_range = self._table(segments, hi[2] if hi else None)
            cap = 1 << max(4, (N - 1).bit_length())  # tape buffers in a few sizes, reused across steps
            xs = self._take((cap, 3)) if save else self._dummy
            rows = self._take((cap, 2 * self.L), ti.i32) if save else self._dummy_rows
            if S:
                indexed = hi is not None and hi[3] is not None
                make_forward(bool(save), self.L, warped is not None, hi is not None, indexed)(
                    x,
                    out,
                    self.params,
                    self._keys,
                    self._vals,
                    self._cellv,
                    self._inv_cells,
                    xs,
                    rows,
                    warped if warped is not None else self._dummy,
                    seg,
                    hi[0] if hi else self._dummy,
                    hi[1] if hi else self._dummy_rows,
                    hi[3] if indexed else self._dummy_idx,
                    segw,
                    S,
                    N,
                    float(o[0]),
                    float(o[1]),
                    float(o[2]),
                    self.mask,
                    self.gain,
                )
        if sr is not None:
            for (x_off, _, n, t, _), k in zip(segments, sr[1]):
                if not k:
                    fl0, _, fl1, _ = self._frames_at(t)
                    sr[2][(x_off, n)] = (fl0, fl1)
        if not save:
            return None
        self._tape.append(
            (
                xs,
                rows,
                seg,
                segw,
                S,
                N,
                sr is not None,
                p_range,
                max((a + n for a, _, n, _, _ in segments), default=0),
                max((b + n for _, b, n, _, _ in segments), default=0),
            )
        )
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
            raise ValueError(
                f"GridField.backward: grad_out has shape {tuple(grad_out.shape)}, the saved "
                f"evaluation needs ({out_rows}, 3)"
            )
        if grad_x is not None and (len(grad_x.shape) != 2 or grad_x.shape[1] != 3 or grad_x.shape[0] < x_rows):
            raise ValueError(f"GridField.backward: grad_x has shape {tuple(grad_x.shape)}, expected ({x_rows}, 3)")
        if S == 0 or N == 0:
            return
        o = self.origin
        make_backward(self.L, self._chunks, static)(
            xs,
            rows,
            grad_out,
            self.params,
            self.grads,
            self._part,
            grad_x if grad_x is not None else self._dummy,
            int(grad_x is not None),
            int(bool(through)),
            self._cellv,
            self._inv_cells,
            seg,
            segw,
            S,
            N,
            float(o[0]),
            float(o[1]),
            float(o[2]),
            self.gain,
        )
        lo, hi = self._touched
        self._touched = (min(lo, p_range[0]), max(hi, p_range[1]))
        if self._chunks > 1:  # part now holds gradient in this range: fold it in finish_backward
            lo, hi = self._dirty
            self._dirty = (min(lo, p_range[0]), max(hi, p_range[1]))

    def backward(self, handle, grad_out, grad_x=None, through: bool = False) -> None:
        if handle is not None and 0 <= handle < len(self._tape):
            n = self._tape[handle][5]
            if tuple(grad_out.shape) != (n, 3):
                raise ValueError(
                    f"GridField.backward: grad_out has shape {tuple(grad_out.shape)}, the saved evaluation ({n}, 3)"
                )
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
            make_fold(self._chunks)(self._part, self.grads, lo, hi)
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
        return float(
            make_prior(bufs)(
                self._nbr,
                self._inv_h2,
                self._dec_w,
                self.params,
                self.grads,
                self._part,
                lo // 6,
                hi // 6,
                w_s,
                w_t / n,
                w_d,
                self.gain * self.gain,
            )
        )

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
        return {
            "smooth": self._prior(o["smooth"], 0.0, 0.0),
            "temporal": self._prior(0.0, o["temporal"], 0.0),
            "decay": self._prior(0.0, 0.0, o["decay"]),
        }
