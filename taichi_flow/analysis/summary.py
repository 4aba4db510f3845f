"""What a fit did, without the viewer: a short summary (stop reason, steps, seconds, how much
moves, how fast, how many tracks survive) and ``cost.png``, the cost curve drawn with OpenCV.

Speeds are metres per frame interval (the unit of flow.npz), also given in m/s when the fps is
known. A point "moves" when its forward flow is at least ``min_speed`` m/frame (default 5 mm,
above the depth noise of a tabletop camera); the viewer's flow arrows use the same threshold.
"""

from __future__ import annotations

import numpy as np

from capture.files import atomic_write_png

MIN_SPEED = 0.005  # m/frame: "moving" (the viewer draws arrows for these points only)


def flow_speeds(flow, T: int) -> list:
    """flow.npz dict -> list of (N_i,) speeds (m/frame), one per frame i < T-1 that has flow."""
    return [
        np.linalg.norm(np.asarray(flow[k], np.float64), axis=1) for i in range(T - 1) if (k := f"flow_{i:06d}") in flow
    ]


def run_summary(
    history=None,
    flow=None,
    tracks=None,
    *,
    num_frames: int,
    fps: float | None = None,
    min_speed: float = MIN_SPEED,
    metrics: dict | None = None,
) -> dict:
    """JSON-able summary of a run.

    history: history.json dict (``stop_reason``, ``step_cost``, ``epoch_seconds``, ...); flow: a
    flow.npz dict; tracks: a tracks.npz dict (``visible`` (T, Q)); metrics: metrics.json dict
    (optional: its EPE and track scores are copied). Keys missing from the inputs are left out.
    """
    out = {"num_frames": int(num_frames), "min_speed_m_per_frame": float(min_speed)}
    if fps:
        out["fps"] = float(fps)
    h = history or {}
    if "stop_reason" in h:
        out["stop_reason"] = str(h["stop_reason"])
    if isinstance(h.get("step_cost"), list):
        out["steps"] = len(h["step_cost"])
    if "seconds" in h:
        out["seconds"] = float(h["seconds"])
    elif isinstance(h.get("epoch_seconds"), list):
        out["seconds"] = float(np.sum(h["epoch_seconds"]))
    if isinstance(h.get("phases"), dict) and h["phases"]:
        out["phases"] = h["phases"]
    if isinstance(h.get("epoch_cost"), list) and h["epoch_cost"]:
        out["best_cost"] = float(np.nanmin(np.asarray(h["epoch_cost"], np.float64)))
    if flow is not None:
        s = flow_speeds(flow, num_frames)
        s = np.concatenate(s) if s else np.zeros(0)
        if len(s):
            out["moving_fraction"] = float(np.mean(s >= min_speed))
            out["speed_median_m_per_frame"] = float(np.median(s))
            out["speed_p95_m_per_frame"] = float(np.percentile(s, 95))
        c = [np.asarray(flow[k]) for i in range(num_frames - 1) if (k := f"confidence_{i:06d}") in flow]
        if c and sum(len(x) for x in c):
            from taichi_flow.analysis.confidence import CONFIDENT

            out["confident_fraction"] = float(np.mean(np.concatenate(c) > CONFIDENT))
            out["confident_threshold"] = float(CONFIDENT)
    if tracks is not None and "visible" in tracks:
        vis = np.asarray(tracks["visible"], bool)
        out["tracks"] = int(vis.shape[1])
        out["tracks_visible_at_end"] = int(vis[-1].sum())
    fm = (metrics or {}).get("flow") or {}
    for k in ("epe", "epe_dynamic", "epe_static", "dynamic_normalized_epe"):
        if k in fm and np.isfinite(fm[k]):
            out[k] = float(fm[k])
    tm = (metrics or {}).get("tracks") or {}
    for k in ("track_apd", "track_median_error", "track_within_2cm_last"):
        if isinstance(tm.get(k), (int, float)) and np.isfinite(tm[k]):
            out[k] = float(tm[k])
    return out


