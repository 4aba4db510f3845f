"""A sliding-window fit that follows new frames (``taichi_flow.Stream``): live flow and tracks.

Each update takes the frames that arrived since the last one (at most ``window - 1``), appends them
to a window of the last ``window`` frames and refines a grid field of that window for ``budget``
seconds of optimiser steps (``Fitter.step``, the fit loop's step). The field is built anew for
every window (its vertices follow the window's points) and warm-started from the previous
window's: each vertex takes the previous field's displacements at its place and frame, frames
past the previous window continue its last frame (``chunked.grid_warm_params``, what ``--chunk``
does between chunks). The rigid guide runs only on the new pairs (consecutive frames); the
guesses of older pairs are kept with their frames, so a window's guide is assembled, not
recomputed.

Results: a new frame's backward flow (towards the frame before it) and the previous frame's
forward flow (towards the new frame), metres in each frame's own coordinates, as flow.npz
holds them (docs/formats.md), and the tracks carried to the new frame by that forward flow.

Keeping up: ``offer`` (thread-safe, never blocks) holds at most ``queue`` frames that wait for
the next ``update``; a frame offered while the queue is full pushes out the oldest waiting one,
which is dropped and counted (``dropped``). ``push`` offers a frame and updates at once.

Memory: a window's arrays are Taichi ndarrays (freed with their field and fitter, which the next
window replaces); the stream keeps the window's frames, the tracks' positions per frame (Q x 3
floats a frame, and Q of their confidence and visibility) and nothing else that grows.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from dataclasses import dataclass, replace

import numpy as np

from capture.sequence import Sequence

from taichi_flow.errors import UserError
from taichi_flow.fitting.loop import FitConfig, make_units, resolve
from taichi_flow.units import Units


class StreamError(UserError, ValueError):
    """A stream could not take a frame (no points, no intrinsics for a depth frame, ...)."""


@dataclass
class StreamResult:
    """What one frame's update gave."""

    index: int  # the frame's index (the capture Frame's, or the count of frames offered)
    time: float  # seconds
    points: np.ndarray  # (N, 3) float32 metres: the frame's fitted points
    pixels: np.ndarray | None  # (N, 2) int32 (row, col) for a depth frame
    flow_back: np.ndarray  # (N, 3) float32 metres: backward flow towards the previous frame
    prev_index: int  # the previous frame's index
    prev_points: np.ndarray  # (N_prev, 3) float32 metres: the previous frame's fitted points
    prev_pixels: np.ndarray | None  # (N_prev, 2) int32 for a depth frame
    prev_flow: np.ndarray  # (N_prev, 3) float32 metres: the previous frame's forward flow, to this frame
    tracks: np.ndarray | None  # (Q, 3) float32 metres: the tracks' positions in this frame
    latency: float  # seconds from the frame's arrival (offer) to this result
    steps: int  # optimiser steps of the update that refined it
    dropped: int  # frames dropped so far


@dataclass(eq=False)
class _Item:
    index: int
    time: float
    points: np.ndarray  # float32 metres
    pixels: np.ndarray | None
    arrived: float
    model: np.ndarray | None = None  # float64 model units
    # the guide's guesses (model units) towards the next / previous frame, and their weights
    fw: np.ndarray | None = None
    wf: np.ndarray | None = None
    bw: np.ndarray | None = None
    wb: np.ndarray | None = None
    occ: list | None = None  # per level: the packed (i, j, k) cells its points occupy (the stream's origin)


# the stream's Adam learning rate over the fit's (FitConfig.lr): a window gets a few steps, not a
# fit's hundreds (BENCHMARKS.md "Live")
LR_GAIN = 5.0


