"""Rerun logging: a recording (.rrd) that shows points, flow, tracks, images and the cost curve.

Layout of the recording (timeline ``frame`` = the Sequence's frame index, plus ``time`` in
seconds; the cost curves use the timelines ``epoch`` and ``step``):

- ``world``: view coordinates (OpenCV RDF for camera data, right-handed Z-up otherwise) and, when
  labels are given, the ``AnnotationContext`` that names and colours the class ids.
- ``world/points``: frame i's points coloured by their RGB (else by depth), in the common frame.
- ``world/labels``: the same points with ``class_ids`` (colours from the annotation context).
- ``world/flow``: forward flow arrows, at most ``max_arrows`` per frame, coloured by speed on one
  scale for the whole recording.
- ``world/tracks``: every track as one line strip of its last ``trail`` frames (one entity);
  a track's colour is fixed, grey while it is not visible.
- ``world/camera`` (transform = pose), ``world/camera/image`` (``Pinhole``), ``.../rgb``
  (colour image) and ``.../depth`` (``DepthImage``, meter = 1).
- ``plots/cost`` (epoch cost), ``plots/step_cost``: ``rr.Scalars``.

Positions in flow.npz and tracks.npz are in each frame's own coordinates; with
``sequence.poses`` (frame -> common) they are drawn in the common frame, so a static scene stays
still while the camera moves. A dedicated ``rr.RecordingStream`` writes to a temp file that is
renamed at the end: nothing global is touched and no half-written .rrd is left.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import uuid

import numpy as np

from capture.files import default_mode
from .tracks import track_colors

GREY = np.array([128, 128, 128], np.uint8)


# ---- colours --------------------------------------------------------------------------------
def colormap(values, vmin: float, vmax: float, name: str = "turbo") -> np.ndarray:
    """(N,) values -> (N, 3) uint8 RGB via OpenCV's colour maps (turbo or viridis)."""
    import cv2

    v = np.asarray(values, np.float64)
    span = max(vmax - vmin, 1e-12)
    idx = np.clip((v - vmin) / span * 255.0, 0, 255)
    idx = np.nan_to_num(idx, nan=0).astype(np.uint8).reshape(-1, 1)
    cm = cv2.COLORMAP_TURBO if name == "turbo" else cv2.COLORMAP_VIRIDIS
    return cv2.applyColorMap(idx, cm).reshape(-1, 3)[:, ::-1].copy()  # BGR -> RGB


def _pose(poses, i):
    return None if poses is None else poses[i]


def _to_world(p, pose):
    p = np.asarray(p, np.float64)
    return p if pose is None else p @ pose[:3, :3].T + pose[:3, 3]


def _vec_to_world(v, pose):
    v = np.asarray(v, np.float64)
    return v if pose is None else v @ pose[:3, :3].T


# ---- checks ---------------------------------------------------------------------------------
def _check_inputs(sequence, flow, tracks, labels):
    T = len(sequence)
    if flow is not None:
        for i in range(T - 1):
            k = f"flow_{i:06d}"
            if k in flow:
                n = len(flow.get(f"points_{i:06d}", sequence.points[i]))
                if np.shape(flow[k]) != (n, 3):
                    raise ValueError(f"flow[{k!r}] has shape {np.shape(flow[k])}, expected ({n}, 3)")
    if tracks is not None:
        pts = np.asarray(tracks["points"])
        if pts.ndim != 3 or pts.shape[0] != T or pts.shape[2] != 3:
            raise ValueError(f"tracks['points'] has shape {pts.shape}, expected ({T}, Q, 3)")
        if "visible" in tracks and np.shape(tracks["visible"]) != pts.shape[:2]:
            raise ValueError(f"tracks['visible'] has shape {np.shape(tracks['visible'])}, expected {pts.shape[:2]}")
    if labels is not None:
        if len(labels) != T:
            raise ValueError(f"labels has {len(labels)} frames, the sequence {T}")
        for i, (lab, p) in enumerate(zip(labels, sequence.points)):
            if np.shape(lab) != (len(p),):
                raise ValueError(f"labels[{i}] has shape {np.shape(lab)}, expected ({len(p)},)")


