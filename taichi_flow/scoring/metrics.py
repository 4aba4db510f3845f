"""Scene-flow and point-track metrics, in metres, against ground truth (``capture.groundtruth``).

Flow is a displacement per frame interval (metres per frame). Definitions follow the AV2 2024
challenge (docs/objective.md §6): EPE, AccS/AccR, threeway EPE (Chodosh et al.) and the bucketed
"dynamic normalised EPE"; plus the PyTorch reference's ``evaluate`` / ``evaluate_tracks`` keys
(``epe_dynamic``, ``epe_static``, ``rel_dynamic``, ``track_*``) so that figures compare.

Thresholds per preset (``presets.py``): ``tabletop`` (strict/relaxed 5 / 10 mm, dynamic above
0.03 m/s, speed buckets of 4 mm/frame x 25 plus one open bucket) and ``lidar`` (50 / 100 mm,
0.5 m/s, 0.04 m/frame x 50 plus [2.0, inf)). Pure NumPy; no Taichi.
"""

from __future__ import annotations

import json
import math

import numpy as np

from capture.files import atomic_write_text

from taichi_flow.fitting import presets

REFERENCE_DYNAMIC = 0.002  # m/frame: the PyTorch reference's "moving" threshold for epe_dynamic / rel_dynamic
RELATIVE_STRICT, RELATIVE_RELAXED = 0.05, 0.10  # AccS / AccR relative-error alternatives
TRACK_DELTAS = (1, 2, 4, 8, 16)  # APD multiples of ``base``
_EPS = 1e-10  # as av2's relative error: EPE / (|gt| + eps)


# ---------------------------------------------------------------------------------------------
# Building blocks (shared with av2_metrics)
# ---------------------------------------------------------------------------------------------
def _mean(x) -> float:
    return float(np.mean(x)) if len(x) else float("nan")


def _nanmean(vals) -> float:
    v = np.asarray([x for x in vals if x is not None and not np.isnan(x)], dtype=np.float64)
    return float(v.mean()) if len(v) else float("nan")


def accuracy(err: np.ndarray, gt_speed: np.ndarray, threshold: float, relative: float) -> float:
    """Fraction of points with EPE < threshold (m) OR EPE / |gt| < relative (AV2's AccS / AccR)."""
    if len(err) == 0:
        return float("nan")
    rel = err / (gt_speed + _EPS)
    return float(np.mean((err < threshold) | (rel < relative)))


def bucket_edges(width: float, count: int) -> np.ndarray:
    """Speed-bucket edges (m/frame): 0, w, 2w, ..., count*w, inf -> count + 1 buckets."""
    if not (width > 0) or count < 1:
        raise ValueError(f"bucket width must be > 0 and count >= 1, got {width}, {count}")
    return np.concatenate([np.linspace(0.0, width * count, count + 1), [np.inf]])


def threeway_epe(err: np.ndarray, gt_speed: np.ndarray, foreground: np.ndarray, threshold: float) -> dict:
    """Threeway EPE (Chodosh et al.): BS, FS, FD and their mean (NaN components skipped).

    err, gt_speed (N,) metres per frame; foreground (N,) bool; threshold m/frame (dynamic if
    speed >= threshold). BS uses background points in the static bucket only.
    """
    dyn = gt_speed >= threshold
    bs = _mean(err[~foreground & ~dyn])
    fs = _mean(err[foreground & ~dyn])
    fd = _mean(err[foreground & dyn])
    return {
        "BS": bs,
        "FS": fs,
        "FD": fd,
        "threeway": _nanmean([bs, fs, fd]),
        "counts": {
            "BS": int(np.sum(~foreground & ~dyn)),
            "FS": int(np.sum(foreground & ~dyn)),
            "FD": int(np.sum(foreground & dyn)),
        },
    }