def format_summary(s: dict, fit_line: bool = True) -> str:
    """The summary as a few lines for the terminal (and the viewer's description panel).
    fit_line: begin with "fit: stopped by ..., N steps, S s" (the CLI leaves it out: its fit
    printed one timing line already); with the run's phases, end with where the time went."""
    lines = []
    fit = []
    if "stop_reason" in s:
        fit.append(f"stopped by {s['stop_reason']}")
    if "steps" in s:
        fit.append(f"{s['steps']} steps")
    if "seconds" in s:
        fit.append(f"{s['seconds']:.1f} s")
    if fit and fit_line:
        lines.append("fit: " + ", ".join(fit))
    if "moving_fraction" in s:
        fps = s.get("fps")

        def sp(v):
            return f"{v * 1000:.1f} mm/frame" + (f" ({v * fps:.3f} m/s)" if fps else "")

        lines.append(
            f"flow: {100 * s['moving_fraction']:.1f} % of points move >= "
            f"{s['min_speed_m_per_frame'] * 1000:g} mm/frame; speed median {sp(s['speed_median_m_per_frame'])}, "
            f"95th percentile {sp(s['speed_p95_m_per_frame'])}"
        )
    if "confident_fraction" in s:
        lines.append(
            f"confidence: {100 * s['confident_fraction']:.1f} % of the flow vectors above "
            f"{s['confident_threshold']:g} (analysis/confidence.py)"
        )
    if "tracks" in s:
        lines.append(f"tracks: {s['tracks_visible_at_end']} of {s['tracks']} visible in the last frame")
    scores = [f"{name} {s[k] * 1000:.2f} mm" for k, name in (("epe", "EPE"), ("epe_dynamic", "dynamic EPE")) if k in s]
    if "dynamic_normalized_epe" in s:
        scores.append(f"dynamic normalised EPE {s['dynamic_normalized_epe']:.3f}")
    if "track_median_error" in s:
        scores.append(f"track median error {s['track_median_error'] * 1000:.1f} mm")
    if "track_within_2cm_last" in s:
        scores.append(f"tracks within 2 cm in the last frame {100 * s['track_within_2cm_last']:.0f} %")
    if scores:
        lines.append("scores: " + ", ".join(scores))
    if s.get("phases"):
        from taichi_flow.fitting.progress import format_phases

        lines.append(format_phases(s["phases"]))
    return "\n".join(lines)


# ---- the cost curve -------------------------------------------------------------------------
CURVE_STEP = (110, 110, 110)  # RGB: per-step cost
CURVE_EPOCH = (255, 170, 40)  # RGB: per-epoch cost
CHUNK_MARK = (80, 170, 255)  # RGB: the dashed line where a chunk's fit begins


def chunk_starts(history) -> list:
    """The steps (on the cost curve's axis) where chunks 2, 3, ... of a chunked fit begin: the
    chunks' step counts (history.json's ``chunks``) added up; [] for an ordinary fit."""
    ch = (history or {}).get("chunks") or []
    steps = np.cumsum([int(c.get("steps") or 0) for c in ch if isinstance(c, dict)])
    return [int(b) for b in steps[:-1]]