class Stream:
    """A sliding-window fit over the last ``window`` frames (see the module docstring).

    config: a ``FitConfig`` (default: ``preset='auto'``, the grid field; only the grid field
    streams), resolved once on the first two frames (preset, cells, truncation radii, guide);
    ``guide``: "rigid" or "off" (default: the resolved config's: rigid where it has a rigid
    part, off otherwise). budget: seconds of optimiser steps per update (``min_steps`` at
    least, ``max_steps`` at most); lr: Adam's learning rate (default ``LR_GAIN`` x the config's).
    queue: frames waiting at most (default ``window - 1``).
    intrinsics: (3, 3) K for capture Frames with depth; preprocessing: ``capture.preprocess``
    options for them (voxel_size, depth_range, workspace, ...). tracks: the number of track
    query points sampled from the first frame (seeded), or a (Q, 3) array of them (metres).
    ``intrinsics`` may be a callable giving K, called at the first depth frame."""

    def __init__(
        self,
        window: int = 5,
        budget: float = 0.3,
        *,
        config: FitConfig | None = None,
        guide: str | None = None,
        min_steps: int = 5,
        max_steps: int | None = None,
        queue: int | None = None,
        intrinsics=None,
        preprocessing: dict | None = None,
        tracks=256,
        seed: int = 0,
        lr: float | None = None,
    ):
        if not (isinstance(window, int) and window >= 2):
            raise ValueError(f"Stream: window must be an integer >= 2 frames, got {window!r}")
        if not (isinstance(budget, (int, float)) and math.isfinite(budget) and budget >= 0):
            raise ValueError(f"Stream: budget must be seconds >= 0, got {budget!r}")
        if guide not in (None, "rigid", "off"):
            raise ValueError(f"Stream: guide must be 'rigid' or 'off', got {guide!r}")
        self.window, self.budget = window, float(budget)
        self.min_steps, self.max_steps = int(min_steps), max_steps
        self.queue = int(queue) if queue is not None else window - 1
        if self.queue < 1:
            raise ValueError(f"Stream: queue must be >= 1, got {queue!r}")
        base = config or FitConfig(progress=False)
        if base.field not in ("auto", "grid"):
            raise ValueError(f"Stream: only the grid field streams, got field {base.field!r}")
        self._base = replace(base, field="grid", progress=False)
        self._guide_choice = guide
        self.cfg: FitConfig | None = None  # resolved on the first two frames
        self.units: Units | None = None
        self.guide = None
        self._K = intrinsics  # an array, or a callable giving it at the first depth frame
        self.K = None
        self._pre_options = dict(preprocessing or {})
        self._pre = None
        self._tracks_opt = tracks
        self.seed = int(seed)
        self.lr = lr  # None: LR_GAIN x the config's
        self._pending: collections.deque = collections.deque()
        self._lock = threading.Lock()
        self._win: collections.deque = collections.deque(maxlen=window)
        self._prev = None  # the previous window's field: {"params", "state", "field_config"}, its start
        self._count = 0  # frames taken into the stream (sequence index of the next one)
        self._offered = 0
        self._last_index = -1
        self.dropped = 0
        self.frames = 0  # frames refined (results given)
        self.updates = 0
        self.steps = 0
        self.track_points: list = []  # per refined frame: (Q, 3) float32 metres
        self.track_frames: list = []  # their frame indices
        self.track_steps: list = []  # per track step: its confidence (Q,) float32 (_track_step)
        self.track_seen: list = []  # per refined depth frame: (visible (Q,), occluded (Q,)) (_track_seen)
        self._depths: dict = {}  # a depth frame's index -> its depth image, until its tracks are carried
        self.info: dict = {}
        self._origin = None  # the grid's origin (model units), fixed while every point lies above it
        self._verts: dict = {}  # (frame indices of a frame's neighbourhood, level) -> its packed vertices

    # ---- taking frames -----------------------------------------------------------------
    def offer(self, frame, arrived: float | None = None) -> None:
        """Queue a frame (a capture Frame, or (N, 3) points in metres) for the next ``update``;
        never blocks. When ``queue`` frames already wait, the oldest is dropped (counted)."""
        t = time.perf_counter() if arrived is None else float(arrived)
        with self._lock:
            self._pending.append((frame, t, self._offered))
            self._offered += 1
            while len(self._pending) > self.queue:
                self._pending.popleft()
                self.dropped += 1

    def waiting(self) -> int:
        with self._lock:
            return len(self._pending)

    def push(self, frame, arrived: float | None = None) -> StreamResult | None:
        """Offer ``frame`` and update: the frame's result (None for the very first frame, which
        has no pair yet, or when it was dropped)."""
        self.offer(frame, arrived)
        res = self.update()
        return res[-1] if res else None

    def update(self) -> list:
        """Refine the window with the frames waiting (none: nothing to do); their results, oldest
        first (a first frame alone gives none)."""
        with self._lock:
            taken = list(self._pending)
            self._pending.clear()
        items = [it for it in (self._prepare(f, t, k) for f, t, k in taken) if it is not None]
        if not items:
            return []
        if self._count == 0 and not self.track_points:
            self._start_tracks(items[0])
        if self.cfg is None:
            first = list(self._win) + items
            if len(first) < 2:
                self._win.extend(items)
                self._count += len(items)
                return []
            self._setup(first[:2])
            for it in self._win:
                it.model = self.units.to_model(it.points)
        new = []
        for it in items:
            it.model = self.units.to_model(it.points)
            if self._win:
                self._guess(self._win[-1], it)
            self._win.append(it)
            self._count += 1
            new.append(it)
        if len(self._win) < 2:
            return []
        return self._refine(new)

    def warmup(self) -> float:
        """Compile the step's kernels (and import what the set-up imports) on a small made-up
        depth recording (a table and a sliding box, 80 x 60 pixels) run through a stream of the
        same window and options; this stream's own state is left as it was. Returns the seconds
        it took: what the first real frame would otherwise wait for."""
        from capture.recording import Frame

        t0 = time.perf_counter()
        H, W = 60, 80
        K = np.array([[70.0, 0, W / 2], [0, 70.0, H / 2], [0, 0, 1]])
        probe = Stream(
            window=self.window,
            budget=0.0,
            config=self._base,
            guide=self._guide_choice,
            min_steps=2,
            queue=self.window,
            intrinsics=K,
            tracks=8,
        )
        for k in range(self.window + 1):
            depth = np.full((H, W), 0.8, np.float32)
            c = 20 + 2 * k
            depth[20:40, c : c + 16] = 0.7
            probe.push(Frame(index=k, time=k / 15.0, depth=depth))
        return time.perf_counter() - t0

    # ---- the frames ----------------------------------------------------------------------
    def _prepare(self, frame, arrived: float, k: int):
        """(points, pixels, index, time) of a frame, capped; None for a frame without points."""
        pixels, index, t = None, k, None
        if isinstance(frame, np.ndarray) or isinstance(frame, (list, tuple)):
            pts = np.asarray(frame, np.float32).reshape(-1, 3)
        elif getattr(frame, "depth", None) is not None:
            if self.K is None and self._K is not None:
                K = self._K() if callable(self._K) else self._K
                self.K = None if K is None else np.asarray(K, np.float64).reshape(3, 3)
            if self.K is None:
                raise StreamError("Stream: a depth frame needs the camera's intrinsics (Stream(intrinsics=K))")
            pre = self._preprocessing(frame.depth)
            pts, _, pixels = pre.rgbd_points(np.asarray(frame.depth, np.float32), None, self.K)
            idx = pre.filter(pts, frame.index)
            pts, pixels = pts[idx], pixels[idx]
            index, t = int(frame.index), float(frame.time)
        elif getattr(frame, "points", None) is not None:
            pts = np.asarray(frame.points, np.float32).reshape(-1, 3)
            pre = self._preprocessing(None)
            pts = pts[pre.filter(pts, frame.index)]
            index, t = int(frame.index), float(frame.time)
        else:
            raise StreamError(f"Stream: cannot read points from {type(frame).__name__}")
        ok = np.isfinite(pts).all(1)
        pts = pts[ok]
        pixels = None if pixels is None else pixels[ok]
        if len(pts) == 0:
            self.info["empty_frames"] = self.info.get("empty_frames", 0) + 1
            return None
        if index <= self._last_index:  # indices only grow (a source that restarted its count)
            index = self._last_index + 1
        self._last_index = index
        cap = self._cap()
        if cap is not None and len(pts) > cap:
            from capture.preprocess import cap_indices

            sel = cap_indices(len(pts), cap, self.seed, index)
            pts = pts[sel]
            pixels = None if pixels is None else pixels[sel]
        t = float(index) if t is None else t
        if pixels is not None:  # the tracks' visibility at this frame is tested on it (_refine)
            self._depths[index] = frame.depth
        return _Item(index, t, np.ascontiguousarray(pts), pixels, arrived)

    def _preprocessing(self, depth):
        if self._pre is None:
            from capture.preprocess import Preprocessing

            opts = dict(self._pre_options)
            self._pre = Preprocessing("stream", depth is not None, seed=self.seed, **opts)
            if depth is not None:
                self._pre.choose_depth_range([np.asarray(depth, np.float32)])
        return self._pre

    def _cap(self):
        if self.cfg is not None:
            return self.cfg.points_cap
        from taichi_flow.fitting import presets

        cfg = self._base
        if cfg.max_points is not None:
            return cfg.max_points or None
        kind = cfg.preset if cfg.preset != "auto" else ("tabletop" if self._K is not None else "lidar")
        return presets.get(kind).max_points

    # ---- the set-up on the first pair --------------------------------------------------
    def _setup(self, pair):
        from taichi_flow.engine import runtime
        from taichi_flow.fitting import presets

        seq = Sequence(
            points=[it.points for it in pair],
            times=[0.0, 1.0],
            pixels=None if pair[0].pixels is None else [it.pixels for it in pair],
            intrinsics=self.K,
            source="stream",
        )
        cfg = resolve(self._base, seq)
        if self._guide_choice is not None:
            guide = self._guide_choice
        else:
            guide = "rigid" if "rigid" in presets.guide_parts(cfg.guide) else "off"
        self.cfg = cfg = replace(cfg, guide=guide)
        self.guide = None if guide == "off" else guide
        self.units = make_units(seq, replace(cfg, center=False))
        self.units.frame_positions = None
        radii = cfg.radii or [math.sqrt(cfg.objective.tau) / self.units.scale]
        self._tau = float((radii[-1] * self.units.scale) ** 2)
        self._tau_wide = float((radii[0] * self.units.scale) ** 2) if len(radii) > 1 else None
        if not (runtime.is_initialized() and cfg.arch == "auto" and runtime.info()["fp"] == cfg.fp):
            runtime.init(cfg.arch, cfg.fp)
        self.info.update(preset=cfg.preset, guide=guide, radii_m=list(radii), cells=cfg.field_config().get("cells"))

    def _guess(self, a: _Item, b: _Item):
        """The guide's guesses between consecutive frames a and b (model units), kept on them."""
        na, nb = len(a.model), len(b.model)
        if self.guide is None:
            a.fw, a.wf = np.zeros((na, 3)), np.zeros(na)
            b.bw, b.wb = np.zeros((nb, 3)), np.zeros(nb)
            return
        from taichi_flow.fitting.guides import rigid as rigid_guide

        t0 = time.perf_counter()
        frames = [a.model, b.model]
        g = rigid_guide.rigid_guide(frames, rigid_guide.options_for(frames, self.cfg.preset, self.units.scale))
        a.fw, a.wf = np.asarray(g.forward[0], np.float64), np.asarray(g.wf[0], np.float64)
        b.bw, b.wb = np.asarray(g.backward[1], np.float64), np.asarray(g.wb[1], np.float64)
        self.info["guide_seconds"] = self.info.get("guide_seconds", 0.0) + time.perf_counter() - t0

    def _window_guide(self, win):
        from taichi_flow.fitting.guides.rigid import Guide

        fw, wf, bw, wb = [], [], [], []
        for j, it in enumerate(win):
            n = len(it.model)
            last, first = j == len(win) - 1, j == 0
            fw.append(np.zeros((n, 3)) if last or it.fw is None else it.fw)
            wf.append(np.zeros(n) if last or it.wf is None else it.wf)
            bw.append(np.zeros((n, 3)) if first or it.bw is None else it.bw)
            wb.append(np.zeros(n) if first or it.wb is None else it.wb)
        return Guide(forward=fw, backward=bw, wf=wf, wb=wb, clusters=[])

    # ---- one window's refinement --------------------------------------------------------
    def _refine(self, new):
        from taichi_flow.engine import kernels
        from taichi_flow.engine.fitter import Fitter
        from taichi_flow.engine.objective import Objective
        from taichi_flow.fitting.chunked import grid_warm_params

        cfg, units = self.cfg, self.units
        win = list(self._win)
        T = len(win)
        start = self._count - T  # the window's first frame, in the stream's frame count
        models = [it.model for it in win]
        field = self._field(win)
        if self._prev is not None:
            prev, prev_start = self._prev
            field.load_params(grid_warm_params(prev, prev_start, field, start))
        frames_ti = [kernels.from_numpy(p) for p in models]
        guide = self._window_guide(win) if self.guide is not None else None
        obj = replace(cfg.objective, tau=self._tau)
        if guide is not None:
            obj = replace(obj, guide_weight=float(cfg.guide_final_weight))
        wide = None
        if self._tau_wide is not None:
            wide = replace(obj, tau=self._tau_wide)
            if guide is not None:
                wide = replace(wide, guide_weight=float(cfg.guide_weight))
        lr = self.lr if self.lr is not None else LR_GAIN * cfg.lr
        fitter = Fitter(field, frames_ti, wide or obj, lr=lr, guide=guide)
        nw = fitter.num_windows
        # the windows holding the new frames first (the last windows), then the rest in turn
        order = list(range(nw - 1, -1, -1))
        t0 = time.perf_counter()
        steps, bad = 0, None
        narrowed = wide is None
        while True:
            el = time.perf_counter() - t0
            if steps >= self.min_steps and el >= self.budget:
                break
            if self.max_steps is not None and steps >= self.max_steps:
                break
            if not narrowed and (el >= 0.4 * self.budget and steps >= max(self.min_steps // 2, 1)):
                fitter.objective = Objective(field, frames_ti, obj, guide=guide)
                narrowed = True
            res = fitter.step(order[steps % nw], lr, divergence_cost=cfg.divergence_cost)
            steps += 1
            if not res.ok:
                bad = res.status
                break
        if bad is not None:
            self.info["bad_steps"] = self.info.get("bad_steps", 0) + 1
        self.steps += steps
        self.updates += 1
        # the results, frame by frame (new frames are the window's last)
        out = []
        now_q = None
        for k, it in enumerate(new):
            j = T - len(new) + k  # the new frames are the window's last
            if j == 0:  # the stream's first frame: no pair yet
                continue
            prev_it = win[j - 1]
            tb = units.time(j, T)
            ta = units.time(j - 1, T)
            back = units.flow_to_metres(field.evaluate(it.model, tb, -1.0)).astype(np.float32)
            fwd = units.flow_to_metres(field.evaluate(prev_it.model, ta, +1.0)).astype(np.float32)
            tracks = None
            if self.track_points:
                q = self.track_points[-1]
                now_q = q + units.flow_to_metres(field.evaluate(units.to_model(q), ta, +1.0)).astype(np.float32)
                self.track_steps.append(self._track_step(field, T, j - 1, q, now_q - q, it.points))
                self._track_seen(now_q, self._depths.pop(it.index, None))
                self.track_points.append(now_q)
                self.track_frames.append(it.index)
                tracks = now_q
            self.frames += 1
            self._depths.pop(it.index, None)
            out.append(
                StreamResult(
                    index=it.index,
                    time=it.time,
                    points=it.points,
                    pixels=it.pixels,
                    flow_back=back,
                    prev_index=prev_it.index,
                    prev_points=prev_it.points,
                    prev_pixels=prev_it.pixels,
                    prev_flow=fwd,
                    tracks=tracks,
                    latency=time.perf_counter() - it.arrived,
                    steps=steps,
                    dropped=self.dropped,
                )
            )
        self._prev = (
            {"params": field.params.to_numpy(), "state": field.state(), "field_config": field.config()},
            start,
        )
        del fitter, field, frames_ti
        return out

    def _field(self, win):
        """The window's GridField: the vertices ``build_vertices`` would store (frame k: the corners
        of the cells that frames k - reach .. k + reach occupy, dilated by margin), from each
        frame's occupied cells (found once, when it arrives) and each frame's vertex set (kept
        while its neighbourhood stays in the window), on one origin for the whole stream."""
        from taichi_flow.engine.fields.grid import DEFAULTS, GridField
        from taichi_flow.engine.fields.grid_layout import COORD_MAX, CORNERS, dilation, pack, unpack_ijk as unpack

        fc = dict(self.cfg.field_config())
        fc.pop("kind", None)
        opts = {**DEFAULTS, **fc}
        cells, reach, margin = [float(h) for h in opts["cells"]], int(opts["reach"]), int(opts["margin"])
        L, T = len(cells), len(win)
        lo = np.min([it.model.min(0) for it in win], 0)
        hi = np.max([it.model.max(0) for it in win], 0)
        pad = (margin + 2) * max(cells)
        if (
            self._origin is None
            or np.any(lo - pad < self._origin)
            or np.any((hi - self._origin) / min(cells) > COORD_MAX / 2)
        ):
            self._origin = lo - pad - 2.0 * self.units.scale  # 2 m of slack below the first points
            self._verts.clear()
            for it in win:
                it.occ = None
        origin = self._origin
        dil = dilation(margin) if margin else None
        zero = np.zeros(1, np.int64)

        for it in win:
            if it.occ is None:
                it.occ = []
                for h in cells:
                    c = np.floor((it.model - origin) / h).astype(np.int64)
                    it.occ.append(np.unique(pack(zero, c[:, 0], c[:, 1], c[:, 2])))
        keep = {it.index for it in win}
        self._verts = {k: v for k, v in self._verts.items() if set(k[0]) <= keep}
        ijk_all, fl_all = [], []
        for k in range(T):
            nb = tuple(win[j].index for j in range(max(0, k - reach), min(T, k + reach + 1)))
            for lv in range(L):
                v = self._verts.get((nb, lv))
                if v is None:
                    occ = np.unique(
                        np.concatenate([win[j].occ[lv] for j in range(max(0, k - reach), min(T, k + reach + 1))])
                    )
                    c = unpack(occ)
                    if dil is not None:
                        c = unpack(np.unique(pack(zero, *((c[:, None, :] + dil[None]).reshape(-1, 3).T))))
                    corners = (c[:, None, :] + CORNERS[None]).reshape(-1, 3)
                    v = self._verts[(nb, lv)] = unpack(
                        np.unique(pack(zero, corners[:, 0], corners[:, 1], corners[:, 2]))
                    )
                ijk_all.append(v)
                fl_all.append(np.full(len(v), k * L + lv, np.int64))
        ijk = np.concatenate(ijk_all)
        fl = np.concatenate(fl_all)
        order = np.argsort(pack(fl, ijk[:, 0], ijk[:, 1], ijk[:, 2]), kind="stable")
        n_ref = float(np.mean([len(it.model) for it in win]))
        return GridField(T, origin, ijk[order].astype(np.int32), fl[order].astype(np.int32), n_ref, **fc)

    # ---- tracks ---------------------------------------------------------------------------
    def _start_tracks(self, first: _Item):
        q = self._tracks_opt
        if q is None or (isinstance(q, int) and q <= 0):
            return
        if isinstance(q, int):
            rng = np.random.default_rng(self.seed)
            sel = np.sort(rng.choice(len(first.points), size=min(q, len(first.points)), replace=False))
            pts = first.points[sel]
        else:
            pts = np.asarray(q, np.float32).reshape(-1, 3)
        self.track_points = [np.asarray(pts, np.float32)]
        self.track_frames = [first.index]
        self._track_seen(self.track_points[0], self._depths.pop(first.index, None))

    def _track_step(self, field, T: int, frame: int, points, flow, next_points):
        """The confidence (Q,) of the track step ``points`` + ``flow`` from window frame ``frame``
        to the next (``next_points`` its fitted points), taken with the window's ``field``: 1 here;
        ``taichi_flow.Stream`` (analysis/stream_tracks.py) gives analysis/confidence.py's."""
        return np.ones(len(points), np.float32)

    def _track_seen(self, points, depth) -> None:
        """Record the tracks' visibility at a depth frame (``track_seen``); nothing here, and
        nothing without a depth image (``taichi_flow.Stream``: analysis/stream_tracks.py)."""

    def tracks(self) -> dict | None:
        """The tracks so far: {"points" (T, Q, 3) float32 metres, "frames" (T,) frame indices,
        "query_frame" (Q,) (all the first frame's), "confidence" (T, Q) float32 (each step's
        ``_track_step`` multiplied along the track from the first frame, as the offline
        tracks.npz has it), and from depth frames "visible" and "occluded" (T, Q) bool
        (``_track_seen``)}; None without tracks."""
        if not self.track_points:
            return None
        Q = self.track_points[0].shape[0]
        out = {
            "points": np.stack(self.track_points),
            "frames": np.asarray(self.track_frames, np.int64),
            "query_frame": np.zeros(Q, np.int32),
            "confidence": np.cumprod([np.ones(Q, np.float32), *self.track_steps], axis=0).astype(np.float32),
        }
        if self.track_seen and len(self.track_seen) == len(self.track_points):
            out["visible"] = np.stack([v for v, _ in self.track_seen])
            out["occluded"] = np.stack([o for _, o in self.track_seen])
        return out