def bucketed_epe(
    err: np.ndarray, gt_speed: np.ndarray, classes: np.ndarray, edges: np.ndarray, class_names: dict | None = None
) -> dict:
    """Bucketed / "dynamic normalised EPE" (docs/objective.md §6.2), pooled over all given points.

    err, gt_speed (N,) m/frame; classes (N,) int class id per point (points whose id is not in
    ``class_names``, when given, are ignored); edges (B+1,) m/frame. Bucket 0 is static (mean
    EPE, un-normalised); for b >= 1 NEPE = mean EPE / mean |gt|. Dynamic_c = unweighted nanmean
    over non-empty dynamic buckets; the headline is the nanmean over classes.
    """
    b = np.clip(np.searchsorted(edges, gt_speed, side="right") - 1, 0, len(edges) - 2)
    ids = sorted(class_names) if class_names is not None else sorted(int(c) for c in np.unique(classes))
    per_class = {}
    for c in ids:
        m = classes == c
        name = class_names[c] if class_names is not None else str(c)
        rows = []
        for k in range(len(edges) - 1):
            mk = m & (b == k)
            n = int(mk.sum())
            e = _mean(err[mk])
            v = _mean(gt_speed[mk])
            rows.append(
                {
                    "count": n,
                    "epe": e,
                    "speed": v,
                    "normalized": e if k == 0 else (e / v if n and v > 0 else float("nan")),
                }
            )
        dyn = [r["normalized"] for r in rows[1:] if r["count"]]
        per_class[name] = {
            "static_epe": rows[0]["epe"],
            "dynamic_normalized": _nanmean(dyn),
            "count": int(m.sum()),
            "dynamic_count": int(sum(r["count"] for r in rows[1:])),
            "buckets": rows,
        }
    return {
        "mean_dynamic_normalized": _nanmean([v["dynamic_normalized"] for v in per_class.values()]),
        "mean_static_epe": _nanmean([v["static_epe"] for v in per_class.values()]),
        "edges": [float(x) for x in edges],
        "classes": per_class,
    }


# ---------------------------------------------------------------------------------------------
# Scene flow
# ---------------------------------------------------------------------------------------------
def _object_names(objects: dict | None) -> dict:
    names = (objects or {}).get("names", {})
    if isinstance(names, list):
        return {i: str(n) for i, n in enumerate(names)}
    return {int(k): str(v) for k, v in names.items()}


_SUMS = ("count", "err", "speed", "rel", "acc_strict", "acc_relaxed")  # per-group sums, in this order