def cost_image(history, width: int = 640, height: int = 360) -> np.ndarray | None:
    """(height, width, 3) uint8 RGB: the cost per step (grey) and per epoch (orange) against the
    optimiser step, on a log axis when the costs span more than a factor of 20; None without
    costs. Drawn with OpenCV (no matplotlib)."""
    import cv2

    h = history or {}
    step = np.asarray(h.get("step_cost") or [], np.float64)
    epoch = np.asarray(h.get("epoch_cost") or [], np.float64)
    if not len(step) and not len(epoch):
        return None
    ep_steps = np.cumsum(h["epoch_steps"]) if len(epoch) and len(h.get("epoch_steps") or []) == len(epoch) else None
    n = max(len(step), int(ep_steps[-1]) if ep_steps is not None and len(ep_steps) else len(epoch), 1)
    if ep_steps is None:  # epochs spread evenly over the steps
        ep_steps = np.linspace(n / max(len(epoch), 1), n, len(epoch))
    vals = np.concatenate([step, epoch])
    vals = vals[np.isfinite(vals)]
    if not len(vals):
        return None
    lo, hi = float(vals.min()), float(vals.max())
    log = lo > 0 and hi / lo > 20
    f = np.log10 if log else (lambda v: v)
    ylo, yhi = f(lo), f(hi)
    if yhi - ylo < 1e-12:
        ylo, yhi = ylo - 0.5, yhi + 0.5
    img = np.full((height, width, 3), 24, np.uint8)
    L, R, T, B = 70, 16, 30, 40  # margins
    pw, ph = width - L - R, height - T - B

    def px(x, y):
        xx = L + (np.asarray(x, np.float64) / n) * pw
        yy = T + (1 - (f(np.asarray(y, np.float64)) - ylo) / (yhi - ylo)) * ph
        return np.stack([xx, yy], 1).round().astype(np.int32)

    grey = (90, 90, 90)
    cv2.rectangle(img, (L, T), (L + pw, T + ph), grey, 1)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for q in (0.0, 0.5, 1.0):
        yv = ylo + q * (yhi - ylo)
        y = int(round(T + (1 - q) * ph))
        cv2.line(img, (L - 4, y), (L, y), grey, 1)
        label = f"{10**yv:.3g}" if log else f"{yv:.3g}"
        cv2.putText(img, label, (4, y + 4), font, 0.4, (200, 200, 200), 1, cv2.LINE_AA)
    for q in (0.0, 0.5, 1.0):
        x = int(round(L + q * pw))
        cv2.line(img, (x, T + ph), (x, T + ph + 4), grey, 1)
        cv2.putText(img, f"{int(round(q * n))}", (x - 10, T + ph + 18), font, 0.4, (200, 200, 200), 1, cv2.LINE_AA)
    cv2.putText(img, "optimiser step", (L + pw // 2 - 50, height - 6), font, 0.45, (200, 200, 200), 1, cv2.LINE_AA)
    for c, b in enumerate(chunk_starts(h)):  # a chunked fit: where each chunk's own fit begins
        x = int(round(L + (b / n) * pw))
        for y0 in range(T, T + ph, 8):  # dashed
            cv2.line(img, (x, y0), (x, min(y0 + 4, T + ph)), CHUNK_MARK, 1)
        cv2.putText(img, f"chunk {c + 2}", (x + 3, T + 12), font, 0.35, CHUNK_MARK, 1, cv2.LINE_AA)
    title = "training cost" + (" (log scale)" if log else "") + ": per step (grey), per epoch (orange)"
    cv2.putText(img, title, (L, 20), font, 0.45, (230, 230, 230), 1, cv2.LINE_AA)
    ok = np.isfinite(step)
    if ok.sum() > 1:
        cv2.polylines(img, [px(np.nonzero(ok)[0] + 1, step[ok])], False, CURVE_STEP, 1, cv2.LINE_AA)
    ok = np.isfinite(epoch)
    if ok.sum() > 1:
        cv2.polylines(img, [px(ep_steps[ok], epoch[ok])], False, CURVE_EPOCH, 2, cv2.LINE_AA)
    elif ok.sum() == 1:
        cv2.circle(img, tuple(int(v) for v in px(ep_steps[ok], epoch[ok])[0]), 3, CURVE_EPOCH, -1)
    return img


def write_cost_png(path: str, history) -> str | None:
    """Write ``cost_image(history)`` to ``path`` (PNG, atomically); returns the path, or None when
    the history holds no costs."""
    img = cost_image(history)
    if img is None:
        return None
    atomic_write_png(path, img)
    return path
