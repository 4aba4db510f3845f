"""A sliding-window fit that follows new frames (``taichi_flow.Stream``): live flow and tracks.

Each update takes every frame that arrived since the last one (a batch), appends them to a
window of the last ``window`` frames (a batch of ``window`` frames or more gets the frame before
it alone, so the window holds the batch and one more) and refines a grid field of that window for
``budget`` seconds of optimiser steps (``Fitter.step``, the fit loop's step), first over the
objective windows that hold the new pairs (``window_order``: each new pair gets a step at least).
The field is built anew for every window (its vertices follow the window's points) but from
pieces kept per frame while the frame is in the window: its occupied cells, each frame's vertex
set, cell table and neighbours at each level (``_block``, ``_link``) and the Chamfer's grid of its
points (``PointStack`` parts); only the hash over the window's cells is rebuilt. It is
warm-started from the previous window's field: each vertex takes the previous field's
displacements at its place and frame, frames past the previous window continue its last frame
(what ``chunked.grid_warm_params`` does between ``--chunk`` chunks; on the stream's one origin a
key lookup). The guide runs only on the new pairs (consecutive frames); the guesses of older
pairs are kept with their frames, so a window's guide is assembled, not recomputed. The colour
flow's guide (RGB-D frames with colour) runs in a worker thread while the window's field is
built, and seeds the new pairs' flows before the steps (``_seed``): the warm start has nothing
of a pair whose frames are both new, and an update's few steps move a flow little.

Results: a new frame's backward flow (towards the frame before it) and the previous frame's
forward flow (towards the new frame), metres in each frame's own coordinates, as flow.npz
holds them (docs/formats.md), and the tracks carried to the new frame by that forward flow.

Keeping up: ``offer`` (thread-safe, never blocks) holds at most ``queue`` frames that wait for
the next ``update``; a frame offered while the queue is full pushes out the oldest waiting one,
which is dropped and counted (``dropped``). ``push`` offers a frame and updates at once. The
updates measure their own costs (seconds per step, and per frame taken of everything else) and
the frames' arrival rate: an update takes at most the newest frames it can refine within
``max_update`` seconds (the older waiting ones are dropped, counted), and its steps get
``budget`` seconds, or less when the frames arrive faster than that leaves time for (the
batch's arrival time less the update's other work), so that batches do not grow from update to
update; ``min_steps`` steps always.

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
    stacks: dict | None = None  # the Chamfer's grid of its points, per truncation (PointStack parts)
    gray: np.ndarray | None = None  # a depth frame's gray image and masked depth, until its pair's colour flow
    depth: np.ndarray | None = None
    guessing: bool = False  # its pair with the frame before it is with the guide (_start_guesses)


# frames waiting at most by default: about a second of a 15 fps camera, so that a burst (or an
# update slower than the arrivals) is taken in one batch instead of dropped
QUEUE = 16

# the guides a stream runs on each new pair (None: from the resolved config, see Stream): the
# rigid clusters' registrations, or the colour flow lifted through the depth (capture/appearance.py,
# RGB-D frames with colour); the deformation graph (nonrigid) is seconds a pair, too slow to follow
GUIDES = (None, "rigid", "appearance", "off")

# the DIS preset of the stream's colour flow: on the synthetic tabletop "fast" and "ultrafast"
# guesses are worse than no motion at all, "medium" halves the error (BENCHMARKS.md "Live")
APPEARANCE_PRESET = "medium"

# the levels (coarse to fine: the grid field's cells) the new pairs' flows are seeded on from the
# colour flow's guesses (Stream._seed, seed_level "auto"): the middle one (4 cm on the tabletop);
# the coarse one, all three, or the middle and fine ones seeded worse (BENCHMARKS.md "Live")
SEED_LEVELS = (1,)

# the stream's Adam learning rate over the fit's (FitConfig.lr): a window gets a few steps, not a
# fit's hundreds (BENCHMARKS.md "Live")
LR_GAIN = 5.0
# ... and half that where the new pairs are seeded from the guide (seed_level): their flows start
# near their end, and the larger steps move them off it (BENCHMARKS.md "Live")
SEEDED_LR_GAIN = 2.5


def window_order(num_windows: int, W: int, first_pair: int, cover: bool = False) -> list:
    """The order an update steps its objective windows in (window a holds frames a .. a + W - 1):
    first the windows that hold the new pairs (from frame ``first_pair`` on), newest first, one in
    every W - 1 (consecutive ones share a frame, so every new pair is in one of them), then every
    other window, newest first in the same strides. ``cover``: the first group alone."""
    stride = max(W - 1, 1)
    last = num_windows - 1
    target = min(max(first_pair, 0), last)
    first = list(range(last, target, -stride))
    if not first or first[-1] > target:
        first.append(target)
    if cover:
        return first
    taken = set(first)
    rest = [a for off in range(stride) for a in range(last - off, -1, -stride) if a not in taken]
    return first + rest


# a block's box of cells at most this many (bytes of its dense lookup arrays: ~10 a cell); larger
# boxes take the sorted-key path
DENSE_BLOCK_CELLS = 1 << 23


def _dense_block(c: np.ndarray):
    """A block (``Stream._block``) from its occupied cells c (n, 3) int64 (repeats allowed), on a
    dense box of cells around them: the vertices (the 8 corners of each cell), the cells with at
    least one vertex as corner, their corner ids and the vertices' spatial neighbours are array
    shifts and gathers there instead of sorts and searches; the same arrays ``build_cells`` and
    ``neighbour_table`` give (sorted keys: C order is the packed key's order). None when the box
    is too large."""
    from taichi_flow.engine.fields.grid_layout import CORNERS, pack

    lo = c.min(0) - 1  # cells reach down to a vertex - 1 >= the lowest occupied cell - 1
    shape = tuple(int(x) for x in c.max(0) + 2 - lo + 1)  # vertices up to the highest cell + 1, one cell beyond
    if math.prod(shape) > DENSE_BLOCK_CELLS:
        return None
    X, Y, Z = shape
    occ = np.zeros(shape, bool)
    occ[tuple((c - lo).T)] = True
    vm = np.zeros(shape, bool)
    for a, b, d in CORNERS:  # vertex v = cell + corner
        vm[a:, b:, d:] |= occ[: X - a, : Y - b, : Z - d]
    loc = np.argwhere(vm)
    idx = np.full(shape, -1, np.int64)
    idx[tuple(loc.T)] = np.arange(len(loc))
    cm = np.zeros(shape, bool)
    for a, b, d in CORNERS:  # cell = vertex - corner
        cm[: X - a, : Y - b, : Z - d] |= vm[a:, b:, d:]
    cl = np.argwhere(cm)
    cl = cl[((cl + lo) >= 0).all(1)]
    up = np.array(shape) - 1
    corners = np.full((len(cl), 8), -1, np.int64)
    for n, off in enumerate(CORNERS):
        q = cl + off
        ok = (q <= up).all(1)
        corners[ok, n] = idx[tuple(q[ok].T)]
    nbr = np.full((len(loc), 6), -1, np.int64)
    for n, (ax, step) in enumerate((ax, st) for ax in range(3) for st in (-1, 1)):
        q = loc.copy()
        q[:, ax] += step
        ok = (q[:, ax] >= 0) & (q[:, ax] <= up[ax])
        nbr[ok, n] = idx[tuple(q[ok].T)]
    ijk, cijk = loc + lo, cl + lo
    zero = np.zeros(1, np.int64)
    return {
        "keys": pack(zero, ijk[:, 0], ijk[:, 1], ijk[:, 2]),
        "ijk": ijk,
        "ckeys": pack(zero, cijk[:, 0], cijk[:, 1], cijk[:, 2]),
        "cijk": cijk,
        "corners": corners.astype(np.int32),
        "nbr": nbr.astype(np.int32),
    }


class Stream:
    """A sliding-window fit over the last ``window`` frames (see the module docstring).

    config: a ``FitConfig`` (default: ``preset='auto'``, the grid field; only the grid field
    streams), resolved once on the first two frames (preset, cells, truncation radii, guide);
    ``guide``: "appearance" (the colour flow of each new pair, RGB-D frames with colour), "rigid"
    or "off" (default: from the resolved config's: appearance where it has an appearance part and
    the frames have colour, rigid where it has a rigid part, off otherwise). seed_level: the grid
    levels the new pairs' flows are seeded on from the guide's guesses before the steps (``_seed``;
    "auto": ``SEED_LEVELS`` with the appearance guide, none with the others; None: never).
    budget: seconds of optimiser steps per update at most (``min_steps`` at least, ``max_steps``
    at most; less when frames arrive faster); lr: Adam's learning rate (default ``LR_GAIN`` x the
    config's, ``SEEDED_LR_GAIN`` x with seeding). queue: frames waiting at most (default
    ``QUEUE``, or ``window - 1`` when larger); max_update: seconds an update may take, which
    bounds the frames it takes (None: every waiting frame).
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
        min_steps: int = 1,
        max_steps: int | None = None,
        queue: int | None = None,
        intrinsics=None,
        preprocessing: dict | None = None,
        tracks=256,
        seed: int = 0,
        lr: float | None = None,
        max_update: float | None = 0.6,
        seed_level="auto",
    ):
        if not (isinstance(window, int) and window >= 2):
            raise ValueError(f"Stream: window must be an integer >= 2 frames, got {window!r}")
        if not (isinstance(budget, (int, float)) and math.isfinite(budget) and budget >= 0):
            raise ValueError(f"Stream: budget must be seconds >= 0, got {budget!r}")
        if guide not in GUIDES:
            raise ValueError(f"Stream: guide must be one of {', '.join(g for g in GUIDES if g)}, got {guide!r}")
        if max_update is not None and not (isinstance(max_update, (int, float)) and max_update > 0):
            raise ValueError(f"Stream: max_update must be seconds > 0 or None, got {max_update!r}")
        self.window, self.budget = window, float(budget)
        self.max_update = None if max_update is None else float(max_update)
        self._rate = None  # frames offered per second (moving average)
        self._last_offer = None
        self._frame_cost = None  # an update's seconds besides its steps, per frame it took (moving average)
        self._step_cost = None  # seconds per optimiser step (moving average)
        self._last_step_seconds = 0.0
        self._t_update = 0.0
        self.min_steps, self.max_steps = int(min_steps), max_steps
        self.queue = int(queue) if queue is not None else max(window - 1, QUEUE)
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
        self.lr = lr  # None: LR_GAIN (SEEDED_LR_GAIN with seeding) x the config's
        if seed_level != "auto" and seed_level is not None:
            levels = [seed_level] if isinstance(seed_level, int) else list(seed_level)
            if not levels or not all(isinstance(v, int) and not isinstance(v, bool) for v in levels):
                raise ValueError(f"Stream: seed_level must be 'auto', None, a level or levels, got {seed_level!r}")
        self._seed_choice = seed_level
        self.seed_level = (
            None  # the guide's seeding of the new pairs (_seed): levels, None: off (set up with the guide)
        )
        self._pool = None  # the colour flow's worker thread (_start_guesses)
        self._guessing: list = []  # its jobs for the update under way
        self._pending: collections.deque = collections.deque()
        self._lock = threading.Lock()
        self._win: collections.deque = collections.deque()  # the window's frames (a batch may widen it)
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
        self._verts: dict = {}  # (frame indices of a frame's neighbourhood, level) -> its block (_block)
        self._links: dict = {}  # (two consecutive neighbourhoods, level) -> the same vertex in both (_link)

    # ---- taking frames -----------------------------------------------------------------
    def offer(self, frame, arrived: float | None = None) -> None:
        """Queue a frame (a capture Frame, or (N, 3) points in metres) for the next ``update``;
        never blocks. When ``queue`` frames already wait, the oldest is dropped (counted)."""
        t = time.perf_counter() if arrived is None else float(arrived)
        with self._lock:
            if self._last_offer is not None and t > self._last_offer:
                r = 1.0 / (t - self._last_offer)
                self._rate = r if self._rate is None else 0.8 * self._rate + 0.2 * r
            self._last_offer = t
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
        t_update = time.perf_counter()
        with self._lock:
            taken = list(self._pending)
            self._pending.clear()
            cap = self._batch_cap()
            if len(taken) > cap:  # more than an update can refine in max_update: the oldest go
                self.dropped += len(taken) - cap
                taken = taken[-cap:]
        items = []
        prev = self._win[-1] if self._win and self.guide == "appearance" else None
        for f, t, k in taken:
            it = self._prepare(f, t, k)
            if it is None:
                continue
            if prev is not None:  # its colour flow starts while the next frames are prepared
                self._start_guesses([(prev, it)])
                prev = it
            items.append(it)
        self._add_seconds("prepare_seconds", time.perf_counter() - t_update)
        self._t_update = t_update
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
        new, pairs = [], []
        for it in items:
            it.model = self.units.to_model(it.points)
            if self._win:
                pairs.append((self._win[-1], it))
            self._win.append(it)
            self._count += 1
            new.append(it)
        self._start_guesses(pairs)
        # this update's window: the last ``window`` frames, or every new frame and the one before
        while len(self._win) > max(self.window, len(new) + 1):
            self._win.popleft()
        if len(self._win) < 2:
            return []
        out = self._refine(new)
        while len(self._win) > self.window:  # the next update's context
            self._win.popleft()
        other = time.perf_counter() - self._t_update - self._last_step_seconds
        sample = max(other, 0.0) / len(new)
        self._frame_cost = sample if self._frame_cost is None else 0.7 * self._frame_cost + 0.3 * sample
        return out

    def _batch_cap(self) -> int:
        """The most frames one update takes: what it can refine within ``max_update`` seconds
        (min_steps steps and, per frame, the update's other work, as measured so far)."""
        if self.max_update is None:
            return self.queue
        if self._frame_cost is None or self._step_cost is None:  # nothing measured yet: a window's worth
            return min(self.queue, max(self.window - 1, 1))
        room = self.max_update - self.min_steps * self._step_cost
        return int(min(max(room / max(self._frame_cost, 1e-6), 1), self.queue))

    def _step_budget(self, frames: int) -> float:
        """Seconds of steps for an update of ``frames`` new frames: ``budget``, or less when the
        frames arrive faster: the time they took to arrive less the update's other work (so that
        the next batch is no larger than this one)."""
        if self._rate is None or self._frame_cost is None:
            return self.budget
        return min(self.budget, max(frames / self._rate - frames * self._frame_cost, 0.0))

    def warmup(self) -> float:
        """Compile the step's kernels (and import what the set-up imports) on a small made-up
        depth recording (a table and a sliding box, 80 x 60 pixels) run through a stream of the
        same window and options; this stream's own state is left as it was. Returns the seconds
        it took: what the first real frame would otherwise wait for."""
        from capture.recording import Frame

        t0 = time.perf_counter()
        H, W = 60, 80  # a moving texture on the box: the colour flow's guide compiles too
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
        texture = (np.random.default_rng(0).random((H, W + 2 * (self.window + 1))) * 255).astype(np.uint8)
        for k in range(self.window + 1):
            depth = np.full((H, W), 0.8, np.float32)
            c = 20 + 2 * k
            depth[20:40, c : c + 16] = 0.7
            gray = texture[:, 2 * (self.window + 1) : 2 * (self.window + 1) + W].copy()
            gray[20:40, c : c + 16] = texture[20:40, 2 * (self.window + 1) - 2 * k :][:, :16]
            probe.push(Frame(index=k, time=k / 15.0, depth=depth, color=np.repeat(gray[..., None], 3, 2)))
        probe.close()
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
        it = _Item(index, t, np.ascontiguousarray(pts), pixels, arrived)
        color = getattr(frame, "color", None)
        if pixels is not None and color is not None and self._guide_choice in (None, "appearance"):
            from capture.appearance import to_gray
            from capture.geometry import valid_depth_mask

            d = np.asarray(frame.depth, np.float32)
            it.gray = to_gray(color)
            it.depth = np.where(valid_depth_mask(d, None, self._pre.depth_range), d, 0.0)
        return it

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

        colour = all(it.gray is not None for it in pair)
        point_data = {}
        if colour:  # the first pair's colour flow, so that resolve can choose the appearance guide
            fw, fw_w, bw, bw_w = self._colour_flow(*pair)
            n0, n1 = len(pair[0].points), len(pair[1].points)
            point_data = {
                "guide_fw": [fw, np.zeros((n1, 3), np.float32)],
                "guide_fw_w": [fw_w, np.zeros(n1, np.float32)],
                "guide_bw": [np.zeros((n0, 3), np.float32), bw],
                "guide_bw_w": [np.zeros(n0, np.float32), bw_w],
            }
        seq = Sequence(
            points=[it.points for it in pair],
            times=[0.0, 1.0],
            pixels=None if pair[0].pixels is None else [it.pixels for it in pair],
            intrinsics=self.K,
            source="stream",
            point_data=point_data,
        )
        cfg = resolve(self._base, seq)
        parts = presets.guide_parts(cfg.guide)
        if self._guide_choice is not None:
            guide = self._guide_choice
            if guide == "appearance" and not colour:
                raise StreamError("Stream: the appearance guide needs depth frames with a colour image")
        elif "appearance" in parts and colour:
            guide = "appearance"
        else:
            guide = "rigid" if "rigid" in parts else "off"
        self.cfg = cfg = replace(cfg, guide=guide)
        self.guide = None if guide == "off" else guide
        self.units = make_units(seq, replace(cfg, center=False))
        self.units.frame_positions = None
        radii = cfg.radii or [math.sqrt(cfg.objective.tau) / self.units.scale]
        self._tau = float((radii[-1] * self.units.scale) ** 2)
        self._tau_wide = float((radii[0] * self.units.scale) ** 2) if len(radii) > 1 else None
        if not (runtime.is_initialized() and cfg.arch == "auto" and runtime.info()["fp"] == cfg.fp):
            runtime.init(cfg.arch, cfg.fp)
        seed = self._seed_choice
        if seed == "auto":
            seed = SEED_LEVELS if guide == "appearance" else None
        self.seed_level = None if seed is None else ((seed,) if isinstance(seed, int) else tuple(seed))
        self.info.update(
            preset=cfg.preset,
            guide=guide,
            seed_level=None if self.seed_level is None else list(self.seed_level),
            guide_weight=float(cfg.guide_final_weight) if self.guide is not None else 0.0,
            radii_m=list(radii),
            cells=cfg.field_config().get("cells"),
        )

    def _start_guesses(self, pairs):
        """The guide's guesses of the new pairs (those not started yet): the colour flow's in a
        worker thread (OpenCV's optical flow releases the GIL), while the next frames are prepared
        and the window's field is built (``_join_guesses`` waits for them); the rigid guide's here."""
        pairs = [(a, b) for a, b in pairs if not b.guessing]
        for _, b in pairs:
            b.guessing = True
        if self.guide == "appearance" and pairs:
            if self._pool is None:
                from concurrent.futures import ThreadPoolExecutor

                self._pool = ThreadPoolExecutor(1, thread_name_prefix="taichi-flow-stream-guide")
            self._guessing.append(self._pool.submit(lambda: [self._guess(a, b) for a, b in pairs]))
            return
        for a, b in pairs:
            self._guess(a, b)

    def _join_guesses(self):
        if self._guessing:
            t0 = time.perf_counter()
            jobs, self._guessing = self._guessing, []
            for fut in jobs:
                fut.result()
            self._add_seconds("guide_wait_seconds", time.perf_counter() - t0)

    def close(self) -> None:
        """Stop the guide's worker thread (a stream that is not closed stops it at exit)."""
        self._join_guesses()
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def _colour_flow(self, a: _Item, b: _Item):
        """The colour flow's guesses between consecutive depth frames a and b (metres, each in
        its frame's coordinates; capture.appearance.pair_guesses at their points): fw, fw_w, bw, bw_w."""
        from capture.appearance import AppearanceOptions, pair_guesses

        t0 = time.perf_counter()
        opts = AppearanceOptions(preset=APPEARANCE_PRESET, workers=1)
        fw, fw_w, bw, bw_w, _ = pair_guesses(
            a.gray, b.gray, a.depth, b.depth, self.K, a.pixels, a.points, b.pixels, b.points, opts
        )
        self._add_seconds("guide_seconds", time.perf_counter() - t0)
        return fw, fw_w, bw, bw_w

    def _guess(self, a: _Item, b: _Item):
        """The guide's guesses between consecutive frames a and b (model units), kept on them."""
        na, nb = len(a.points), len(b.points)  # (the colour flow's starts before the frames' model points)
        if self.guide == "appearance" and a.gray is not None and b.gray is not None:
            out = []
            for g, w in zip(*[iter(self._colour_flow(a, b))] * 2):
                w = np.where(np.isfinite(w) & np.isfinite(g).all(1), np.clip(w, 0.0, 1.0), 0.0)
                out.append((np.where(w[:, None] > 0, g, 0.0) * self.units.scale, w))
            (a.fw, a.wf), (b.bw, b.wb) = out
            a.gray = a.depth = None  # the pair is done: only the newest frame's image waits
            return
        if self.guide is None or self.guide == "appearance":  # no guide, or a frame without colour
            a.fw, a.wf = np.zeros((na, 3)), np.zeros(na)
            b.bw, b.wb = np.zeros((nb, 3)), np.zeros(nb)
            return
        from taichi_flow.fitting.guides import rigid as rigid_guide

        t0 = time.perf_counter()
        frames = [a.model, b.model]
        g = rigid_guide.rigid_guide(frames, rigid_guide.options_for(frames, self.cfg.preset, self.units.scale))
        a.fw, a.wf = np.asarray(g.forward[0], np.float64), np.asarray(g.wf[0], np.float64)
        b.bw, b.wb = np.asarray(g.backward[1], np.float64), np.asarray(g.wb[1], np.float64)
        self._add_seconds("guide_seconds", time.perf_counter() - t0)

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

        cfg, units = self.cfg, self.units
        win = list(self._win)
        T = len(win)
        start = self._count - T  # the window's first frame, in the stream's frame count
        models = [it.model for it in win]
        t_build = time.perf_counter()
        field, gkeys = self._field(win, start)
        params = self._warm_params(field, gkeys, start)
        self._join_guesses()  # the new pairs' guesses, from here on
        if self.guide is not None and self.seed_level is not None:
            params = self._seed(field, win, len(new), params)
        field.load_params(params)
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
        gain = SEEDED_LR_GAIN if self.guide is not None and self.seed_level is not None else LR_GAIN
        lr = self.lr if self.lr is not None else gain * cfg.lr
        first = wide or obj
        fitter = Fitter(field, frames_ti, first, lr=lr, guide=guide, stack=self._stack(win, first.tau))
        nw = fitter.num_windows
        order = window_order(nw, fitter.objective.W, T - len(new) - 1)
        min_steps = max(self.min_steps, len(window_order(nw, fitter.objective.W, T - len(new) - 1, cover=True)))
        self._add_seconds("build_seconds", time.perf_counter() - t_build)
        budget = self._step_budget(len(new))
        t0 = time.perf_counter()
        steps, bad = 0, None
        narrowed = wide is None
        while True:
            el = time.perf_counter() - t0
            if steps >= min_steps and el >= budget:
                break
            if self.max_steps is not None and steps >= self.max_steps:
                break
            if not narrowed and (el >= 0.4 * budget and steps >= max(min_steps // 2, 1)):
                fitter.objective = Objective(field, frames_ti, obj, guide=guide, stack=self._stack(win, obj.tau))
                narrowed = True
            res = fitter.step(order[steps % nw], lr, divergence_cost=cfg.divergence_cost)
            steps += 1
            if not res.ok:
                bad = res.status
                break
        self._last_step_seconds = sec = time.perf_counter() - t0
        self._add_seconds("step_seconds", sec)
        per = sec / max(steps, 1)
        self._step_cost = per if self._step_cost is None else 0.7 * self._step_cost + 0.3 * per
        t_out = time.perf_counter()
        if bad is not None:
            self.info["bad_steps"] = self.info.get("bad_steps", 0) + 1
        self.steps += steps
        self.updates += 1
        # the results, frame by frame (new frames are the window's last)
        flows = self._pair_flows(field, win, [T - len(new) + k for k in range(len(new))])
        out = []
        now_q = None
        for k, it in enumerate(new):
            j = T - len(new) + k  # the new frames are the window's last
            if j == 0:  # the stream's first frame: no pair yet
                continue
            prev_it = win[j - 1]
            ta = units.time(j - 1, T)
            back, fwd = flows[j]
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
        self._prev = {
            "keys": gkeys,
            "params": field.params.to_numpy().reshape(-1, 6),
            "origin": field.origin,
            "ijk": field.vertex_ijk,
            "fl": field.vertex_fl,
            "T": T,
            "start": start,
        }
        del fitter, field, frames_ti
        self._add_seconds("result_seconds", time.perf_counter() - t_out)
        return out

    def _pair_flows(self, field, win, js):
        """{j: (frame j's backward flow, frame j - 1's forward flow)} in metres (float32), for
        window positions j >= 1, evaluated in one launch."""
        from taichi_flow.engine import kernels

        units, T = self.units, len(win)
        js = [j for j in js if j >= 1]
        if not js:
            return {}
        segs, xs, o = [], [], 0
        for j in js:
            for pts, t, d in ((win[j].model, units.time(j, T), -1.0), (win[j - 1].model, units.time(j - 1, T), 1.0)):
                segs.append((o, o, len(pts), t, d))
                xs.append(pts)
                o += len(pts)
        x = kernels.from_numpy(np.concatenate(xs))
        res = kernels.ndarray(x.shape)
        field.forward_segments(x, res, segs, save=False)
        f = units.flow_to_metres(res.to_numpy().astype(np.float64)).astype(np.float32)
        out, k = {}, 0
        for j in js:
            out[j] = tuple(f[segs[k + i][0] : segs[k + i][0] + segs[k + i][2]] for i in (0, 1))
            k += 2
        return out

    def _add_seconds(self, key, sec):
        self.info[key] = self.info.get(key, 0.0) + sec

    def _warm_params(self, field, gkeys, start):
        """The field's parameters warm-started from the previous window's field: each vertex
        takes the previous field's displacements at its place and frame, frames past the previous
        window its last frame's (``chunked.grid_warm_params``). On the stream's one origin a
        vertex is a vertex of the previous field or absent from it (zero), so this is a lookup of
        the (frame, level, cell) keys; after an origin change, grid_warm_params' interpolation."""
        prev = self._prev
        V = field.num_vertices
        if prev is None:
            return np.zeros(6 * V)
        if not np.array_equal(prev["origin"], field.origin):
            from taichi_flow.fitting.chunked import grid_warm_params

            st = {"vertex_ijk": prev["ijk"], "vertex_fl": prev["fl"], "origin": prev["origin"]}
            p = {"params": prev["params"].reshape(-1), "state": st, "field_config": {"num_frames": prev["T"]}}
            return grid_warm_params(p, prev["start"], field, start)
        from taichi_flow.engine.fields.grid_layout import COORD_MAX

        L = field.L
        unit = np.int64(COORD_MAX) ** 3
        last = prev["start"] + prev["T"] - 1  # frames past it continue it
        fl = gkeys // unit
        g = fl // L
        q = gkeys + (np.minimum(g, last) - g) * L * unit
        pk = prev["keys"]
        pos = np.minimum(np.searchsorted(pk, q), len(pk) - 1)
        hit = pk[pos] == q
        out = np.zeros((V, 6))
        out[hit] = prev["params"][pos[hit]]
        return out.reshape(-1)

    def _seed(self, field, win, n_new: int, params):
        """The new pairs' flows moved onto the guide's guesses before the steps (the warm start
        has little of them: frames past the previous window continue its last one, whose forward
        flow had no next frame to fit): per new pair (j - 1, j), at frame j - 1 forward and frame j
        backward, the guesses' residual from the warm-started field is spread onto the vertices of
        each level in ``seed_level`` in turn by the points' trilinear weights times the guesses'
        weights (a vertex: the weighted mean of the residuals of the points around it), which the
        field interpolates back (a smoothed guide; the warm start where there is no guess), the
        residual left passed to the next level. The steps go on from there."""
        from taichi_flow.engine.fields.grid_layout import CORNERS, pack

        T = len(win)
        js = [j for j in range(T - n_new, T) if j >= 1]
        if not js:
            return params
        blocks, off, cells = self._layout
        levels = [lv % len(cells) for lv in self.seed_level]
        gain = float(field.gain)
        field.load_params(params)
        flows = self._pair_flows(field, win, js)  # metres
        out = params.reshape(-1, 2, 3).copy()
        zero = np.zeros(1, np.int64)
        for j in js:
            back, fwd = flows[j]
            for k, d, f0, g, w in ((j - 1, 0, fwd, win[j - 1].fw, win[j - 1].wf), (j, 1, back, win[j].bw, win[j].wb)):
                if g is None or w is None or not np.any(w > 0):
                    continue
                x = win[k].model
                r = np.asarray(g, np.float64) - self.units.scale * f0.astype(np.float64)
                for lv in levels:
                    u = (x - self._origin) / cells[lv]
                    c = np.floor(u).astype(np.int64)
                    fr = u - c
                    b = blocks[k][lv]
                    ck = pack(zero, c[:, 0], c[:, 1], c[:, 2])
                    pos = np.minimum(np.searchsorted(b["ckeys"], ck), len(b["ckeys"]) - 1)
                    ids = np.where((b["ckeys"][pos] == ck)[:, None], b["corners"][pos].astype(np.int64), -1)
                    tw = np.ones((len(x), 8))
                    for n, o in enumerate(CORNERS):
                        for ax in range(3):
                            tw[:, n] *= fr[:, ax] if o[ax] else 1.0 - fr[:, ax]
                    tw = np.where(ids >= 0, tw, 0.0)
                    ids = np.where(ids >= 0, ids, 0)
                    flat, wt = ids.reshape(-1), (tw * w[:, None]).reshape(-1)
                    nv = len(b["keys"])
                    den = np.bincount(flat, wt, minlength=nv)
                    num = np.stack([np.bincount(flat, wt * np.repeat(r[:, i], 8), minlength=nv) for i in range(3)], 1)
                    dv = np.where(den[:, None] > 1e-6, num / np.maximum(den, 1e-6)[:, None], 0.0)
                    out[off[k, lv] : off[k, lv] + nv, d] += dv / gain
                    r = r - np.einsum("nc,ncx->nx", tw, dv[ids])
        return out.reshape(-1)

    def _stack(self, win, tau):
        """The window's PointStack at radius2 tau, from each frame's grid (built once per frame)."""
        from taichi_flow.engine.chamfer import PointStack

        key = float(tau)
        parts = [(it.stacks or {}).get(key) for it in win]
        st = PointStack([it.model for it in win], radius2=key, parts=parts)
        for it, part in zip(win, st.parts):
            if it.stacks is None:
                it.stacks = {}
            it.stacks[key] = part
        return st

    def _field(self, win, start):
        """The window's GridField: the vertices ``build_vertices`` would store (frame k: the corners
        of the cells that frames k - reach .. k + reach occupy, dilated by margin), from each
        frame's occupied cells (found once, when it arrives) and each frame's vertex set (kept
        while its neighbourhood stays in the window), on one origin for the whole stream; the
        field's cell table and neighbour table likewise from per-frame pieces (``_block``,
        ``_link``), assembled. Also the vertices' keys with the stream's frame count as their
        frame (``pack(frame * L + level, i, j, k)``, ascending), the next window's warm start."""
        from taichi_flow.engine.fields.grid import DEFAULTS, GridField
        from taichi_flow.engine.fields.grid_layout import COORD_MAX, pack

        fc = dict(self.cfg.field_config())
        fc.pop("kind", None)
        opts = {**DEFAULTS, **fc}
        cells, reach = [float(h) for h in opts["cells"]], int(opts["reach"])
        L, T = len(cells), len(win)
        lo = np.min([it.model.min(0) for it in win], 0)
        hi = np.max([it.model.max(0) for it in win], 0)
        pad = (int(opts["margin"]) + 2) * max(cells)
        if (
            self._origin is None
            or np.any(lo - pad < self._origin)
            or np.any((hi - self._origin) / min(cells) > COORD_MAX / 2)
        ):
            self._origin = lo - pad - 2.0 * self.units.scale  # 2 m of slack below the first points
            self._verts.clear()
            self._links.clear()
            for it in win:
                it.occ = None
        origin = self._origin
        zero = np.zeros(1, np.int64)
        for it in win:
            if it.occ is None:
                it.occ = []
                for h in cells:
                    c = np.floor((it.model - origin) / h).astype(np.int64)
                    it.occ.append(np.unique(pack(zero, c[:, 0], c[:, 1], c[:, 2])))
        keep = {it.index for it in win}
        self._verts = {k: v for k, v in self._verts.items() if set(k[0]) <= keep}
        self._links = {k: v for k, v in self._links.items() if set(k[0]) <= keep and set(k[1]) <= keep}
        nbs = [tuple(win[j].index for j in range(max(0, k - reach), min(T, k + reach + 1))) for k in range(T)]
        blocks = [[self._block(win, k, reach, lv, nbs[k], int(opts["margin"])) for lv in range(L)] for k in range(T)]
        sizes = np.array([[len(b["keys"]) for b in row] for row in blocks], np.int64)
        off = np.concatenate([[0], np.cumsum(sizes.reshape(-1))])[:-1].reshape(T, L)
        self._layout = (blocks, off, cells)  # the new pairs' seeding (_seed) finds cells in them
        unit = np.int64(COORD_MAX) ** 3
        ijk, fl, gk, ck, cfl, cijk, corners, nbr = [], [], [], [], [], [], [], []
        for k in range(T):
            for lv in range(L):
                b, o, f = blocks[k][lv], off[k, lv], k * L + lv
                n = len(b["keys"])
                ijk.append(b["ijk"])
                fl.append(np.full(n, f, np.int64))
                gk.append(b["keys"] + ((start + k) * L + lv) * unit)
                ck.append(b["ckeys"] + f * unit)
                cfl.append(np.full(len(b["ckeys"]), f, np.int64))
                cijk.append(b["cijk"])
                corners.append(np.where(b["corners"] >= 0, b["corners"] + o, -1))
                t = np.full((n, 2), -1, np.int64)
                if k > 0:
                    back = self._link(blocks[k - 1][lv], b, nbs[k - 1], nbs[k], lv)[1]
                    t[:, 0] = np.where(back >= 0, back + off[k - 1, lv], -1)
                if k < T - 1:
                    fwd = self._link(b, blocks[k + 1][lv], nbs[k], nbs[k + 1], lv)[0]
                    t[:, 1] = np.where(fwd >= 0, fwd + off[k + 1, lv], -1)
                nbr.append(np.concatenate([np.where(b["nbr"] >= 0, b["nbr"] + o, -1), t], 1))
        layout = (
            np.concatenate(ck),
            np.concatenate(cfl),
            np.concatenate(cijk),
            np.concatenate(corners).astype(np.int32),
            np.concatenate(nbr).astype(np.int32),
        )
        n_ref = float(np.mean([len(it.model) for it in win]))
        field = GridField(
            T,
            origin,
            np.concatenate(ijk).astype(np.int32),
            np.concatenate(fl).astype(np.int32),
            n_ref,
            layout=layout,
            **fc,
        )
        return field, np.concatenate(gk)

    def _block(self, win, k, reach, lv, nb, margin):
        """Frame k's vertices at level lv (window frames ``nb`` around it) with their cells and
        spatial neighbours, in block-local ids (``grid_layout.build_cells``, ``neighbour_table``
        on the block alone): kept while those frames stay in the window."""
        from taichi_flow.engine.fields.grid_layout import (
            CORNERS,
            build_cells,
            dilation,
            neighbour_table,
            pack,
            unpack_ijk as unpack,
        )

        b = self._verts.get((nb, lv))
        if b is not None:
            return b
        zero = np.zeros(1, np.int64)
        T = len(win)
        occ = np.concatenate([win[j].occ[lv] for j in range(max(0, k - reach), min(T, k + reach + 1))])
        if not margin:
            b = _dense_block(unpack(occ))
            if b is not None:
                self._verts[(nb, lv)] = b
                return b
        c = unpack(np.unique(occ))
        if margin:
            dil = dilation(margin)
            c = unpack(np.unique(pack(zero, *((c[:, None, :] + dil[None]).reshape(-1, 3).T))))
        corners = (c[:, None, :] + CORNERS[None]).reshape(-1, 3)
        keys = np.unique(pack(zero, corners[:, 0], corners[:, 1], corners[:, 2]))
        ijk = unpack(keys)
        fl0 = np.zeros(len(keys), np.int64)
        ckeys, _, cijk, cv = build_cells(keys, fl0, ijk)
        nbr = neighbour_table(keys, fl0, ijk, 1)[:, :6]
        b = self._verts[(nb, lv)] = {"keys": keys, "ijk": ijk, "ckeys": ckeys, "cijk": cijk, "corners": cv, "nbr": nbr}
        return b

    def _link(self, a, b, nba, nbb, lv):
        """The same vertex in consecutive frames' blocks a, b (one level): (a's in b, b's in a),
        block-local ids, -1 where absent; kept like the blocks."""
        key = (nba, nbb, lv)
        v = self._links.get(key)
        if v is None:
            ka, kb = a["keys"], b["keys"]
            pa = np.minimum(np.searchsorted(kb, ka), len(kb) - 1)
            pb = np.minimum(np.searchsorted(ka, kb), len(ka) - 1)
            v = self._links[key] = (np.where(kb[pa] == ka, pa, -1), np.where(ka[pb] == kb, pb, -1))
        return v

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
