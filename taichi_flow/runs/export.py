"""Exporting fitted runs for training and for other tools: per-frame flow labels and tracks.

``export_run(run_dir, out_dir, fmt)`` reads a run folder (``load_run``: config.json,
sequence.npz; and RUN/flow.npz, RUN/tracks.npz) and writes ``out_dir`` (a temp folder renamed
into place, so a failure leaves nothing half-written). Layouts (docs/export-format.md):

- every frame i has one row per fitted point: ``x, y, z`` (float32 metres), the forward flow
  ``flow_tx_m, flow_ty_m, flow_tz_m`` (float32 metres over one frame interval, i -> i+1),
  ``flow_is_valid`` (bool; False on the last frame, which has no next frame), ``row, col``
  (int32 source pixel, RGB-D runs), and where ground truth exists ``classes`` (int32 object id
  of the recording's gt/label image, or the Argoverse 2 category index) and ``is_dynamic``.
- RGB-D runs: coordinates and flow in frame i's camera (OpenCV axes: x right, y down, z
  forward), as RUN/flow.npz has them. ``is_dynamic``: the ground-truth flow's speed at the
  point's pixel is at least the preset's dynamic speed (tabletop 0.03 m/s).
- LiDAR runs (Argoverse 2): coordinates in sweep i's own ego frame and flow in the Argoverse 2
  ``flow_labels`` convention (p + flow = where the point is at sweep i+1, in sweep i+1's ego
  frame, ego motion included), plus ``keep_index`` (the row of the raw sweep); ``classes`` and
  ``is_dynamic`` on the labelled first sweep when the log has flow_labels.feather.

Formats: ``npz`` (frame_%06d.npz, one array per column, x/y/z as ``points`` (N, 3) and the flow
as ``flow`` (N, 3)), ``feather`` (frame_%06d.feather, the columns above), ``csv`` (flow.csv, one
row per point per frame with a ``frame`` and ``point`` column; objects/ID-NAME.csv per object
when labels exist), ``ply`` (flow_%06d.ply: binary PLY with x, y, z, the flow, ``speed_m``
(|flow|, metres per frame), validity and a speed colour). Tracks (RUN/tracks.npz): tracks.npz,
tracks.feather / tracks.csv (one row per track per frame), or tracks_%06d.ply frames.
``meta.json`` names the run, the recording, the frames' axes, the columns and the class names.
A run whose flow.npz has ``confidence_%06d`` (analysis/confidence.py) adds a ``confidence``
column (float32 in [0, 1]; 0 on the last frame); with ``min_confidence`` the vectors below it are
dropped from the labels (``flow_is_valid`` False, flow zero), the points kept. ``tapvid3d``
(tapvid3d.npz: the tracks only, in TAPVid-3D's layout) carries tracks.npz's ``confidence``
(T, Q) beside ``visibility``; with ``min_confidence`` the track steps below it are not visible.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile

import numpy as np

from capture.files import atomic_savez, atomic_write, atomic_write_text, default_mode
from taichi_flow.errors import UserError

FORMATS = ("npz", "feather", "ply", "csv", "tapvid3d")
FLOW_COLUMNS = ("flow_tx_m", "flow_ty_m", "flow_tz_m")


class ExportError(UserError, ValueError):
    """A run cannot be exported (a missing or unreadable file, an existing output)."""


# ---- frames as columns ---------------------------------------------------------------------


def label_convention_flow(points, flow, pose_i, pose_next, points_in_common: bool):
    """Flow of frame i in the Argoverse 2 label convention -> (points in ego_i (N, 3), flow (N, 3)).

    points, flow: (N, 3) metres as RUN/flow.npz has them: in the common frame (common axes) when
    ``points_in_common``, else in ego_i coordinates with ego_i axes. pose_i, pose_next: (4, 4)
    ego_i -> common and ego_{i+1} -> common. Returns float32 ego_i points p and the flow
    ``pose_next^-1 (c + f_c) - p`` with c = pose_i p (a static point gets the ego motion's flow).
    """
    P, Q = np.asarray(pose_i, np.float64), np.asarray(pose_next, np.float64)
    x, f = np.asarray(points, np.float64), np.asarray(flow, np.float64)
    if points_in_common:
        c, f_c = x, f
        p = (c - P[:3, 3]) @ P[:3, :3]  # R^T (c - t)
    else:
        p = x
        c = p @ P[:3, :3].T + P[:3, 3]
        f_c = f @ P[:3, :3].T
    q = c + f_c
    target = (q - Q[:3, 3]) @ Q[:3, :3]
    return p.astype(np.float32), (target - p).astype(np.float32)


def _lidar_poses(run):
    """(T, 4, 4) ego_i -> common and whether flow.npz's points are in the common frame, or None."""
    seq = run.sequence
    if run.poses is not None:
        return np.asarray(run.poses, np.float64), False
    if seq.meta.get("ego_to_common") is not None and seq.meta.get("common_frame", True):
        return np.asarray(seq.meta["ego_to_common"], np.float64), True
    return None


def _rgbd_gt(run, rec_path, T):
    """Per-frame (classes, is_dynamic) at the run's pixels from RECORDING/gt, or None.

    Sequence frame i is recording frame ``seq.recording_frames[i]`` (empty frames may have been
    skipped), so its labels and ground-truth speed are read from that recording frame's images
    (``capture.groundtruth``, one frame at a time)."""
    from capture.groundtruth import GroundTruthError, has_gt, load_gt

    seq = run.sequence
    if not rec_path or seq.pixels is None or not has_gt(rec_path):
        return None, {}
    try:
        gt = load_gt(rec_path)
    except GroundTruthError as e:
        raise ExportError(str(e)) from None
    fr = seq.recording_frames
    if fr[-1] >= len(gt.label_files):
        return None, {}
    from taichi_flow.fitting.presets import PRESETS

    preset = run.config.get("fit", {}).get("preset", "tabletop")
    fps = float(gt.fps or seq.fps)
    thr = PRESETS.get(preset, PRESETS["tabletop"]).metrics["dynamic_speed"] / fps  # m/frame
    classes, dynamic = [], []
    for i in range(T):
        j = fr[i]
        try:
            if j < len(gt):
                g, lab = gt.sample(j, seq.pixels[i])
                with np.errstate(invalid="ignore"):
                    dyn = np.linalg.norm(g, axis=1) >= thr
            else:  # the last frame may have labels but no flow
                px = np.asarray(seq.pixels[i])
                lab = gt.label(j)[px[:, 0], px[:, 1]]
                dyn = np.zeros(len(px), bool)
        except (GroundTruthError, IndexError) as e:
            raise ExportError(
                f"{gt.path}: unreadable ground truth for the run's pixels of recording frame {j} ({e})"
            ) from None
        classes.append(lab.astype(np.int32))
        dynamic.append(dyn)
    return (classes, dynamic), gt.object_names()


def frame_tables(run, flow: dict, recording: str | None = None, min_confidence: float | None = None) -> tuple:
    """The run's frames as columns -> (list of T dicts name -> (N_i,) or (N_i, k) array, meta dict).
    The classes come from the recording the run was fitted to (``recording``, or the path kept in
    config.json, checked against its digest: ``Run.find_recording``); a run whose recording had
    ground truth is refused when it is missing, rather than exported without its classes."""
    seq = run.sequence
    T = run.num_frames
    lidar = seq.meta.get("kind") == "av2" or run.config.get("fit", {}).get("preset") == "lidar"
    poses = _lidar_poses(run) if lidar else None
    info = run.recording_info
    rec_path = run.find_recording(recording, option="--recording", required=bool(info and info.get("has_gt")))
    frames = []
    for i in range(T):
        key = f"points_{i:06d}"
        if key not in flow:
            raise ExportError(f"{run.file('flow.npz')}: has no {key} (the run has {T} frames)")
        pts = np.asarray(flow[key], np.float32)
        n = len(pts)
        fk = f"flow_{i:06d}"
        if i < T - 1:
            if fk not in flow or np.shape(flow[fk]) != (n, 3):
                raise ExportError(f"{run.file('flow.npz')}: {fk} is missing or not ({n}, 3)")
            f = np.asarray(flow[fk], np.float32)
            valid = np.isfinite(f).all(1)
            if not valid.all():  # the field's flow is finite wherever it is defined: NaN is a broken run
                raise ExportError(
                    f"{run.file('flow.npz')}: {fk} holds NaN or infinite flow at {int((~valid).sum())} "
                    f"of {n} points; nothing exported (refit the run, then `taichi-flow flow RUN`)"
                )
        else:
            f = np.zeros((n, 3), np.float32)
            valid = np.zeros(n, bool)
        conf = _confidence(run, flow, i, n, T, min_confidence)
        if conf is not None and min_confidence is not None:
            valid = valid & (conf >= float(min_confidence))
        if poses is not None and i < T - 1:
            pts, f = label_convention_flow(pts, f, poses[0][i], poses[0][i + 1], poses[1])
        elif poses is not None:
            pts, _ = label_convention_flow(pts, f, poses[0][i], poses[0][i], poses[1])
        t = {"points": pts, "flow": np.where(valid[:, None], f, 0).astype(np.float32), "flow_is_valid": valid}
        if f"pixels_{i:06d}" in flow:
            t["pixels"] = np.asarray(flow[f"pixels_{i:06d}"], np.int32)
        if "keep_index" in seq.point_data:
            t["keep_index"] = np.asarray(seq.point_data["keep_index"][i], np.int64)
        if conf is not None:
            t["confidence"] = conf
        frames.append(t)
    names = {}
    if lidar:
        _lidar_gt(run, rec_path, frames)
    else:
        gt, names = _rgbd_gt(run, rec_path, T)
        if gt is not None:
            for t, c, d in zip(frames, *gt):
                t["classes"], t["is_dynamic"] = c, d
    meta = {
        "run": os.path.abspath(run.path),
        "recording": rec_path,
        "num_frames": T,
        "convention": "av2_flow_labels" if poses is not None else "frame",
        "axes": (
            "each sweep's own ego frame (x forward, y left, z up); flow in the Argoverse 2 label "
            "convention, ego motion included"
        )
        if poses is not None
        else (
            "each frame's camera (OpenCV: x right, y down, z forward)"
            if seq.pixels is not None
            else "the run's frames, as RUN/flow.npz"
        ),
        "units": "metres; flow over one frame interval (frame i -> i+1)",
        "fps": float(seq.fps) if seq.meta.get("fps") or len(seq) > 1 else None,
        "class_names": {str(k): v for k, v in names.items()} or None,
        "has_ground_truth": any("classes" in t for t in frames),
    }
    return frames, meta


def _confidence(run, flow: dict, i: int, n: int, T: int, min_confidence):
    """Frame i's confidence (n,) float32 from flow.npz (zeros on the last frame), or None when
    flow.npz has none (an error with ``min_confidence``)."""
    if not any(k.startswith("confidence_") for k in flow):
        if min_confidence is not None:
            raise ExportError(
                f"{run.file('flow.npz')}: has no confidence_%06d for --min-confidence; rewrite it "
                "with `taichi-flow flow RUN`"
            )
        return None
    if i == T - 1:
        return np.zeros(n, np.float32)
    key = f"confidence_{i:06d}"
    if key not in flow or np.shape(flow[key]) != (n,):
        raise ExportError(f"{run.file('flow.npz')}: {key} is missing or not ({n},)")
    return np.asarray(flow[key], np.float32)


def _lidar_gt(run, rec_path, frames):
    if not rec_path or not os.path.exists(os.path.join(rec_path, "flow_labels.feather")):
        return
    if int(run.sequence.meta.get("frame_offset", 0)) != 0 or "keep_index" not in frames[0]:
        return
    from capture.readers.argoverse import load_av2_labels

    lab = load_av2_labels(rec_path)
    k = frames[0]["keep_index"]
    if len(k) and k.max() >= len(lab["classes"]):
        raise ExportError(f"{os.path.join(rec_path, 'flow_labels.feather')}: fewer rows than the run's keep_index")
    frames[0]["classes"] = lab["classes"][k].astype(np.int32)
    frames[0]["is_dynamic"] = lab["dynamic"][k].astype(bool)


def columns(t: dict) -> dict:
    """A frame dict -> flat columns (name -> (N,) array) in the documented order."""
    c = {
        "x": t["points"][:, 0],
        "y": t["points"][:, 1],
        "z": t["points"][:, 2],
        "flow_tx_m": t["flow"][:, 0],
        "flow_ty_m": t["flow"][:, 1],
        "flow_tz_m": t["flow"][:, 2],
        "flow_is_valid": t["flow_is_valid"],
    }
    if "pixels" in t:
        c["row"], c["col"] = t["pixels"][:, 0], t["pixels"][:, 1]
    if "keep_index" in t:
        c["keep_index"] = t["keep_index"]
    for k in ("classes", "is_dynamic", "confidence"):
        if k in t:
            c[k] = t[k]
    return c


# ---- writers -------------------------------------------------------------------------------


def _write_feather(path, cols: dict):
    try:
        import pyarrow as pa
        import pyarrow.feather as pf
    except ImportError:  # pragma: no cover - pyarrow is in the [av2] extra
        raise ExportError("--format feather needs pyarrow (pip install 'taichi-flow[av2]')") from None
    table = pa.table({k: np.ascontiguousarray(v) for k, v in cols.items()})
    atomic_write(path, lambda tmp: pf.write_feather(table, tmp), ".feather")


def _csv_text(cols: dict) -> str:
    names = list(cols)
    arrs = []
    for k in names:
        v = np.asarray(cols[k])
        if v.dtype == bool:
            arrs.append(v.astype(np.int8).astype(str))
        elif v.dtype.kind == "f":
            arrs.append(np.char.mod("%.6g", v))
        else:
            arrs.append(v.astype(str))
    if not arrs or len(arrs[0]) == 0:
        return ",".join(names) + "\n"
    rows = np.stack(arrs, 1)
    return ",".join(names) + "\n" + "\n".join(",".join(r) for r in rows) + "\n"


def _long_form(frames) -> dict:
    cols = [columns(t) for t in frames]
    out = {
        "frame": np.concatenate([np.full(len(c["x"]), i, np.int32) for i, c in enumerate(cols)]),
        "point": np.concatenate([np.arange(len(c["x"]), dtype=np.int32) for c in cols]),
    }
    names = list(cols[0])
    for k in names:
        if all(k in c for c in cols):
            out[k] = np.concatenate([c[k] for c in cols])
        elif k in ("classes", "is_dynamic"):  # ground truth on some frames only (AV2: the first sweep)
            fill = -1 if k == "classes" else False
            out[k] = np.concatenate([c[k] if k in c else np.full(len(c["x"]), fill) for c in cols])
    return out


def speed_colors(speed, vmax=None) -> np.ndarray:
    """(N,) speed -> (N, 3) uint8: blue (still) to red (the frame's fastest, or ``vmax``)."""
    s = np.asarray(speed, np.float64)
    top = float(vmax) if vmax else (float(np.nanmax(s)) if len(s) and np.nanmax(s) > 0 else 1.0)
    u = np.clip(np.nan_to_num(s / top), 0, 1)
    return np.stack([255 * u, 64 * (1 - np.abs(2 * u - 1)), 255 * (1 - u)], 1).astype(np.uint8)


PLY_FIELDS = [
    ("x", "<f4"),
    ("y", "<f4"),
    ("z", "<f4"),
    ("flow_tx_m", "<f4"),
    ("flow_ty_m", "<f4"),
    ("flow_tz_m", "<f4"),
    ("speed_m", "<f4"),
    ("flow_is_valid", "u1"),
    ("red", "u1"),
    ("green", "u1"),
    ("blue", "u1"),
]
_PLY_TYPES = {"<f4": "float", "u1": "uchar", "<i4": "int"}


def write_flow_ply(path, points, flow, valid, comment: str = "", confidence=None) -> None:
    """A binary little-endian PLY: per point x, y, z, flow_t{x,y,z}_m, speed_m = |flow| (metres
    per frame), flow_is_valid, ``confidence`` when given, and a speed colour (red, green, blue)."""
    n = len(points)
    fields = PLY_FIELDS if confidence is None else PLY_FIELDS[:8] + [("confidence", "<f4")] + PLY_FIELDS[8:]
    a = np.zeros(n, dtype=fields)
    if confidence is not None:
        a["confidence"] = confidence
    for k, j in (("x", 0), ("y", 1), ("z", 2)):
        a[k] = points[:, j]
    for k, j in zip(FLOW_COLUMNS, range(3)):
        a[k] = flow[:, j]
    sp = np.linalg.norm(flow, axis=1)
    a["speed_m"] = sp
    a["flow_is_valid"] = valid
    col = speed_colors(np.where(valid, sp, 0))
    a["red"], a["green"], a["blue"] = col[:, 0], col[:, 1], col[:, 2]
    head = (
        ["ply", "format binary_little_endian 1.0"]
        + ([f"comment {comment}"] if comment else [])
        + [f"element vertex {n}"]
        + [f"property {_PLY_TYPES[t]} {k}" for k, t in fields]
        + ["end_header"]
    )

    def write(tmp):
        with open(tmp, "wb") as fh:
            fh.write(("\n".join(head) + "\n").encode("ascii"))
            fh.write(a.tobytes())

    atomic_write(path, write, ".ply")


def _tracks_long(tr: dict) -> dict:
    pts, vis, qf = tr["points"], tr["visible"], tr["query_frame"]
    T, Q, _ = pts.shape
    out = {
        "track": np.tile(np.arange(Q, dtype=np.int32), T),
        "frame": np.repeat(np.arange(T, dtype=np.int32), Q),
        "x": pts[..., 0].ravel(),
        "y": pts[..., 1].ravel(),
        "z": pts[..., 2].ravel(),
        "visible": vis.ravel().astype(bool),
        "query_frame": np.tile(qf.astype(np.int32), T),
    }
    if "label" in tr:
        out["label"] = np.tile(np.asarray(tr["label"], np.int32), T)
    for k, dt in (("confidence", np.float32), ("occluded", bool)):  # (T, Q), as tracks.npz has them
        if np.shape(tr.get(k)) == (T, Q):
            out[k] = np.asarray(tr[k]).astype(dt).ravel()
    return out


def write_export(out_dir: str, frames, meta: dict, fmt: str, tracks: dict | None = None) -> list:
    """Write one run's export into ``out_dir`` (an existing empty folder). Returns file names."""
    written = []
    if fmt == "tapvid3d":  # the tracks only, as TAPVid-3D's arrays (bench_formats.tapvid3d_arrays)
        atomic_savez(os.path.join(out_dir, "tapvid3d.npz"), tracks)
        meta = {**meta, "format": fmt, "files": ["tapvid3d.npz"], "columns": list(tracks)}
        atomic_write_text(os.path.join(out_dir, "meta.json"), json.dumps(meta, indent=1))
        return ["tapvid3d.npz"]
    if fmt == "npz":
        for i, t in enumerate(frames):
            name = f"frame_{i:06d}.npz"
            atomic_savez(os.path.join(out_dir, name), t)
            written.append(name)
    elif fmt == "feather":
        for i, t in enumerate(frames):
            name = f"frame_{i:06d}.feather"
            _write_feather(os.path.join(out_dir, name), columns(t))
            written.append(name)
    elif fmt == "csv":
        long = _long_form(frames)
        atomic_write_text(os.path.join(out_dir, "flow.csv"), _csv_text(long))
        written.append("flow.csv")
        if "classes" in long:
            names = meta.get("class_names") or {}
            for cid in np.unique(long["classes"]):
                if cid < 0:
                    continue
                sel = long["classes"] == cid
                nm = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in str(names.get(str(int(cid)), cid)))
                name = os.path.join("objects", f"{int(cid)}-{nm}.csv")
                atomic_write_text(os.path.join(out_dir, name), _csv_text({k: v[sel] for k, v in long.items()}))
                written.append(name)
    elif fmt == "ply":
        for i, t in enumerate(frames):
            name = f"flow_{i:06d}.ply"
            write_flow_ply(
                os.path.join(out_dir, name),
                t["points"],
                t["flow"],
                t["flow_is_valid"],
                comment=f"taichi-flow frame {i} of {meta['run']}",
                confidence=t.get("confidence"),
            )
            written.append(name)
    else:
        raise ExportError(f"unknown format {fmt!r}; choose from {', '.join(FORMATS)}")
    if tracks is not None:
        if fmt == "npz":
            atomic_savez(os.path.join(out_dir, "tracks.npz"), tracks)
            written.append("tracks.npz")
        elif fmt == "feather":
            _write_feather(os.path.join(out_dir, "tracks.feather"), _tracks_long(tracks))
            written.append("tracks.feather")
        elif fmt == "csv":
            atomic_write_text(os.path.join(out_dir, "tracks.csv"), _csv_text(_tracks_long(tracks)))
            written.append("tracks.csv")
        else:
            from taichi_flow.analysis.tracks import write_ply_frames

            write_ply_frames(out_dir, tracks["points"], tracks["visible"])
            written += [f"tracks_{i:06d}.ply" for i in range(len(tracks["points"]))]
    meta = {
        **meta,
        "format": fmt,
        "files": written,
        "columns": list(columns(frames[0])) if fmt != "npz" else list(frames[0]),
    }
    atomic_write_text(os.path.join(out_dir, "meta.json"), json.dumps(meta, indent=1))
    return written


