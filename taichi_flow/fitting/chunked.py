"""Chunked fits of long recordings (``fit --chunk N --overlap K``): overlapping chunks of frames,
each fitted as its own field, warm-started from the previous chunk, and read back as ONE field.

Chunks. With T frames, chunk c holds frames [s_c, e_c) with s_c = c (N - K), e_c = min(s_c + N,
T); the last chunk is the first that reaches frame T - 1 (it has at least K + 1 frames). The K
frames shared by chunks c and c + 1 are split at their middle: chunk c OWNS the frames up to
b_c = s_{c+1} + K // 2 (exclusive), chunk c + 1 the rest. K >= 2 makes every owned frame's two
neighbours lie in its owner (frame b_c - 1's forward pair and frame b_c's backward pair both
inside their owners), so every per-frame flow comes from one field that saw both of its frames.

Margins. A fit step sees a window of W frames (``--window``, 5): a frame's forward flow is in
all the terms an interior frame's is (4 one-step pairs, 2 rollout anchors, 4 cycles at W = 5)
only when W - 1 frames follow it in the chunk, its backward flow only when W - 1 precede it;
a chunk's last frames are fitted as weakly as a recording's last frames. So the default
overlap holds both margins, K = 2 (W - 1) (8 at W = 5), and every owned frame is W - 1 frames
inside its chunk on both sides (a smaller --overlap is allowed, with ``margin_note``'s note).

Time. Each chunk's field is an ordinary field of an n_c-frame Sequence: it sees its own frames'
times through the usual time feature ``(k - s_c) / (n_c - 1) - 0.5`` (units.py), k the global
frame. ``ChunkedField`` takes the GLOBAL time feature (t = k / (T - 1) - 0.5, what every query
and the tracker pass), maps it to the global fractional frame s, picks the owner (forward,
d = +1: the owner of floor(s); backward, d = -1: the owner of ceil(s), so an Euler step from an
owned frame never leaves its owner) and evaluates that chunk at its local time. A track is one
state integrated through every frame, so where ownership changes its position continues from
where the previous chunk's rollout left it: no jump by construction.

Warm start. The grid field stores displacements per frame, so a warm start is exact in time:
each of the new chunk's vertices (global frame k, level l, position x) takes the previous chunk's
level-l displacements trilinearly interpolated at x at frame k, or at the previous chunk's last
OWNED frame for frames past it (constant continuation from the last frame it fitted with every
term: its last frames' forward flows are barely fitted, its very last frame's not at all); the
two chunks' grid origins differ, hence the interpolation. The MLP's weights are copied as they
are: the same function of (x, local time), an initialisation only (its time axis is the
previous chunk's). Then, as for chunk 0 and an unchunked fit, the field is regressed onto the
guide's motion (``fit(regress_warm=True)``): the continuation is only a guess for the frames
past the previous chunk, and a few dozen steps do not correct it (without the regression and
the margins a chunk's last owned frames lose much of their motion: docs/history.md §12, "Chunk
ends"; the current figures: BENCHMARKS.md, "Long recordings: chunked against unchunked").

Resume. chunks.json is written before the first chunk and again after each one, marking the
chunks done; ``fit_chunked(..., resume=True)`` keeps the done chunks (their folders as they are),
continues the first unfinished chunk from its checkpoint.npz (the ordinary fit's resume; without
one, the same chunk fit again from step 0) and fits the rest: the result is the uninterrupted
fit's (the same steps on the same data).

Memory: the fit holds one chunk's field at a time; ``ChunkedField`` loads a chunk's field.npz
when a query first needs it and keeps the ``keep`` most recently used (queries go frame by frame).
"""

from __future__ import annotations

import gc
import json
import math
import os
from dataclasses import dataclass

import numpy as np

from capture.files import atomic_write_text

from taichi_flow.store.folder import RunFolder, naming

CHUNKS_FILE = "chunks.json"
CHUNK_DIR = "chunk_{:03d}"


# ---- the plan ------------------------------------------------------------------------------
def min_overlap(window: int) -> int:
    """The smallest overlap that keeps every owned frame ``window - 1`` frames inside its chunk
    on both sides (module docstring, Margins); also the default --overlap."""
    return max(2, 2 * (int(window) - 1))


