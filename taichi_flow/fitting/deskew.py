"""Per-point capture times: movers brought to one instant of their frame before the fit.

A spinning LiDAR captures its points over the frame interval, not at the frame's timestamp; a
rig of two LiDARs at different phases sees one car twice within a sweep, its two copies apart by
the car's velocity x the time between them (a car at 8 m/s seen 50 ms apart: 0.4 m). The Chamfer
distance then matches one copy onto the other copy in the next frame: a flow short or long by
that gap. When the Sequence carries each point's capture time (``point_data["time_offset"]``,
seconds after its frame's timestamp; the Argoverse 2 reader's ``offset_ns``), the points are
moved by the guide's motion to one instant of their frame, the same offset ``ref`` for every
frame:

    x' = x - v(x) * (tau(x) - ref) / dt

with v(x) the guide's guess per frame interval (forward, the negated backward one, or their mean
where both exist; zero where the guide has none, so static points stay put) and dt the frame's
interval. Between two de-skewed frames a mover's points are then one frame interval apart, and
the flow fitted at x' is the motion over one interval: the flow of the point captured at x (the
labels' convention; ``taichi_flow.scoring.av2`` queries a de-skewed run at the points it fitted).
The guide runs again on the de-skewed frames (``PASSES`` in all): its registration too matched
copies captured at different times, and found a fast mover's motion short by their gap (or
none); each pass de-skews the raw frames by the guide so far (``guided_passes``).

Without capture times (or with them all equal), or while ``ENABLED`` is False, nothing changes.
"""

from __future__ import annotations

import numpy as np

KEY = "time_offset"  # Sequence.point_data: seconds after the frame's timestamp
# Off by default (BENCHMARKS.md); ``benchmarks/forced_fit.py --deskew on`` and
# ``benchmarks/lidar_static.py --deskew on`` turn it on.
ENABLED = False
PASSES = 3  # guide passes in all, the first on the raw frames


def applies(seq) -> bool:
    """Whether a fit of ``seq`` de-skews its points: ``ENABLED`` and ``has_times``."""
    return ENABLED and has_times(seq)


def has_times(seq) -> bool:
    """Whether ``seq`` carries per-point capture times that differ within a frame."""
    pd = getattr(seq, "point_data", None) or {}
    if KEY not in pd or len(seq) < 2:
        return False
    return any(len(t) and float(np.ptp(np.asarray(t, np.float64))) > 0 for t in pd[KEY])


def fractions(seq, ref: float | None = None) -> list:
    """Per frame (N_t,) float64: each point's capture time minus ``ref`` (default: the median of
    all frames' times), as a fraction of its frame's interval (the last frame: the one before)."""
    offs = [np.asarray(t, np.float64) for t in seq.point_data[KEY]]
    if ref is None:
        ref = float(np.median(np.concatenate(offs)))
    dts = np.diff(np.asarray(seq.times, np.float64))
    return [(t - ref) / float(dts[min(i, len(dts) - 1)]) for i, t in enumerate(offs)]


def velocities(guide) -> list:
    """Per frame (N_t, 3): the guide's motion per frame interval (model units) towards later
    frames: the forward guess, the negated backward guess, their mean where both exist, zero
    where neither does."""
    out = []
    for fw, wf, bw, wb in zip(guide.forward, guide.wf, guide.backward, guide.wb):
        a = (np.asarray(wf) > 0)[:, None]
        b = (np.asarray(wb) > 0)[:, None]
        s = np.where(a, fw, 0.0) - np.where(b, bw, 0.0)
        n = a.astype(np.float64) + b.astype(np.float64)
        out.append(np.divide(s, n, out=np.zeros_like(s, dtype=np.float64), where=n > 0))
    return out


def shifts(guide, fracs: list) -> list:
    """Per frame (N_t, 3) model units: what each point is moved by (x' = x + shift)."""
    return [-v * f[:, None] for v, f in zip(velocities(guide), fracs)]


def deskew(frames: list, guide, fracs: list) -> tuple:
    """(de-skewed frames, the shifts): ``frames`` (model units) moved by the guide's motion to
    the reference instant (module notes)."""
    sh = shifts(guide, fracs)
    return [np.asarray(p, np.float64) + s for p, s in zip(frames, sh)], sh


def _moving(guide) -> list:
    """Per frame (N_t,) bool: a point with a non-zero guess in either direction."""
    return [
        ((np.asarray(wf) > 0) & np.any(np.asarray(fw) != 0, axis=1))
        | ((np.asarray(wb) > 0) & np.any(np.asarray(bw) != 0, axis=1))
        for fw, wf, bw, wb in zip(guide.forward, guide.wf, guide.backward, guide.wb)
    ]


def _kept(new, old):
    """``new`` with ``old``'s guesses (and weights, keep factors) at the points where ``new``
    has no non-zero guess in either direction and ``old`` has one: a mover found by an earlier
    pass and lost by a later one keeps its motion."""
    take = [~n_ & o for n_, o in zip(_moving(new), _moving(old))]

    def pick(a, b):
        return [np.where(t[:, None] if np.ndim(x) == 2 else t, y, x) for t, x, y in zip(take, a, b)]

    def keeps(g, key, weights):
        k = getattr(g, key, None)
        return k if k is not None else [np.ones(len(w)) for w in weights]

    has_k = new.kf is not None or old.kf is not None
    return type(new)(
        forward=pick(new.forward, old.forward),
        backward=pick(new.backward, old.backward),
        wf=pick(new.wf, old.wf),
        wb=pick(new.wb, old.wb),
        clusters=list(new.clusters),
        kf=pick(keeps(new, "kf", new.wf), keeps(old, "kf", old.wf)) if has_k else None,
        kb=pick(keeps(new, "kb", new.wb), keeps(old, "kb", old.wb)) if has_k else None,
    )


def guided_passes(frames: list, seq, make_guide, passes: int | None = None) -> tuple:
    """(frames, guide, shifts, info): ``make_guide(frames) -> guide`` run ``passes`` times, each
    pass after the first on the frames de-skewed by the guide so far; the guide so far is the
    last pass's, with an earlier pass's guesses where it has none that moves (``_kept``: a
    mover whose skewed copies one pass registered and the next did not). The frames returned
    are de-skewed by the guide returned.
    info: {"passes", "ref_s", "moved" (fraction of the points shifted), "max_shift" (model units)}."""
    passes = PASSES if passes is None else passes
    offs = np.concatenate([np.asarray(t, np.float64) for t in seq.point_data[KEY]])
    ref = float(np.median(offs))
    fr = fractions(seq, ref)
    raw = [np.asarray(p, np.float64) for p in frames]
    guide = make_guide(raw)
    out, sh = deskew(raw, guide, fr)
    for _ in range(max(int(passes), 1) - 1):
        guide = _kept(make_guide(out), guide)
        out, sh = deskew(raw, guide, fr)
    n = sum(len(s) for s in sh)
    mag = np.concatenate([np.linalg.norm(s, axis=1) for s in sh]) if n else np.zeros(0)
    info = {
        "passes": max(int(passes), 1),
        "ref_s": ref,
        "moved": float((mag > 0).mean()) if n else 0.0,
        "max_shift": float(mag.max()) if n else 0.0,
    }
    return out, guide, sh, info