class FlowScorer:
    """Scene-flow metrics accumulated frame by frame in bounded memory (``score_flow``'s results).

    ``add(pred, gt, label, frame)`` reduces one batch of points to sums per group of (object id,
    speed bucket, dynamic at the preset's threshold, moving at the reference's 2 mm/frame) and
    keeps its errors for the median; ``result()`` forms the means. Memory does not grow with the number of
    points except for the errors kept for the median (float32, 4 bytes a point: 1.2 MB per
    640x480 frame, against ~50 MB when every array was pooled), so a long recording is scored one
    frame at a time. Every mean equals the pooled one up to float64 summation order; the median is
    that of the float32-rounded errors (within 6e-8 relative).
    Arguments as ``score_flow``.
    """

    def __init__(
        self,
        *,
        fps: float,
        objects: dict | None = None,
        dynamic_speed: float | None = None,
        strict: float | None = None,
        relaxed: float | None = None,
        bucket_width: float | None = None,
        num_buckets: int | None = None,
        preset: str = "tabletop",
    ):
        cfg = dict(presets.get(preset).metrics)
        for k, v in (
            ("dynamic_speed", dynamic_speed),
            ("strict", strict),
            ("relaxed", relaxed),
            ("bucket_width", bucket_width),
            ("num_buckets", num_buckets),
        ):
            if v is not None:
                cfg[k] = v
        if not (fps and fps > 0):
            raise ValueError(f"fps must be positive, got {fps!r}")
        self.cfg, self.preset, self.fps, self.objects = cfg, preset, float(fps), objects
        self.names = _object_names(objects)
        static_names = set((objects or {}).get("static", []))
        self.static_ids = {0} | {i for i, n in self.names.items() if n in static_names}
        self.thr = cfg["dynamic_speed"] / self.fps  # m/frame
        self.edges = bucket_edges(cfg["bucket_width"], int(cfg["num_buckets"]))
        self.groups = {}  # (label, bucket, dynamic, moving) -> (6,) float64 sums of _SUMS
        self.frames = {}  # frame -> [count, sum err]
        self.errors = []  # float32 errors per add, for the median

    def add(self, pred, gt, label, frame=None) -> None:
        """pred, gt (N, 3) metres per frame interval; label (N,) object ids; frame None, an int or (N,)."""
        pred, gt, label = np.asarray(pred), np.asarray(gt), np.asarray(label)
        if pred.shape != gt.shape or gt.ndim != 2 or gt.shape[1] != 3:
            raise ValueError(f"pred and gt must both be (N, 3) metres; got {pred.shape} and {gt.shape}")
        if frame is not None and np.isscalar(frame):
            frame = np.full(len(gt), int(frame), np.int64)
        elif frame is not None:
            frame = np.asarray(frame, np.int64)
        if label.shape != (len(gt),) or (frame is not None and frame.shape != (len(gt),)):
            raise ValueError(f"label (and frame) must be ({len(gt)},), got {label.shape}")
        ok = np.isfinite(gt).all(1) & (label >= 0)
        if not np.all(np.isfinite(pred[ok])):
            raise ValueError("pred contains NaN or infinite flow at points that have ground truth")
        pred, gt, label = pred[ok].astype(np.float64), gt[ok].astype(np.float64), label[ok].astype(np.int64)
        if not len(gt):
            return
        err = np.linalg.norm(pred - gt, axis=1)
        speed = np.linalg.norm(gt, axis=1)
        rel = err / (speed + _EPS)
        b = np.clip(np.searchsorted(self.edges, speed, side="right") - 1, 0, len(self.edges) - 2)
        dyn, moving = speed >= self.thr, speed >= REFERENCE_DYNAMIC
        vals = np.stack(
            [
                np.ones_like(err),
                err,
                speed,
                np.where(moving, err / np.where(moving, speed, 1.0), 0.0),
                ((err < self.cfg["strict"]) | (rel < RELATIVE_STRICT)).astype(np.float64),
                ((err < self.cfg["relaxed"]) | (rel < RELATIVE_RELAXED)).astype(np.float64),
            ],
            1,
        )
        nb = len(self.edges) - 1
        code = ((label * nb + b) * 2 + dyn) * 2 + moving  # one int64 per (label, bucket, dynamic, moving)
        uk, inv = np.unique(code, return_inverse=True)
        sums = np.stack([np.bincount(inv, weights=vals[:, c], minlength=len(uk)) for c in range(len(_SUMS))], 1)
        for c, v in zip(uk.tolist(), sums):
            k = (c // (4 * nb), (c // 4) % nb, (c // 2) % 2, c % 2)
            self.groups[k] = self.groups.get(k, 0.0) + v
        if frame is not None:
            frame = frame[ok]
            uf, finv = np.unique(frame, return_inverse=True)
            fsum = np.stack(
                [np.bincount(finv, minlength=len(uf)), np.bincount(finv, weights=err, minlength=len(uf))], 1
            )
            for f, v in zip(uf.tolist(), fsum):
                self.frames[f] = self.frames.get(f, 0.0) + v
        self.errors.append(err.astype(np.float32))

    @staticmethod
    def _m(s, i=1) -> float:
        return float(s[i] / s[0]) if s[0] else float("nan")

    def median(self) -> float:
        if not self.errors:
            return float("nan")
        self.errors = [np.concatenate(self.errors)]
        return float(np.median(self.errors[0].astype(np.float64)))

    def result(self) -> dict:
        """The metrics of every point added (``score_flow``'s dict; NaN where a subset is empty)."""
        cfg, thr = self.cfg, self.thr
        K = np.array(list(self.groups), np.int64).reshape(-1, 4)  # label, bucket, dynamic, moving
        V = np.array(list(self.groups.values()), np.float64).reshape(-1, len(_SUMS))
        lab, bkt, dyn, mov = K[:, 0], K[:, 1], K[:, 2].astype(bool), K[:, 3].astype(bool)
        total = lambda mask: V[mask].sum(0)
        allp, moving, still = V.sum(0), total(mov), total(~mov)
        out = {
            "preset": self.preset,
            "fps": self.fps,
            "num_points": int(allp[0]),
            "dynamic_threshold_m_per_frame": thr,
            "epe": self._m(allp),
            "epe_median": self.median(),
            "acc_strict": self._m(allp, 4),
            "acc_relaxed": self._m(allp, 5),
            "strict_m": cfg["strict"],
            "relaxed_m": cfg["relaxed"],
            "epe_dynamic": self._m(moving),
            "epe_static": self._m(still),
            "rel_dynamic": self._m(moving, 3),
            "num_moving": int(moving[0]),
        }
        fg = ~np.isin(lab, list(self.static_ids))
        parts = {"BS": total(~fg & ~dyn), "FS": total(fg & ~dyn), "FD": total(fg & dyn)}
        tw = {k: self._m(v) for k, v in parts.items()}
        out["threeway"] = {
            **tw,
            "threeway": _nanmean(list(tw.values())),
            "counts": {k: int(v[0]) for k, v in parts.items()},
        }
        ids = sorted(set(lab.tolist()))
        cls_names = {i: self.names.get(i, str(i)) for i in ids}
        per_class = {}
        for c in ids:
            rows = []
            for k in range(len(self.edges) - 1):
                s = total((lab == c) & (bkt == k))
                e, v = self._m(s), self._m(s, 2)
                rows.append(
                    {
                        "count": int(s[0]),
                        "epe": e,
                        "speed": v,
                        "normalized": e if k == 0 else (e / v if s[0] and v > 0 else float("nan")),
                    }
                )
            dynr = [r["normalized"] for r in rows[1:] if r["count"]]
            per_class[cls_names[c]] = {
                "static_epe": rows[0]["epe"],
                "dynamic_normalized": _nanmean(dynr),
                "count": int(sum(r["count"] for r in rows)),
                "dynamic_count": int(sum(r["count"] for r in rows[1:])),
                "buckets": rows,
            }
        bk = {
            "mean_dynamic_normalized": _nanmean([v["dynamic_normalized"] for v in per_class.values()]),
            "mean_static_epe": _nanmean([v["static_epe"] for v in per_class.values()]),
            "edges": [float(x) for x in self.edges],
            "classes": per_class,
        }
        out["dynamic_normalized_epe"] = bk["mean_dynamic_normalized"]
        out["buckets"] = bk
        per_obj = {}
        for i in ids:
            m, md, mm = total(lab == i), total((lab == i) & dyn), total((lab == i) & mov)
            c = per_class[cls_names[i]]
            per_obj[str(i)] = {
                "name": cls_names[i],
                "count": int(m[0]),
                "epe": self._m(m),
                "epe_dynamic": self._m(md),
                "dynamic_count": int(md[0]),
                "dynamic_normalized": c["dynamic_normalized"],
                "static_epe": c["static_epe"],
                "foreground": bool(i not in self.static_ids),
                # the reference's epe_dyn_obj{g}: moving >= 2 mm/frame, reported when > 20 points
                "epe_moving": self._m(mm) if mm[0] > 20 else float("nan"),
            }
        out["per_object"] = per_obj
        if len(self.frames) > 1:
            out["per_frame"] = {str(int(f)): float(v[1] / v[0]) for f, v in sorted(self.frames.items())}
        return out


def score_flow(
    pred,
    gt,
    label,
    *,
    fps: float,
    frame=None,
    objects: dict | None = None,
    dynamic_speed: float | None = None,
    strict: float | None = None,
    relaxed: float | None = None,
    bucket_width: float | None = None,
    num_buckets: int | None = None,
    preset: str = "tabletop",
) -> dict:
    """Score predicted flow against GT flow, pooled over all points given (a ``FlowScorer`` fed once,
    or once per frame when lists are given).

    pred, gt: (N, 3) metres per frame interval (or lists of per-frame arrays, pooled); label (N,)
    object ids (-1 no return: ignored; 0 background; ids named in objects["static"] count as
    background too). Points with non-finite GT are ignored; a non-finite prediction is an error.
    fps converts ``dynamic_speed`` (m/s) to m/frame. frame: optional (N,) frame index per point
    (or an int) for a per-frame EPE table; lists of arrays get it automatically.
    Returns a JSON-able dict (NaN where a subset is empty); see ``format_table``.
    """
    sc = FlowScorer(
        fps=fps,
        objects=objects,
        dynamic_speed=dynamic_speed,
        strict=strict,
        relaxed=relaxed,
        bucket_width=bucket_width,
        num_buckets=num_buckets,
        preset=preset,
    )
    if isinstance(pred, (list, tuple)):
        if not (
            isinstance(gt, (list, tuple)) and isinstance(label, (list, tuple)) and len(pred) == len(gt) == len(label)
        ):
            raise ValueError("pred, gt and label must be lists of the same length (one array per frame)")
        for i, (p, g, lab) in enumerate(zip(pred, gt, label)):
            sc.add(p, g, lab, i if frame is None else frame[i])
    else:
        sc.add(pred, gt, label, frame)
    return sc.result()


def score_flow_npz(flow: dict, gt, **kw) -> dict:
    """Score a run's ``flow.npz`` (a dict-like of its keys) against ``gt`` (a
    ``capture.groundtruth.GroundTruth``) at the fitted pixels.

    Uses ``flow_image_%06d`` (full resolution) where present, else ``flow_%06d`` at
    ``pixels_%06d``. ``fps`` defaults to the GT's objects.json fps. Other keywords: ``score_flow``.
    """
    kw.setdefault("fps", gt.fps)
    kw.setdefault("objects", gt.objects)
    sc = FlowScorer(**kw)
    scored = 0
    for i in range(len(gt)):  # one frame of ground truth at a time
        k = f"{i:06d}"
        if f"flow_image_{k}" in flow:
            p = np.asarray(flow[f"flow_image_{k}"]).reshape(-1, 3)
            g, lab = gt.flow(i).reshape(-1, 3), gt.label(i).reshape(-1)
            has = np.isfinite(p).all(1)
            g = np.where(has[:, None], g, np.nan)  # pixels without a prediction are not scored
            p = np.where(has[:, None], p, 0.0)
        elif f"flow_{k}" in flow and f"pixels_{k}" in flow:
            p = np.asarray(flow[f"flow_{k}"])
            g, lab = gt.sample(i, flow[f"pixels_{k}"])
        else:
            continue
        sc.add(p, g, lab, i)
        scored += 1
    if not scored:
        raise ValueError(f"{gt.path}: the flow has no frame with flow_%06d + pixels_%06d or flow_image_%06d to score")
    return sc.result()


# ---------------------------------------------------------------------------------------------
# Point tracks
# ---------------------------------------------------------------------------------------------
def score_tracks(
    pred: np.ndarray, gt: np.ndarray, visible: np.ndarray, query_frame: np.ndarray, *, base: float = 0.001
) -> dict:
    """Track metrics over visible GT points, each track's query frame excluded.

    pred, gt (T, Q, 3) metres; visible (T, Q) bool; query_frame (Q,) int. A non-finite predicted
    position counts as a miss (infinite error). base (m): APD thresholds are {1,2,4,8,16} x base
    (0.001 = the PyTorch reference's 1-16 mm; use 0.01 for a coarser 1-16 cm scale).
    Returns track_apd, track_median_error (m), track_within_2cm_last, and counts.
    """
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    visible, query_frame = np.asarray(visible, bool), np.asarray(query_frame, np.int64)
    if pred.shape != gt.shape or gt.ndim != 3 or gt.shape[2] != 3:
        raise ValueError(f"pred and gt tracks must both be (T, Q, 3); got {pred.shape} and {gt.shape}")
    T, Q = gt.shape[:2]
    if visible.shape != (T, Q) or query_frame.shape != (Q,):
        raise ValueError(f"visible must be ({T}, {Q}) and query_frame ({Q},); got {visible.shape}, {query_frame.shape}")
    err = np.linalg.norm(pred - gt, axis=-1)
    err[~np.isfinite(err)] = np.inf
    mask = visible & (np.arange(T)[:, None] != query_frame[None, :])
    ev = err[mask]
    last = err[-1][mask[-1]]
    apd = [float(np.mean(ev < d * base)) if len(ev) else float("nan") for d in TRACK_DELTAS]
    return {
        "track_apd": _nanmean(apd),
        "track_apd_per_delta": {f"{d * base:g}": a for d, a in zip(TRACK_DELTAS, apd)},
        "track_median_error": float(np.median(ev)) if len(ev) else float("nan"),
        "track_within_2cm_last": float(np.mean(last < 0.02)) if len(last) else float("nan"),
        "track_points_scored": int(len(ev)),
        "track_count": int(Q),
        "track_apd_base": float(base),
    }


# ---------------------------------------------------------------------------------------------
# Output
# ---------------------------------------------------------------------------------------------
def _fmt(v) -> str:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.5f}"
    return str(v)