def check_chunking(chunk, overlap) -> None:
    """ValueError naming --chunk / --overlap unless 3 <= chunk and 2 <= overlap < chunk (integers)."""
    for name, v, lo in (("chunk", chunk, 3), ("overlap", overlap, 2)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise ValueError(f"--{name} must be an integer >= {lo}, got {v!r}")
    if overlap >= chunk:
        raise ValueError(f"--overlap ({overlap}) must be smaller than --chunk ({chunk}): each chunk needs new frames")


def default_overlap(chunk, window: int) -> int:
    """--overlap when none is given: ``min_overlap(window)``; ValueError naming --chunk when the
    chunk is too short to own frames with both margins."""
    k = min_overlap(window)
    if not isinstance(chunk, bool) and isinstance(chunk, (int, np.integer)) and 3 <= chunk <= k:
        raise ValueError(
            f"--chunk {chunk} is too short for --window {window}: a chunk needs more than {k} frames "
            f"(2 x (window - 1)) to own frames a window inside it; use --chunk {k + 1} or more, or "
            "give --overlap (the frames near the chunks' ends then get less motion)"
        )
    return k


def margin_note(overlap: int, window: int):
    """A one-line note when ``overlap`` is below ``min_overlap(window)`` (module docstring,
    Margins), else None."""
    k = min_overlap(window)
    if overlap >= k:
        return None
    return (
        f"--overlap {overlap} is below {k} (2 x (--window {window} - 1)): the last frames each chunk owns are "
        f"within a window of its end and are fitted with fewer terms (less motion there); --overlap {k} "
        "avoids it"
    )


def plan_chunks(num_frames: int, chunk: int, overlap: int) -> list:
    """[(start, stop)] frame ranges (stop exclusive) of the chunks of a ``num_frames`` Sequence."""
    check_chunking(chunk, overlap)
    T = int(num_frames)
    out, s = [], 0
    while True:
        e = min(s + chunk, T)
        out.append((s, e))
        if e >= T:
            return out
        s += chunk - overlap


def owned_ranges(plan: list, overlap: int) -> list:
    """[(a, b)]: the frames each chunk owns (b exclusive); they tile 0..T-1 (module docstring)."""
    bounds = [0] + [plan[c + 1][0] + overlap // 2 for c in range(len(plan) - 1)] + [plan[-1][1]]
    return [(bounds[c], bounds[c + 1]) for c in range(len(plan))]


def frame_owners(plan: list, overlap: int) -> np.ndarray:
    """(T,) int: the chunk that owns each frame (its flow and its tracks' steps come from it)."""
    own = owned_ranges(plan, overlap)
    out = np.empty(plan[-1][1], np.int64)
    for c, (a, b) in enumerate(own):
        out[a:b] = c
    return out


# ---- warm starts ---------------------------------------------------------------------------
def grid_warm_params(prev: dict, prev_start: int, new_field, new_start: int, prev_last=None) -> np.ndarray:
    """(6 V,) parameters for ``new_field`` (a GridField of the chunk starting at global frame
    ``new_start``) from ``prev`` (the previous chunk's field.npz: params, state, field_config)
    starting at ``prev_start``: see the module docstring. Frames past global frame ``prev_last``
    (default: the previous chunk's last frame; ``fit_chunked`` passes its last owned frame) take
    ``prev_last``'s. Vertices the previous chunk did not cover get zero. Pure NumPy on the
    fields' layout arrays (grid.py: params[(v * 2 + dir) * 3 + c])."""
    from taichi_flow.engine.fields.grid_layout import COORD_MAX, pack

    cells = np.asarray(new_field.cells, np.float64)
    L = len(cells)
    st = prev["state"]
    p_ijk = np.asarray(st["vertex_ijk"], np.int64)
    p_fl = np.asarray(st["vertex_fl"], np.int64)
    p_org = np.asarray(st["origin"], np.float64)
    p_T = int(prev["field_config"]["num_frames"])
    p_par = np.asarray(prev["params"], np.float64).reshape(-1, 6)
    keys = pack(p_fl, p_ijk[:, 0], p_ijk[:, 1], p_ijk[:, 2])
    order = np.argsort(keys)
    keys, p_par = keys[order], p_par[order]
    n_ijk = np.asarray(new_field.vertex_ijk, np.int64)
    n_fl = np.asarray(new_field.vertex_fl, np.int64)
    level = n_fl % L
    g = n_fl // L + new_start  # global frame of each new vertex
    last = p_T - 1 if prev_last is None else min(max(int(prev_last) - prev_start, 0), p_T - 1)
    k_prev = np.clip(g - prev_start, 0, last)  # frames past prev_last: prev_last's (constant continuation)
    h = cells[level][:, None]
    u = (np.asarray(new_field.origin) + n_ijk * h - p_org) / h  # fractional cell coords in prev's grid
    i0 = np.floor(u + 1e-9).astype(np.int64)
    w = np.clip(u - i0, 0.0, 1.0)
    out = np.zeros((len(n_fl), 6))
    fl = k_prev * L + level
    for corner in range(8):
        off = np.array([(corner >> b) & 1 for b in range(3)])
        c = i0 + off
        wc = np.prod(np.where(off == 1, w, 1.0 - w), axis=1)
        ok = np.all((c >= 0) & (c < COORD_MAX), axis=1) & (wc > 0)
        q = pack(fl[ok], c[ok, 0], c[ok, 1], c[ok, 2])
        pos = np.minimum(np.searchsorted(keys, q), len(keys) - 1)
        hit = keys[pos] == q
        rows = np.nonzero(ok)[0][hit]
        out[rows] += wc[ok][hit][:, None] * p_par[pos[hit]]
    return out.reshape(-1)


def _warm_start(prev_dir: str, prev_start: int, new_start: int, kind: str, prev_last=None):
    """The fit loop's ``init_params`` hook for the chunk after the one in ``prev_dir``."""
    prev = RunFolder(prev_dir).read_field()

    def init(field):
        if kind == "grid":
            return grid_warm_params(prev, prev_start, field, new_start, prev_last)
        p = np.asarray(prev["params"])
        return p if p.shape == tuple(field.params.shape) else None

    return init


# ---- fitting -------------------------------------------------------------------------------
@dataclass
class ChunkedResult:
    """What ``fit_chunked`` returns: the FitResult fields the CLI prints, over all chunks."""

    plan: list
    owners: list  # owned (a, b) per chunk
    results: list  # per chunk: {"steps", "seconds", "stop_reason", "best_epoch", "best_cost", "seconds_per_step"}
    steps: int
    seconds: float
    seconds_per_step: float
    stop_reason: str
    best_epoch: int
    best_cost: float
    arch: str
    history: dict
    out: str
    exit_code: int = 0


def fit_chunked(
    sequence,
    config,
    *,
    chunk: int,
    overlap: int | None = None,
    out: str,
    callback=None,
    phases=None,
    resume: bool = False,
) -> ChunkedResult:
    """Fit ``sequence`` in overlapping chunks into the run folder ``out`` (module docstring).

    Every chunk is an ordinary fit with ``config`` (its budgets, --max-steps and --max-seconds,
    apply per chunk) into ``out/chunk_%03d/``; ``out`` gets config.json, sequence.npz (the whole
    Sequence, capped as the fit caps it), chunks.json and history.json (the chunks' histories
    end to end). ``taichi_flow.runs.run.load_run(out)`` opens the result as one field. ``overlap``
    None: ``default_overlap`` (the least that keeps a window's margin round every owned frame).

    ``resume``: continue a chunked fit in ``out`` that was stopped (module docstring, Resume);
    its chunk, overlap, sequence and options must be this fit's.

    ``phases`` (``progress.Phases``, default: a new one printing when ``config.progress``): each
    chunk's phases are announced as "chunk i of n: ..." and summed into it (history.json's
    ``phases``); a bar over all chunks runs above each chunk's bar."""
    from taichi_flow.fitting.loop import FitError, cap_points, fit, resolve, sequence_digest
    from taichi_flow.fitting.progress import OverallBar, Phases

    ph = phases if phases is not None else Phases(config.progress)
    from taichi_flow.store.folder import RunFolderError

    window = int(config.objective.window)
    try:
        overlap = default_overlap(chunk, window) if overlap is None else overlap
        check_chunking(chunk, overlap)
    except ValueError as e:
        raise FitError(str(e)) from None
    try:  # --preset/--field auto chosen once for the whole recording: every chunk the same units and cells
        config = resolve(config, sequence)
    except ValueError as e:
        raise FitError(f"{sequence.source or 'the sequence'}: {e}") from None
    if config.center:
        raise FitError("center=True is not supported by chunked fits (each chunk would get its own offset)")
    folder = RunFolder(out)
    try:
        folder.prepare(resume)
    except RunFolderError as e:
        raise FitError(str(e)) from None
    seq = cap_points(sequence, config.points_cap, config.seed, lattice=config.cap_sampling == "lattice")
    T = len(seq)
    plan = plan_chunks(T, chunk, overlap)
    owners = owned_ranges(plan, overlap)
    digest = sequence_digest(seq)
    options = json.loads(json.dumps({k: v for k, v in config.as_dict().items() if k in _RESUME_OPTIONS}))
    doc = {
        "chunk": chunk,
        "overlap": overlap,
        "window": window,
        "num_frames": T,
        "sequence_digest": digest,
        "options": options,
        "complete": False,
        "chunks": [
            {"dir": CHUNK_DIR.format(c), "start": s, "stop": e, "owned": list(owners[c]), "done": False}
            for c, (s, e) in enumerate(plan)
        ],
        "time_feature": "per chunk: units.time_feature over the chunk's own frames ((k - start) / (stop - start - 1) "
        "- 0.5 without skipped frames); ChunkedField maps the global one",
    }
    done = {}
    if resume and folder.exists(CHUNKS_FILE):
        done = _done_chunks(folder, doc)
    elif resume and any(folder.exists(n) for n in ("field.npz", "checkpoint.npz")):
        raise FitError(
            f"{out}: --resume --chunk: the run was not fitted in chunks (no {CHUNKS_FILE}); resume it without --chunk"
        )
    for c, r in done.items():
        doc["chunks"][c]["done"], doc["chunks"][c]["result"] = True, r
        RunFolder(os.path.join(out, CHUNK_DIR.format(c))).remove_checkpoint()  # killed before its removal
    if not done:  # kept chunks keep the sequence.npz their chunks.json's digest vouches for
        folder.write_sequence(seq)
    _write_chunks(folder, doc)
    results, total_s = [], 0.0
    arch = "?"
    ph.say(
        f"{len(plan)} chunks of up to {chunk} frames (overlap {overlap}) over {T} frames"
        + (f"; chunk(s) {', '.join(str(c + 1) for c in sorted(done))} done before, kept" if done else "")
    )
    ph.overall = OverallBar(config.progress, len(plan))
    for c, (s, e) in enumerate(plan):
        cdir = os.path.join(out, CHUNK_DIR.format(c))
        if c in done:
            results.append(done[c])
            ph.overall.chunk_done(done[c]["steps"])
            total_s += done[c]["seconds"]
            continue
        sub = seq[s:e]
        again = resume and os.path.isdir(cdir)  # the chunk that was running: from its checkpoint, or afresh
        cph = ph.child(f"chunk {c + 1} of {len(plan)}: ")
        cph.say(
            f"frames {s}-{e - 1}"
            + (", warm-started from the previous chunk" if c else "")
            + (", resumed" if again else "")
        )
        init = (
            None
            if c == 0
            else _warm_start(
                os.path.join(out, CHUNK_DIR.format(c - 1)),
                plan[c - 1][0],
                s,
                config.field,
                prev_last=owners[c - 1][1] - 1,
            )
        )
        r = fit(sub, config, out=cdir, callback=callback, init_params=init, phases=cph, resume=again, regress_warm=True)
        ph.overall.chunk_done(r.steps)
        arch = r.arch
        results.append(
            {
                "start": s,
                "stop": e,
                "steps": r.steps,
                "seconds": r.seconds,
                "stop_reason": r.stop_reason,
                "best_epoch": r.best_epoch,
                "best_cost": r.best_cost,
                "seconds_per_step": r.history["seconds_per_step"],
            }
        )
        total_s += r.seconds
        del r, sub, init
        gc.collect()  # the chunk's field and objective (Taichi ndarrays) go before the next is built
        if results[-1]["stop_reason"] in ("nan", "diverged"):
            break
        doc["chunks"][c]["done"], doc["chunks"][c]["result"] = True, results[-1]
        _write_chunks(folder, doc)  # first: a kill between the two leaves a done chunk with a checkpoint
        RunFolder(cdir).remove_checkpoint()  # a done chunk is never fitted again
    ph.overall.close()
    ph.overall = None
    hist = {"step_cost": [], "epoch_cost": [], "epoch_seconds": [], "epoch_steps": [], "lr": [], "windows_per_epoch": 0}
    for c in range(len(results)):  # every chunk's own history.json, the kept ones' as the fitted ones'
        h = RunFolder(os.path.join(out, CHUNK_DIR.format(c))).read_history() or {}
        for k in ("step_cost", "epoch_cost", "epoch_seconds", "epoch_steps", "lr"):
            hist[k].extend(h.get(k) or [])
        hist["windows_per_epoch"] += int(h.get("windows_per_epoch") or 0)
    steps = sum(r["steps"] for r in results)
    reasons = [r["stop_reason"] for r in results]
    bad = next((x for x in reasons if x in ("nan", "diverged")), None)
    hist.update(
        seconds_per_step=total_s / max(steps, 1),
        stop_reason=bad or reasons[-1],
        chunks=results,
        seconds=total_s,
        phases=ph.as_dict(),
    )
    if bad:
        hist["error"] = f"chunk {len(results) - 1} (frames {plan[len(results) - 1]}) stopped: {bad}"
    doc["results"] = results
    doc["complete"] = not bad
    first = RunFolder(os.path.join(out, CHUNK_DIR.format(0))).read_config()
    if arch == "?":
        arch = first.get("arch", "?")
    folder.write_config(
        {
            **first,
            "num_frames": T,
            "num_points": seq.num_points,
            "chunked": {"chunk": chunk, "overlap": overlap, "chunks": len(plan)},
        }
    )
    folder.write_history(hist)
    _write_chunks(folder, doc)  # last: "complete" says every file above is written
    costs = [r["best_cost"] for r in results]
    return ChunkedResult(
        plan=plan,
        owners=owners,
        results=results,
        steps=steps,
        seconds=total_s,
        seconds_per_step=hist["seconds_per_step"],
        stop_reason=hist["stop_reason"],
        best_epoch=min(r["best_epoch"] for r in results),
        best_cost=float(np.mean(costs)) if costs else math.inf,
        arch=arch,
        history=hist,
        out=out,
        exit_code=1 if bad else 0,
    )


# the options a resumed chunked fit must share with the stopped one (the ordinary fit's resume
# keys and the objective; each chunk's own resume checks its field and checkpoint as well)
_RESUME_OPTIONS = (
    "seed",
    "preset",
    "field",
    "scale",
    "max_points",
    "lr",
    "lr_schedule",
    "use_poses",
    "center",
    "objective",
    "guide",
    "max_steps",
    "epochs",
    "stop",
    "cap_sampling",
)


def _write_chunks(folder, doc) -> None:
    with naming(folder.file(CHUNKS_FILE)):
        atomic_write_text(folder.file(CHUNKS_FILE), json.dumps(doc, indent=1))


def _done_chunks(folder, doc) -> dict:
    """{chunk: result} of the chunks a stopped chunked fit in ``folder`` finished; FitError
    (one line, naming chunks.json) when that fit is not this one."""
    from taichi_flow.fitting.loop import FitError

    path = folder.file(CHUNKS_FILE)
    try:
        with open(path) as f:
            old = json.load(f)
        plan = [(int(c["start"]), int(c["stop"])) for c in old["chunks"]]
        flags = [bool(c.get("done")) for c in old["chunks"]]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise FitError(f"{path}: --resume: not a readable chunk plan ({e})") from None
    for k, what in (("chunk", "--chunk"), ("overlap", "--overlap"), ("window", "--window")):
        if old.get(k) != doc[k]:
            raise FitError(f"{path}: --resume: the run was fitted with {what} {old.get(k)}, this fit has {doc[k]}")
    if old.get("num_frames") != doc["num_frames"] or old.get("sequence_digest") != doc["sequence_digest"]:
        raise FitError(
            f"{path}: --resume: the run was fitted to other points than this input gives "
            f"({old.get('num_frames')} frames, digest {str(old.get('sequence_digest'))[:12]}); resume with "
            "the same input and options"
        )
    for k, v in doc["options"].items():
        if (old.get("options") or {}).get(k) != v:
            raise FitError(
                f"{path}: --resume: the run was started with {k}={(old.get('options') or {}).get(k)!r}, "
                f"this fit has {v!r}"
            )
    if plan != [(c["start"], c["stop"]) for c in doc["chunks"]]:
        raise FitError(f"{path}: --resume: its chunks are not those of its chunk and overlap")
    out = {}
    for c, ok in enumerate(flags):
        if not ok:
            break  # chunks are fitted in order: the first unfinished one and all after it are fitted again
        if not RunFolder(os.path.join(folder.path, CHUNK_DIR.format(c))).exists("field.npz"):
            raise FitError(f"{path}: --resume: chunk {c} is marked done but {CHUNK_DIR.format(c)}/field.npz is missing")
        out[c] = old["chunks"][c]["result"]
    return out