# ---- runs ----------------------------------------------------------------------------------


def _load_npz(path, what):
    if not os.path.exists(path):
        raise ExportError(f"{path}: missing ({what})")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001
        raise ExportError(f"{path}: not a readable .npz ({e})") from None


def export_run(
    run_dir: str,
    out_dir: str,
    fmt: str = "npz",
    tracks: bool = True,
    overwrite: bool = False,
    recording: str | None = None,
    min_confidence: float | None = None,
) -> str:
    """Export one run folder into ``out_dir`` (must not exist, unless ``overwrite``: then an existing
    export there is replaced once the new one is complete); returns ``out_dir``. ``recording``:
    where the run's recording is when it has moved (``frame_tables``); ``min_confidence``: drop the
    flow labels below this confidence (``frame_tables``)."""
    if fmt not in FORMATS:
        raise ExportError(f"unknown format {fmt!r}; choose from {', '.join(FORMATS)}")
    from taichi_flow.runs.run import load_run

    if os.path.exists(out_dir) and not overwrite:
        raise ExportError(f"{out_dir}: exists; pass --overwrite to replace it, or choose another --out")
    if overwrite and os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise ExportError(f"{out_dir}: exists and is not a folder")
    run = load_run(run_dir)
    if fmt == "tapvid3d":
        frames, meta, tr = None, *_tapvid3d_export(run, recording, min_confidence)
    else:
        flow = _load_npz(run.file("flow.npz"), "write it with `taichi-flow flow RUN`")
        frames, meta = frame_tables(run, flow, recording, min_confidence)
        if min_confidence is not None:
            meta["min_confidence"] = float(min_confidence)
        tr = None
        if tracks and os.path.exists(run.file("tracks.npz")):
            tr = _load_npz(run.file("tracks.npz"), "tracks")
    parent = os.path.dirname(os.path.abspath(out_dir))
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=".tmp-export-", dir=parent)
    try:
        write_export(tmp, frames, meta, fmt, tr)
        default_mode(tmp, directory=True)
        old = None
        if os.path.isdir(out_dir):  # overwrite: the old export leaves only once the new one is whole
            old = tempfile.mkdtemp(prefix=".tmp-old-", dir=parent)
            os.replace(out_dir, os.path.join(old, "export"))
        os.replace(tmp, out_dir)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def _tapvid3d_export(run, recording=None, min_confidence=None):
    """(meta, TAPVid-3D arrays) of a run's RUN/tracks.npz (``bench_formats.tapvid3d_arrays``),
    with the video as ``images_jpeg_bytes`` (T,) when the run's recording is found with colour,
    and tracks.npz's ``confidence`` (T, Q) beside ``visibility`` when it has one. With
    ``min_confidence`` the track steps below it are dropped from the labels: ``visibility`` False
    there (the positions stay, as TAPVid-3D gives them for hidden points too)."""
    from taichi_flow.scoring.bench_formats import tapvid3d_arrays

    K = run.sequence.intrinsics
    if K is None:
        raise ExportError(
            f"{run.path}: --format tapvid3d needs the camera intrinsics of an RGB-D run, and this run keeps none"
        )
    tr = _load_npz(run.file("tracks.npz"), "write it with `taichi-flow track RUN`")
    for k in ("points", "visible", "query_frame"):
        if k not in tr:
            raise ExportError(f"{run.file('tracks.npz')}: has no {k}")
    meta = {
        "run": os.path.abspath(run.path),
        "num_frames": run.num_frames,
        "axes": "each frame's camera (OpenCV: x right, y down, z forward)",
        "units": "metres; queries_xyt in pixels (x = column, y = row) and frames",
        "fps": float(run.sequence.fps) if len(run.sequence) > 1 else None,
    }
    arrays = tapvid3d_arrays(tr, K)
    conf = _track_confidence(run, tr, min_confidence)
    if conf is not None:
        arrays["confidence"] = conf
        if min_confidence is not None:
            drop = arrays["visibility"] & ~(conf >= float(min_confidence))
            arrays["visibility"] = arrays["visibility"] & ~drop
            meta["min_confidence"] = float(min_confidence)
            meta["dropped_visible_steps"] = int(drop.sum())
    images = _jpeg_frames(run, recording)
    if images is not None:
        arrays["images_jpeg_bytes"] = images
    meta["images"] = images is not None
    return meta, arrays