# units of the printed table (metrics.json keeps metres): lengths in mm, the rest as named
_MM_KEYS = {
    "epe",
    "epe_median",
    "epe_dynamic",
    "epe_static",
    "epe_moving",
    "strict_m",
    "relaxed_m",
    "static_epe",
    "mean_static_epe",
    "track_median_error",
    "track_apd_base",
    "BS",
    "FS",
    "FD",
    "threeway",
}
_UNITS = {
    "dynamic_threshold_m_per_frame": "m/frame",
    "fps": "frames/s",
    "acc_strict": "fraction",
    "acc_relaxed": "fraction",
    "rel_dynamic": "fraction",
    "track_apd": "fraction",
    "track_within_2cm_last": "fraction",
    "dynamic_normalized_epe": "EPE / speed",
    "mean_dynamic_normalized": "EPE / speed",
}


def _fmt_unit(k, v) -> str:
    """A value with its unit, as the table prints it: metres as mm."""
    if k in _MM_KEYS and isinstance(v, float) and not math.isnan(v):
        return f"{v * 1000:.3f} mm"
    return _fmt(v) + (f" {_UNITS[k]}" if k in _UNITS and isinstance(v, float) else "")


def _mm(v) -> str:
    return f"{v * 1000:.2f}" if isinstance(v, float) and not math.isnan(v) else _fmt(v)


