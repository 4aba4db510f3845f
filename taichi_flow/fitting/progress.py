"""What a fit prints while it works, and how long each of its phases took.

``Phases``: one line per phase as it starts (``taichi-flow: [  12.3 s] guide: ...``, the time
since the command started), so nothing is silent for long before the first step, and the
seconds of every phase, kept for history.json's ``phases`` (docs/formats.md).

``PlateauEstimate``: the expected length of a plateau-stopped fit (engine/fit_loop.py's rule:
every P steps of a stage the mean cost of the last P steps is compared with that of the P
before; a stage ends on a relative improvement under its tolerance, a coarse stage also after
COARSE_STEPS x P steps). The current stage's costs are fitted with ``a + b exp(-s / tau)``
(tau on a grid, a and b by least squares) and the rule is played forward on the fitted curve;
a stage with too few costs yet, and every stage still to come, is expected to end at its first
test (2 P steps: the warm start leaves little to fit, so most stages do). The progress bar's
total is this estimate, updated as the fit goes.

No Taichi here: the CLI prints its own phases (reading, motion estimate) before Taichi starts.
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time
from contextlib import contextmanager

import numpy as np

# the labels of history.json's phases, in the order a fit goes through them
PHASE_LABELS = {
    "open_preprocess": "reading and preprocessing",
    "motion_estimate": "motion estimate",
    "prepare": "starting Taichi and building the field",
    "guide": "guides (first guesses of the motion)",
    "warm_start": "warm start",
    "first_step": "compiling kernels and the first step",
    "steps": "steps",
    "flow": "flow.npz",
    "tracks": "tracks.npz",
    "metrics": "metrics.json",
    "cost_png": "cost.png",
    "rrd": "recording.rrd",
}
OUTPUT_PHASES = ("flow", "tracks", "metrics", "cost_png", "rrd")


def fmt_seconds(s: float) -> str:
    """12.3 s, 4 min 05 s, 1 h 02 min."""
    if not math.isfinite(s):
        return "?"
    if s < 60:
        return f"{s:.1f} s"
    if s < 3600:
        return f"{int(s // 60)} min {int(round(s % 60)):02d} s"
    return f"{int(s // 3600)} h {int(round((s % 3600) / 60)):02d} min"


class Phases:
    """The phases of one command: ``say`` prints a line stamped with the seconds since ``t0``;
    ``phase(key, text)`` prints ``text`` when the phase starts and adds its seconds to ``key``.

    enabled: False prints nothing (the seconds are still kept); prefix: put before every line
    (``chunk 2 of 4: `` for a chunk's fit); parent: a Phases that every added second also goes
    to (a chunked fit's whole-run phases)."""

    def __init__(
        self,
        enabled: bool = True,
        t0: float | None = None,
        stream=None,
        prefix: str = "",
        parent: "Phases | None" = None,
    ):
        self.enabled = bool(enabled)
        self.t0 = time.perf_counter() if t0 is None else float(t0)
        self.stream = stream
        self.prefix = prefix
        self.parent = parent
        self.seconds: dict = {}
        self.step_count = 0
        self.overall = None  # a chunked fit's OverallBar: every step of every chunk also counts there
        # the heartbeat: while a phase runs, a line every HEARTBEAT seconds without other output
        self._current, self._since, self._last, self._beat = None, 0.0, 0.0, None
        self._lock = threading.Lock()

    HEARTBEAT = 5.0  # seconds

    def _print(self, msg: str) -> None:
        from tqdm import tqdm

        tqdm.write(f"taichi-flow: [{self.elapsed():6.1f} s] {self.prefix}{msg}", file=self.stream or sys.stderr)
        (self.stream or sys.stderr).flush()
        self._last = time.perf_counter()

    def _heartbeat(self) -> None:
        """The heartbeat thread: ends when no phase is running (``say`` starts another)."""
        while True:
            time.sleep(0.5)
            with self._lock:
                cur = self._current
                if cur is None:
                    self._beat = None
                    return
                now = time.perf_counter()
                if now - self._last >= self.HEARTBEAT * 0.98:
                    self._print(f"... {cur}: {now - self._since:.0f} s so far")

    def quiet(self) -> None:
        """The phase that was announced last has ended (or a progress bar shows it): no heartbeat."""
        self._current = None
        if self.parent is not None:
            self.parent.quiet()

    def child(self, prefix: str) -> "Phases":
        c = Phases(self.enabled, self.t0, self.stream, prefix, parent=self)
        c.overall = self.overall
        return c

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def say(self, msg: str, phase: bool = True) -> None:
        """Print ``msg``; with ``phase``, it starts a phase that the heartbeat names until the
        next line (or ``quiet``)."""
        if not self.enabled:
            return
        root = self._root()
        with root._lock:
            self._print(msg)
            root._last = self._last
            name = msg.split(":")[0].split(" (")[0]
            root._current, root._since = (self.prefix + name) if phase else None, self._last
            if phase and root._beat is None:
                root._beat = threading.Thread(target=root._heartbeat, name="taichi-flow-heartbeat", daemon=True)
                root._beat.start()

    def _root(self) -> "Phases":
        """The command's root Phases: the one whose heartbeat names every phase."""
        root = self
        while root.parent is not None:
            root = root.parent
        return root

    def add(self, key: str, seconds: float, steps: int = 0) -> None:
        self.seconds[key] = self.seconds.get(key, 0.0) + max(float(seconds), 0.0)
        if key == "steps":
            self.step_count += int(steps)
        if self.parent is not None:
            self.parent.add(key, seconds, steps)

    @contextmanager
    def phase(self, key: str, text: str | None = None):
        """The block is phase ``key``: its seconds are added to it; with ``text``, the line that
        starts it, and the heartbeat names it until the block ends (unless a later line took over)."""
        root = self._root()
        if text is not None:
            self.say(text)
        started = (root._current, root._since)
        t = time.perf_counter()
        try:
            yield self
        finally:
            self.add(key, time.perf_counter() - t)
            if text is not None:
                with root._lock:
                    if (root._current, root._since) == started:
                        root._current = None

    def as_dict(self) -> dict:
        """history.json's ``phases``: {key: seconds}, ``steps`` as {"count", "seconds"}; in the
        order of PHASE_LABELS, then any others."""
        keys = [k for k in PHASE_LABELS if k in self.seconds] + sorted(k for k in self.seconds if k not in PHASE_LABELS)
        out = {}
        for k in keys:
            out[k] = {"count": int(self.step_count), "seconds": self.seconds[k]} if k == "steps" else self.seconds[k]
        return out


def phase_seconds(phases: dict) -> dict:
    """history.json's ``phases`` as {key: seconds} (``steps`` flattened)."""
    return {k: float(v["seconds"] if isinstance(v, dict) else v) for k, v in (phases or {}).items()}


def format_phases(phases: dict) -> str:
    """One line: where the command's time went (history.json's ``phases``)."""
    sec = phase_seconds(phases)
    parts = []
    for k, s in sec.items():
        if k in OUTPUT_PHASES:
            continue
        if k == "steps":
            parts.append(f"{int(phases[k].get('count', 0))} steps {fmt_seconds(s)}")
        else:
            parts.append(f"{PHASE_LABELS.get(k, k.replace('_', ' '))} {fmt_seconds(s)}")
    outs = [f"{PHASE_LABELS[k]} {fmt_seconds(sec[k])}" for k in OUTPUT_PHASES if k in sec]
    if outs:
        parts.append(
            "outputs " + fmt_seconds(sum(sec[k] for k in OUTPUT_PHASES if k in sec)) + " (" + ", ".join(outs) + ")"
        )
    return f"time: {fmt_seconds(sum(sec.values()))} in all: " + ", ".join(parts)


# ---- the compiled-kernel cache ---------------------------------------------------------------
def _cache_marker(arch: str, fp: int, kind: str) -> str | None:
    try:
        import taichi as ti

        d = ti.lang.impl.current_cfg().offline_cache_file_path
    except Exception:  # noqa: BLE001 - no runtime or an older Taichi: unknown
        return None
    if not d:
        return None
    return os.path.join(os.path.expanduser(d), f".taichi_flow-compiled-{arch}-fp{fp}-{kind}")


def kernels_cached(arch: str, fp: int, kind: str):
    """True when a fit of this arch, precision and field kind has compiled its kernels into
    Taichi's offline cache on this machine before (a marker ``mark_kernels_cached`` leaves
    there), False when not, None when the cache cannot be found."""
    m = _cache_marker(arch, fp, kind)
    if m is None:
        return None
    return os.path.exists(m)


def mark_kernels_cached(arch: str, fp: int, kind: str) -> None:
    m = _cache_marker(arch, fp, kind)
    if m is None:
        return
    try:
        os.makedirs(os.path.dirname(m), exist_ok=True)
        with open(m, "w") as f:
            f.write("the first step of a taichi-flow fit compiled and cached its kernels here\n")
    except OSError:
        pass  # a read-only cache: the next fit says "may take" again


def compile_note(cached) -> str:
    if cached is None:
        return "compiling kernels (may take ~20 s)"
    if cached:
        return "compiling kernels (compiled on this machine before: usually seconds, more after new options)"
    return "compiling kernels (first run on this machine: ~20 s)"


# ---- the plateau stop, estimated ---------------------------------------------------------------
TAUS = np.geomspace(2.0, 5000.0, 40)  # steps: the decay times tried


TAU_SPAN = 2.0


def fit_decay(c: np.ndarray, max_tau: float | None = None, x=None):
    """(a, b, tau) of the least-squares fit ``c[s] ~ a + b exp(-s / tau)``, or None. tau is at
    most ``max_tau`` (default TAU_SPAN x the costs' length: a slower decay than that cannot be
    told from a straight line, and a line would be followed far past where curves level off).
    x: the steps the costs are at (default 0, 1, ...)."""
    c = np.asarray(c, np.float64)
    s = np.arange(len(c), dtype=np.float64) if x is None else np.asarray(x, np.float64)
    ok = np.isfinite(c)
    c, s = c[ok], s[ok]
    n = len(c)
    if n < 4:
        return None
    best = None
    max_tau = TAU_SPAN * (s[-1] + 1) if max_tau is None else max_tau
    for tau in TAUS[TAUS <= max(max_tau, TAUS[0])]:
        e = np.exp(-s / tau)
        A = np.stack([np.ones(n), e], 1)
        coef, *_ = np.linalg.lstsq(A, c, rcond=None)
        r = float(np.sum((A @ coef - c) ** 2))
        if best is None or r < best[0]:
            best = (r, float(coef[0]), float(coef[1]), float(tau))
    return best[1:]


def _block_noise(c: np.ndarray, model: np.ndarray, P: int, windows: int) -> float:
    """The standard deviation of a P-step block mean around the fitted curve. Blocks are whole
    epochs (fit_loop), so the windows' own cost differences cancel in them: with several
    windows the noise is read from the epoch means' residuals, else from the steps'."""
    r = c - model
    w = max(int(windows), 1)
    if w > 1 and len(r) >= 4 * w:
        m = len(r) // w * w
        e = r[:m].reshape(-1, w).mean(1)
        return float(np.std(e) / math.sqrt(max(P // w, 1)))
    return float(np.std(r) / math.sqrt(P))


def stage_length(
    costs,
    P: int,
    tol: float,
    coarse: bool,
    coarse_steps: int,
    windows: int = 1,
    min_fit: int = 10,
    shape=None,
    max_blocks: int = 200,
):
    """(expected steps of a stage whose first costs are ``costs``, the fitted shape). The curve
    ``a + b exp(-s / tau)`` fitted to the costs (or ``shape``, a stage to come modelled on the
    current one: (a, b, tau, block noise)) gives each test's expected improvement of the block
    means; with the block noise, each test passes with a normal probability, and the expected
    stop is the mean over where it first passes (a coarse stage ends at ``coarse_steps`` P at
    the latest). With fewer than ``min_fit`` costs and no shape: 2 P, and no shape."""
    costs = np.asarray(costs, np.float64)
    costs = costs[np.isfinite(costs)]
    n = len(costs)
    if shape is None:
        w = max(int(windows), 1)
        if w > 1 and n >= 2 * w:  # epoch means: the windows' own differences out of the fit
            m = n // w * w
            d = fit_decay(costs[:m].reshape(-1, w).mean(1), x=np.arange(m // w) * w + (w - 1) / 2)
        else:
            d = fit_decay(costs) if n >= min_fit else None
        if d is None:
            return 2.0 * P, None
        a, b, tau = d
        noise = _block_noise(costs, a + b * np.exp(-np.arange(n) / tau), P, windows)
        shape = (a, b, tau, noise)
    else:
        a, b, tau, noise = shape
        costs, n = costs[:0], 0
    kmax = coarse_steps if coarse else max_blocks
    s = np.arange(kmax * P, dtype=np.float64)
    curve = a + b * np.exp(-s / tau)
    curve[:n] = costs[: kmax * P]  # the costs known so far, the fitted curve after them
    means = curve.reshape(kmax, P).mean(1)
    sd = max(math.sqrt(2.0) * noise, 1e-12)
    left, expect = 1.0, 0.0  # probability that no test has passed yet; the expected stop so far
    # the tests at k P <= n steps have failed (or the stage would be over): the next is n // P + 1
    for k in range(max(2, n // P + 1), kmax + 1):
        prev, cur = means[k - 2], means[k - 1]
        z = (tol * abs(prev) - (prev - cur)) / sd
        p = 1.0 if k == kmax and coarse else 0.5 * (1.0 + math.erf(z / math.sqrt(2.0)))
        expect += left * p * k * P
        left *= 1.0 - p
        if left < 1e-4:
            break
    expect += left * kmax * P
    return max(expect, float(n)), shape


class PlateauEstimate:
    """The expected total steps of a plateau fit, from its costs so far (module docstring).

    P: steps per test; tol: the last stage's tolerance; stages: the number of stages (radii);
    coarse_tol, coarse_steps: fit_loop's COARSE_TOL, COARSE_STEPS; budget: the step budget (the
    estimate never passes it); windows: windows per epoch (a block is whole epochs)."""

    def __init__(
        self, P: int, tol: float, stages: int, coarse_tol: float, coarse_steps: int, budget: int, windows: int = 1
    ):
        self.P, self.tol, self.stages = int(P), float(tol), int(stages)
        self.coarse_tol, self.coarse_steps, self.budget = float(coarse_tol), int(coarse_steps), int(budget)
        self.windows = int(windows)
        self._recent: list = []

    SMOOTH = 5  # estimates: the bar's total is the median of the last SMOOTH

    def update(self, step_cost, stage: int, stage_start: int) -> int:
        """``total``, as the median of it and the SMOOTH - 1 estimates before (one noisy test
        window does not swing the bar)."""
        self._recent = (self._recent + [self.total(step_cost, stage, stage_start)])[-self.SMOOTH :]
        return int(max(np.median(self._recent), len(step_cost)))

    def total(self, step_cost, stage: int, stage_start: int) -> int:
        """Expected total steps, given every step cost so far, the current stage and its first step;
        the stages to come are expected to behave as the current one (its fitted curve afresh)."""
        P = self.P
        step = len(step_cost)
        last = self.stages - 1
        tol_of = lambda k: self.tol * (self.coarse_tol if k < last else 1.0)
        cur, shape = stage_length(
            np.asarray(step_cost[stage_start:], np.float64),
            P,
            tol_of(stage),
            stage < last,
            self.coarse_steps,
            self.windows,
        )
        total = stage_start + cur
        for k in range(stage + 1, self.stages):
            total += (
                2 * P if shape is None else stage_length([], P, tol_of(k), k < last, self.coarse_steps, shape=shape)[0]
            )
        return int(round(min(max(total, step), self.budget)))


class OverallBar:
    """A chunked fit's bar over all chunks (steps): its total is the steps done in the chunks
    fitted so far plus the current chunk's expected steps plus, for every chunk still to come,
    the mean of the chunks' (expected) steps."""

    def __init__(self, enabled: bool, chunks: int):
        self.chunks, self.done_steps, self.done = int(chunks), 0, []
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(
                total=0, unit="step", desc=f"all {chunks} chunks", dynamic_ncols=True, position=0, leave=True
            )

    def expect(self, current: int) -> None:
        """The current chunk is expected to take ``current`` steps in all."""
        if self.bar is None:
            return
        per = float(np.mean(self.done + [current]))
        total = int(round(self.done_steps + current + per * (self.chunks - len(self.done) - 1)))
        self.bar.total = max(total, self.bar.n)
        self.bar.refresh()

    def update(self, n: int = 1) -> None:
        if self.bar is not None:
            self.bar.update(n)

    def chunk_done(self, steps: int) -> None:
        self.done.append(int(steps))
        self.done_steps += int(steps)
        if self.bar is not None and len(self.done) < self.chunks:
            self.expect(int(np.mean(self.done)))

    def close(self) -> None:
        if self.bar is not None:
            self.bar.total = self.bar.n
            self.bar.close()