def _recording_index(recording, sequence):
    """Sequence frame i -> index into ``recording``. Uses the recording frames the front end kept
    (``meta["frame_indices"]``; empty frames may have been skipped), else the nearest time."""
    T = len(sequence)
    fi = sequence.meta.get("frame_indices")
    off = int(sequence.meta.get("frame_offset", 0))
    if fi is not None and len(fi) == T:
        return [int(v) for v in fi]
    if fi is not None and len(fi) >= off + T:  # a slice of a longer Sequence
        return [int(v) for v in fi[off:off + T]]
    times = getattr(recording, "times", None)
    if times is not None and len(times) == len(recording):
        times = np.asarray(times, np.float64)
        return [int(np.argmin(np.abs(times - t))) for t in sequence.times]
    return [min(i + off, len(recording) - 1) for i in range(T)]


# ---- the recording --------------------------------------------------------------------------
def blueprint(has_image: bool, has_plot: bool):
    """Opens on the 3-D view, with the camera image and the cost plot beside it when present."""
    import rerun.blueprint as rrb

    side = []
    if has_image:
        side.append(rrb.Spatial2DView(origin="world/camera/image", name="image"))
    if has_plot:
        side.append(rrb.TimeSeriesView(origin="plots", name="cost"))
    main = rrb.Spatial3DView(origin="world", name="3-D")
    layout = rrb.Horizontal(main, rrb.Vertical(*side), column_shares=[2, 1]) if side else main
    return rrb.Blueprint(layout, collapse_panels=True)