def format_table(metrics: dict) -> str:
    """A readable plain-text table of a ``score_flow`` / ``score_tracks`` / ``score_av2`` dict,
    every value with its unit (lengths in mm)."""
    lines = []
    sections = {k: v for k, v in metrics.items() if isinstance(v, dict) and ("epe" in v or "track_apd" in v)}
    for name, sub in sections.items():  # e.g. {"flow": score_flow(...), "tracks": score_tracks(...)}
        lines += [f"== {name} ==", format_table(sub), ""]
    scalars = [(k, v) for k, v in metrics.items() if isinstance(v, (int, float, str)) and not isinstance(v, bool)]
    w = max([len(k) for k, _ in scalars] + [10])
    for k, v in scalars:
        lines.append(f"{k:<{w}}  {_fmt_unit(k, v)}")
    for key in ("threeway", "official"):
        if isinstance(metrics.get(key), dict):
            t = metrics[key]
            lines.append("")
            lines.append(
                f"{key}: " + "  ".join(f"{k} {_fmt_unit(k, v)}" for k, v in t.items() if not isinstance(v, dict))
            )
    bk = metrics.get("buckets")
    if isinstance(bk, dict) and "classes" in bk:
        lines.append("")
        lines.append(f"{'class':<20} {'points':>8} {'dynamic':>8} {'static EPE mm':>14} {'dyn norm EPE':>13}")
        for name, c in bk["classes"].items():
            lines.append(
                f"{name[:20]:<20} {c['count']:>8} {c['dynamic_count']:>8} {_mm(c['static_epe']):>14} "
                f"{_fmt(c['dynamic_normalized']):>13}"
            )
    po = metrics.get("per_object")
    if isinstance(po, dict) and po:
        lines.append("")
        lines.append(f"{'object':<20} {'points':>8} {'EPE mm':>9} {'dyn EPE mm':>11} {'dyn norm':>9}")
        for i, o in po.items():
            lines.append(
                f"{(i + ' ' + o['name'])[:20]:<20} {o['count']:>8} {_mm(o['epe']):>9} "
                f"{_mm(o['epe_dynamic']):>11} {_fmt(o['dynamic_normalized']):>9}"
            )
    return "\n".join(lines)


def _json_safe(x):
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return _json_safe(x.tolist())
    if isinstance(x, (np.floating, float)):
        return None if not math.isfinite(float(x)) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def write_metrics(path: str, metrics: dict) -> None:
    """Write metrics as JSON atomically; NaN / inf become null (strict JSON)."""
    atomic_write_text(path, json.dumps(_json_safe(metrics), indent=1, allow_nan=False) + "\n")