def _track_confidence(run, tr: dict, min_confidence):
    """tracks.npz's ``confidence`` (T, Q) float32, or None when it has none (an error with
    ``min_confidence``)."""
    shape = np.shape(tr["visible"])
    if "confidence" not in tr:
        if min_confidence is not None:
            raise ExportError(
                f"{run.file('tracks.npz')}: has no confidence for --min-confidence; rewrite it "
                "with `taichi-flow track RUN`"
            )
        return None
    if np.shape(tr["confidence"]) != shape:
        raise ExportError(f"{run.file('tracks.npz')}: confidence is {np.shape(tr['confidence'])}, not {shape}")
    return np.asarray(tr["confidence"], np.float32)


def _jpeg_frames(run, recording=None):
    """(T,) object array of each fitted frame's colour image as JPEG bytes (TAPVid-3D's
    ``images_jpeg_bytes``), or None when the recording is not found or has no colour."""
    import capture
    import cv2

    path = run.find_recording(recording, option="--recording", required=False)
    if path is None:
        return None
    rec = capture.open(path, **(run.sequence.meta.get("open_options") or {}))
    out = np.empty(run.num_frames, object)
    for i, j in enumerate(run.sequence.recording_frames):
        color = rec[j].color
        if color is None:
            return None
        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(color[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 95])
        if not ok:
            raise ExportError(f"{path}: frame {j}'s colour image could not be encoded as JPEG")
        out[i] = buf.tobytes()
    return out