def write_recording(path_rrd, sequence, *, flow=None, tracks=None, history=None, recording=None,
                    labels=None, class_names=None, max_arrows: int = 2000, trail: int = 10,
                    app_id: str = "taichi-flow") -> str:
    """Write a Rerun recording of a Sequence and what was computed on it; returns the path.

    flow: a flow.npz dict (``points_%06d``, ``flow_%06d``); tracks: a tracks.npz dict
    (``points`` (T, Q, 3), ``visible`` (T, Q)); history: the fit's history.json dict
    (``epoch_cost`` list, ``step_cost`` list); recording: a capture Recording whose frames have
    ``.color`` (H, W, 3) uint8 / ``.depth`` (H, W) metres and ``.intrinsics.K``; labels:
    T x (N_i,) integer class ids of the points; class_names: optional {id: name}.
    """
    import rerun as rr

    T = len(sequence)
    _check_inputs(sequence, flow, tracks, labels)
    path_rrd = os.fspath(path_rrd)
    folder = os.path.dirname(os.path.abspath(path_rrd))
    os.makedirs(folder, exist_ok=True)
    poses = sequence.poses
    K = None
    if recording is not None and getattr(recording, "intrinsics", None) is not None:
        K = np.asarray(recording.intrinsics.K, np.float64)
    elif sequence.intrinsics is not None:
        K = sequence.intrinsics
    camera_data = K is not None
    history_lists = {k: v for k, v in (history or {}).items()
                     if isinstance(v, (list, tuple)) and len(v) and all(isinstance(x, (int, float)) for x in v)}
    has_plot = "epoch_cost" in history_lists or "step_cost" in history_lists

    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".rrd", dir=folder)
    os.close(fd)
    rec = rr.RecordingStream(app_id, recording_id=uuid.uuid4())
    try:
        rec.save(tmp, default_blueprint=blueprint(recording is not None, has_plot))
        rec.log("world", rr.ViewCoordinates.RDF if camera_data else rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        if labels is not None:
            rec.log("world", _annotation_context(labels, class_names), static=True)
        speed_max = _speed_scale(flow, T)
        rec_idx = _recording_index(recording, sequence) if recording is not None else None
        track_pts = track_vis = None
        if tracks is not None:
            track_pts = np.stack([_to_world(tracks["points"][i], _pose(poses, i)) for i in range(T)])
            track_vis = np.asarray(tracks.get("visible", np.ones(track_pts.shape[:2], bool)), bool)
            track_rgb = track_colors(track_pts.shape[1])
        all_z = np.concatenate([p[:, 2] for p in sequence.points]) if sequence.colors is None else None
        for i in range(T):
            rec.set_time("frame", sequence=i)
            rec.set_time("time", duration=float(sequence.times[i] - sequence.times[0]))
            pose = _pose(poses, i)
            pts_w = _to_world(sequence.points[i], pose)
            if sequence.colors is not None:
                col = sequence.colors[i]
            else:
                col = colormap(sequence.points[i][:, 2], *np.percentile(all_z, [1, 99]), name="viridis")
            rec.log("world/points", rr.Points3D(pts_w, colors=col, radii=-1.5))
            if labels is not None:
                rec.log("world/labels", rr.Points3D(pts_w, class_ids=np.asarray(labels[i], np.int32), radii=-1.5))
            if flow is not None and f"flow_{i:06d}" in flow:
                _log_flow(rec, flow, sequence, i, pose, speed_max, max_arrows)
            if track_pts is not None:
                _log_tracks(rec, track_pts, track_vis, track_rgb, i, trail)
            if camera_data:
                _log_camera(rec, K, pose, sequence, recording, None if rec_idx is None else rec_idx[i])
        if has_plot:
            _log_history(rec, history_lists)
        rec.flush()
        rec.disconnect()
        default_mode(tmp)
        os.replace(tmp, path_rrd)
    except BaseException:
        try:
            rec.disconnect()
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        raise
    return path_rrd


def _annotation_context(labels, class_names):
    import rerun as rr

    ids = np.unique(np.concatenate([np.asarray(lab, np.int64).ravel() for lab in labels]))
    names = {int(k): str(v) for k, v in (class_names or {}).items()}
    palette = track_colors(max(int(ids.max()) + 1, 1) if len(ids) else 1, seed=3)
    descr = []
    for c in ids.tolist():
        if c < 0:
            descr.append(rr.AnnotationInfo(id=c, label=names.get(c, "no return"), color=(40, 40, 40)))
        elif c == 0:
            descr.append(rr.AnnotationInfo(id=c, label=names.get(c, "background"), color=(150, 150, 150)))
        else:
            descr.append(rr.AnnotationInfo(id=c, label=names.get(c, f"object {c}"), color=tuple(int(v) for v in palette[c])))
    return rr.AnnotationContext(descr)


def _speed_scale(flow, T) -> float:
    """One speed (metres per frame) that maps to the top colour: the 99th percentile of all."""
    if flow is None:
        return 1.0
    s = [np.linalg.norm(np.asarray(flow[k], np.float64), axis=1) for i in range(T - 1)
         if (k := f"flow_{i:06d}") in flow and len(flow[k])]
    if not s:
        return 1.0
    return float(max(np.percentile(np.concatenate(s), 99), 1e-9))


def _log_flow(rec, flow, sequence, i, pose, speed_max, max_arrows):
    import rerun as rr

    f = np.asarray(flow[f"flow_{i:06d}"], np.float64)
    p = np.asarray(flow.get(f"points_{i:06d}", sequence.points[i]), np.float64)
    if len(f) > max_arrows:  # the same arrows every time this frame is drawn
        keep = np.sort(np.random.default_rng(i).choice(len(f), max_arrows, replace=False))
        f, p = f[keep], p[keep]
    speed = np.linalg.norm(f, axis=1)
    rec.log("world/flow", rr.Arrows3D(origins=_to_world(p, pose), vectors=_vec_to_world(f, pose),
                                      colors=colormap(speed, 0.0, speed_max), radii=-1.0))


def _log_tracks(rec, pts, vis, rgb, i, trail):
    import rerun as rr

    lo = max(0, i - int(trail))
    seg = pts[lo:i + 1]  # (L, Q, 3)
    ok = np.all(np.isfinite(seg), axis=(0, 2))
    strips = [seg[:, j] for j in np.nonzero(ok)[0]]
    cols = np.where(vis[i][ok][:, None], rgb[ok], GREY)
    rec.log("world/tracks", rr.LineStrips3D(strips, colors=cols, radii=-1.0))


def _log_camera(rec, K, pose, sequence, recording, j):
    import rerun as rr

    R = np.eye(3) if pose is None else pose[:3, :3]
    t = np.zeros(3) if pose is None else pose[:3, 3]
    rec.log("world/camera", rr.Transform3D(translation=t, mat3x3=R))
    frame = recording[j] if recording is not None and j is not None else None
    if frame is not None and getattr(frame, "depth", None) is not None:
        H, W = np.shape(frame.depth)
    elif sequence.image_size is not None:
        H, W = sequence.image_size
    else:
        H, W = int(round(2 * K[1, 2] + 1)), int(round(2 * K[0, 2] + 1))
    rec.log("world/camera/image", rr.Pinhole(image_from_camera=K, resolution=[W, H],
                                             camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.1))
    if frame is None:
        return
    if getattr(frame, "color", None) is not None:
        rec.log("world/camera/image/rgb", rr.Image(np.asarray(frame.color)))
    if getattr(frame, "depth", None) is not None:
        rec.log("world/camera/image/depth", rr.DepthImage(np.asarray(frame.depth, np.float32), meter=1.0))


def _log_history(rec, lists):
    import rerun as rr

    if "epoch_cost" in lists:
        v = np.asarray(lists["epoch_cost"], np.float64)
        rec.send_columns("plots/cost", indexes=[rr.TimeColumn("epoch", sequence=np.arange(len(v)))],
                         columns=rr.Scalars.columns(scalars=v))
    if "step_cost" in lists:
        v = np.asarray(lists["step_cost"], np.float64)
        rec.send_columns("plots/step_cost", indexes=[rr.TimeColumn("step", sequence=np.arange(len(v)))],
                         columns=rr.Scalars.columns(scalars=v))


# ---- command line and viewer ----------------------------------------------------------------
def add_rerun_args(parser):
    """Rerun's own options (--headless, --connect, --serve, --save, ...) on an argparse parser."""
    import rerun as rr

    rr.script_add_args(parser)
    return parser


def viewer_command():
    """The Rerun viewer executable as an argv prefix, or None when none is installed."""
    exe = shutil.which("rerun")
    if exe:
        return [exe]
    try:
        import rerun_cli  # the viewer binary ships inside rerun-sdk
    except ImportError:
        return None
    cand = os.path.join(os.path.dirname(rerun_cli.__file__), "rerun")
    return [cand] if os.path.exists(cand) else None


def open_viewer(path_rrd):
    """Spawn the Rerun viewer on a .rrd file; returns the Popen. Raises RuntimeError with what to
    do instead when there is no display or no viewer."""
    path_rrd = os.fspath(path_rrd)
    if not os.path.isfile(path_rrd):
        raise FileNotFoundError(f"{path_rrd}: no such recording")
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise RuntimeError(f"no display here to open {path_rrd}: copy it to a machine with one and run "
                           f"`rerun {os.path.basename(path_rrd)}`, or serve it to a browser with "
                           f"`rerun --web-viewer {path_rrd}`")
    cmd = viewer_command()
    if cmd is None:
        raise RuntimeError(f"the Rerun viewer is not installed: `pip install rerun-sdk`, then `rerun {path_rrd}`")
    return subprocess.Popen([*cmd, path_rrd], stdin=subprocess.DEVNULL, start_new_session=True)