def export_runs(
    run_dirs,
    out: str,
    fmt: str = "npz",
    tracks: bool = True,
    overwrite: bool = False,
    recording: str | None = None,
    min_confidence: float | None = None,
):
    """Export each run into ``out/NAME`` (the run folder's name; runs of one call with the same
    name get -2, -3...). A NAME already in ``out`` is an error naming it, or with ``overwrite``
    is replaced. Yields (run_dir, out_dir) as each is written. Every run and every target is
    checked first."""
    from taichi_flow.store.names import unique_name

    for r in run_dirs:
        if not os.path.isdir(r):
            raise ExportError(f"{r}: no such run folder")
    taken, names = set(), []
    for r in run_dirs:
        name = unique_name(os.path.basename(os.path.normpath(r)) or "run", taken)
        taken.add(name)
        names.append(name)
    if not overwrite:
        for name in names:
            if os.path.exists(os.path.join(out, name)):
                raise ExportError(
                    f"{os.path.join(out, name)}: exists; pass --overwrite to replace it, or choose another --out"
                )
    for r, name in zip(run_dirs, names):
        yield (
            r,
            export_run(
                r,
                os.path.join(out, name),
                fmt,
                tracks,
                overwrite=overwrite,
                recording=recording,
                min_confidence=min_confidence,
            ),
        )
