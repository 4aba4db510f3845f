"""Rerun logging: a recording (.rrd) that shows a run's points, flow, tracks, images and scores.

Layout (timeline ``frame`` = the Sequence's frame index, plus ``time`` in seconds; the training
costs alone use the timelines ``epoch`` and ``step``):

- ``world``: view coordinates (OpenCV RDF for camera data, right-handed Z-up otherwise) and, when
  labels are given, the ``AnnotationContext`` that names and colours the class ids (static).
- ``world/points``: frame i's fitted points in their RGB colours (else by depth, viridis), in
  the common frame. ``world/dense`` (option ``dense=k``): every k-th valid depth pixel in its
  colour, so that objects look like surfaces.
- ``world/removed``: with the table plane removed by the front end (``remove_plane``), that
  plane's points recomputed from the recording's depth (the same seeded RANSAC), in their
  colours dimmed, so that the objects stand on something; display only.
- ``world/flow``: forward flow arrows of the points that move at least ``min_speed`` m/frame,
  at most ``max_arrows`` per frame, drawn ``arrow_gain`` times longer than the motion (a 1-2-5
  factor that makes the fast ones 5 % of the scene: visible at the default camera; the about
  panel states it), on a single-hue cyan ramp by speed (dim = ``min_speed``, white = the
  recording's 99th percentile). With flow.npz's ``confidence_%06d`` the arrows below
  ``confidence.CONFIDENT`` go to ``world/flow_unsure`` instead, in orange, as bright as they are
  sure (their eye icon in the blueprint panel is the toggle).
- ``world/tracks``: every track visible at the frame as one line strip of its last ``trail``
  frames; coloured by its object when the tracks have labels, else by a muted palette.
- ``world/labels``: the points with ``class_ids`` (hover shows the object's name).
- ``world/camera`` (transform = pose; static when the camera does not move),
  ``world/camera/image`` (static ``Pinhole``), ``.../rgb`` (JPEG-compressed colour, or raw with
  ``lossless``) and ``.../depth`` (``DepthImage``, uint16 millimetres, meter = 1000; float32
  metres with ``lossless``; turbo over the recording's 1-99 % depth), ``.../depth_scale`` (the
  depth colour bar with ticks in metres, right of the depth image).
- ``plots/frame/*``: per-frame scalars on ``frame``: EPE (mm, with ground truth), moving points
  (%), mean speed of the moving points (mm/frame), visible tracks (%); one plot each.
- ``training/cost`` (static ``BarChart`` of the cost per epoch, else per step),
  ``training/epoch_cost`` and ``training/step_cost`` (``rr.Scalars`` on ``epoch`` / ``step``).
- ``about``: a static Markdown description of all this and the run's summary.

The default blueprint: a 3-D view of points, removed surfaces, flow, tracks and the camera with
its image (the depth back-projection and the labels hidden, one click on their eye icon in the
blueprint panel brings them back), seen from behind and above the first camera
(``default_eye``), a 3-D "objects" tab with the labels and tracks; beside it the colour and
depth images as tabs, and below them a grid of the per-frame plots (one each, its own y scale,
no legend over the curves) with the cost chart as a second tab; the description is a tab of
the main area (readable whole at 1280x720); the time panel on ``frame`` at the recording's fps.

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

from taichi_flow.analysis.summary import MIN_SPEED, format_summary, run_summary
from taichi_flow.errors import BadInput

GREY = np.array([90, 90, 90], np.uint8)
FLOW_SLOW = np.array([0, 105, 125], np.float64)  # RGB at min_speed
FLOW_UNSURE = np.array([255, 140, 30], np.float64)  # RGB of an unsure arrow (confidence 0.5), dimmer to 0
FLOW_FAST = np.array([210, 255, 255], np.float64)  # RGB at the top speed
# Object colours (Okabe-Ito without its blues, which the flow ramp uses), id 1, 2, ...
OBJECT_PALETTE = np.array(
    [
        [230, 159, 0],
        [213, 94, 0],
        [204, 121, 167],
        [240, 228, 66],
        [0, 158, 115],
        [170, 120, 230],
        [255, 120, 120],
        [160, 200, 60],
    ],
    np.uint8,
)
# per-frame series: (name, colour); each is drawn in a plot of its own (its own y scale), the
# view's title saying what and in which unit (no legend over the curve)
SERIES = {
    "epe_mm": ("EPE (mm)", (255, 80, 80)),
    "mean_speed_mm": ("speed (mm/frame)", (255, 200, 40)),
    "moving_pct": ("moving (%)", (80, 220, 255)),
    "visible_tracks_pct": ("visible tracks (%)", (170, 230, 120)),
}
COST_COLOR = (255, 170, 40)
REMOVED_DIM = 0.45  # removed surfaces (the table plane) are drawn in their colours times this
DEPTH_COLORMAP = "turbo"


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


def speed_colors(speed, lo: float, hi: float) -> np.ndarray:
    """(N,) speeds -> (N, 3) uint8 RGB on one hue (cyan): dim teal at ``lo``, near-white at ``hi``."""
    t = np.clip((np.asarray(speed, np.float64) - lo) / max(hi - lo, 1e-12), 0, 1)[:, None]
    return np.rint((1 - t) * FLOW_SLOW + t * FLOW_FAST).astype(np.uint8)


def muted_colors(Q: int) -> np.ndarray:
    """(Q, 3) uint8: a fixed, desaturated colour per track with hues away from the flow's cyan
    (golden-ratio hues over red..green and violet..pink, saturation 0.45, value 0.85)."""
    u = (np.arange(Q) * 0.61803398875) % 1.0
    hue = np.where(u < 0.6, u * (150 / 0.6), 250 + (u - 0.6) * (110 / 0.4)) / 360.0  # skip 150-250 deg
    h6 = hue * 6
    k = np.stack([(5 + h6) % 6, (3 + h6) % 6, (1 + h6) % 6], 1)
    rgb = 0.85 * (1 - 0.45 * np.clip(np.minimum(k, 4 - k), 0, 1))
    return (rgb * 255).astype(np.uint8)


def object_color(c: int) -> tuple:
    """RGB of class id c: -1 (no return) dark, 0 (background) grey, objects from OBJECT_PALETTE."""
    if c < 0:
        return (40, 40, 40)
    if c == 0:
        return (150, 150, 150)
    return tuple(int(v) for v in OBJECT_PALETTE[(c - 1) % len(OBJECT_PALETTE)])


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
        if "label" in tracks and np.shape(tracks["label"]) != pts.shape[1:2]:
            raise ValueError(f"tracks['label'] has shape {np.shape(tracks['label'])}, expected {pts.shape[1:2]}")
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
        return [int(v) for v in fi[off : off + T]]
    times = getattr(recording, "times", None)
    if times is not None and len(times) == len(recording):
        times = np.asarray(times, np.float64)
        return [int(np.argmin(np.abs(times - t))) for t in sequence.times]
    return [min(i + off, len(recording) - 1) for i in range(T)]


# ---- the blueprint --------------------------------------------------------------------------
def blueprint(
    *, has_image: bool, has_depth: bool, has_labels: bool, has_cost: bool, fps: float, series=tuple(SERIES), eye=None
):
    """The default layout (see the module docstring). Depth back-projection and labels are in
    the 3-D view's contents but hidden (``EntityBehavior(visible=False)``): one click brings
    them back. series: the per-frame series logged (one plot each); eye: (position, look_target,
    eye_up) of the 3-D views' default camera, or None for Rerun's."""
    import rerun.blueprint as rrb

    hidden = {}
    if has_depth:
        hidden["world/camera/image/depth"] = rrb.EntityBehavior(visible=False)
        hidden["world/camera/image/depth_scale"] = rrb.EntityBehavior(visible=False)
    if has_labels:
        hidden["world/labels"] = rrb.EntityBehavior(visible=False)
    eye_kw = {}
    if eye is not None:
        eye_kw["eye_controls"] = rrb.EyeControls3D(
            kind=rrb.Eye3DKind.Orbital, position=eye[0], look_target=eye[1], eye_up=eye[2]
        )
    scene = rrb.Spatial3DView(origin="world", name="scene", contents=["+ /world/**"], overrides=hidden, **eye_kw)
    # the description as a tab of the main area: all of it readable at 1280x720
    about = rrb.TextDocumentView(origin="about", name="about")
    main = [scene]
    if has_labels:
        objects = rrb.Spatial3DView(
            origin="world",
            name="objects",
            **eye_kw,
            overrides={
                "world/points": rrb.EntityBehavior(visible=False),
                "world/dense": rrb.EntityBehavior(visible=False),
                "world/flow": rrb.EntityBehavior(visible=False),
                "world/flow_unsure": rrb.EntityBehavior(visible=False),
                "world/removed": rrb.EntityBehavior(visible=False),
                **(
                    {
                        "world/camera/image/depth": rrb.EntityBehavior(visible=False),
                        "world/camera/image/depth_scale": rrb.EntityBehavior(visible=False),
                    }
                    if has_depth
                    else {}
                ),
            },
        )
        main.append(objects)
    main = rrb.Tabs(*main, about, active_tab=0)
    side = []
    images = []
    if has_image:
        images.append(rrb.Spatial2DView(origin="world/camera/image", contents=["+ $origin/rgb"], name="colour"))
    if has_depth:
        images.append(
            rrb.Spatial2DView(
                origin="world/camera/image", contents=["+ $origin/depth", "+ $origin/depth_scale"], name="depth"
            )
        )
    if images:
        side.append(rrb.Tabs(*images, active_tab=0))
    # one plot per series, each with its own y scale; the title names it and its unit
    per_frame = [
        rrb.TimeSeriesView(origin=f"plots/frame/{k}", name=SERIES[k][0], plot_legend=rrb.PlotLegend(visible=False))
        for k in SERIES
        if k in series
    ]
    plots = [rrb.Grid(*per_frame, grid_columns=2, name="per frame")] if per_frame else []
    if has_cost:
        plots.append(
            rrb.BarChartView(origin="training/cost", name="training cost", plot_legend=rrb.PlotLegend(visible=False))
        )
    if plots:
        side.append(rrb.Tabs(*plots, active_tab=0))
    layout = rrb.Horizontal(main, rrb.Vertical(*side, row_shares=[1] * len(side)), column_shares=[3, 2])
    return rrb.Blueprint(
        layout,
        rrb.TimePanel(timeline="frame", fps=float(fps), state="collapsed", play_state="paused"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


# ---- the recording --------------------------------------------------------------------------
def write_recording(
    path_rrd,
    sequence,
    *,
    flow=None,
    tracks=None,
    history=None,
    recording=None,
    labels=None,
    class_names=None,
    metrics=None,
    max_arrows: int = 2000,
    trail: int = 10,
    min_speed: float = MIN_SPEED,
    dense: int = 0,
    lossless: bool = False,
    jpeg_quality: int = 85,
    app_id: str = "taichi-flow",
) -> str:
    """Write a Rerun recording of a Sequence and what was computed on it; returns the path.

    flow: a flow.npz dict (``points_%06d``, ``flow_%06d`` m/frame); tracks: a tracks.npz dict
    (``points`` (T, Q, 3) m, ``visible`` (T, Q), optional ``label`` (Q,)); history: the fit's
    history.json dict; recording: a capture Recording whose frames have ``.color`` (H, W, 3)
    uint8 / ``.depth`` (H, W) metres and ``.intrinsics.K``; labels: T x (N_i,) integer class ids
    of the points; class_names: optional {id: name} (gt/objects.json's ``names``); metrics:
    metrics.json's dict (per-frame EPE and the scores in the description). min_speed: m/frame
    below which a point gets no arrow. dense: log every ``dense``-th depth pixel (in rows and
    columns) as ``world/dense`` (0 = off). lossless: raw RGB8 and float32 depth instead of
    JPEG (quality ``jpeg_quality``) and uint16 millimetres.
    """
    import rerun as rr

    T = len(sequence)
    _check_inputs(sequence, flow, tracks, labels)
    if dense < 0:
        raise BadInput(f"dense must be >= 0 (a pixel stride), got {dense}")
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
    history_lists = {
        k: v
        for k, v in (history or {}).items()
        if isinstance(v, (list, tuple)) and len(v) and all(isinstance(x, (int, float)) for x in v)
    }
    cost = _cost_curve(history_lists)
    fps = float(sequence.fps)
    rec_idx = _recording_index(recording, sequence) if recording is not None else None
    first = recording[rec_idx[0]] if rec_idx else None
    has_image = getattr(first, "color", None) is not None
    has_depth = getattr(first, "depth", None) is not None
    summary = run_summary(history, flow, tracks, num_frames=T, fps=fps, min_speed=min_speed, metrics=metrics)
    names = {int(k): str(v) for k, v in (class_names or {}).items()}
    pre = sequence.meta.get("preprocessing") or {}
    drange = tuple(pre.get("depth_range") or (0.0, np.inf))
    show_removed = bool(pre.get("remove_plane")) and has_depth and camera_data
    series = [
        k
        for k in SERIES
        if not (
            (k == "epe_mm" and not _per_frame_epe(metrics))
            or (k == "visible_tracks_pct" and tracks is None)
            or (k in ("moving_pct", "mean_speed_mm") and flow is None)
        )
    ]
    speed_max = _speed_scale(flow, T, min_speed)
    gain = arrow_gain(sequence, speed_max) if flow is not None else 1.0
    eye = default_eye(sequence, poses) if camera_data else None
    depth_lim = _depth_limits(recording, rec_idx, drange) if has_depth else None

    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".rrd", dir=folder)
    os.close(fd)
    rec = rr.RecordingStream(app_id, recording_id=uuid.uuid4())
    try:
        rec.save(
            tmp,
            default_blueprint=blueprint(
                has_image=has_image,
                has_depth=has_depth,
                has_labels=labels is not None,
                has_cost=cost is not None,
                fps=fps,
                series=series,
                eye=eye,
            ),
        )
        rec.log("world", rr.ViewCoordinates.RDF if camera_data else rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        if labels is not None:
            rec.log("world", _annotation_context(labels, tracks, names), static=True)
        track_pts = track_vis = track_conf = None
        if tracks is not None:
            track_pts = np.stack([_to_world(tracks["points"][i], _pose(poses, i)) for i in range(T)])
            track_vis = np.asarray(tracks.get("visible", np.ones(track_pts.shape[:2], bool)), bool)
            if np.shape(tracks.get("confidence")) == track_vis.shape:
                track_conf = np.asarray(tracks["confidence"], np.float64)
            if "label" in tracks:
                track_rgb = np.array([object_color(int(c)) for c in np.asarray(tracks["label"])], np.uint8).reshape(
                    -1, 3
                )
            else:
                track_rgb = muted_colors(track_pts.shape[1])
        all_z = np.concatenate([p[:, 2] for p in sequence.points]) if sequence.colors is None else None
        _log_series_styles(rec, bool(_per_frame_epe(metrics)), tracks is not None)
        if camera_data:
            _log_camera_static(rec, K, poses, sequence, first)
        if depth_lim is not None:
            _log_depth_scale(rec, depth_lim, _image_size(K, sequence, first) if camera_data else np.shape(first.depth))
        per_frame_epe = _per_frame_epe(metrics)
        for i in range(T):
            rec.set_time("frame", sequence=i)
            rec.set_time("time", duration=float(sequence.times[i] - sequence.times[0]))
            pose = _pose(poses, i)
            pts_w = _to_world(sequence.points[i], pose)
            if sequence.colors is not None:
                col = sequence.colors[i]
            else:
                col = colormap(sequence.points[i][:, 2], *np.percentile(all_z, [1, 99]), name="viridis")
            rec.log("world/points", rr.Points3D(pts_w, colors=col, radii=-2.0))
            if labels is not None:
                rec.log("world/labels", rr.Points3D(pts_w, class_ids=np.asarray(labels[i], np.int32), radii=-2.5))
            if flow is not None and f"flow_{i:06d}" in flow:
                _log_flow(rec, flow, sequence, i, pose, min_speed, speed_max, max_arrows, gain)
            if track_pts is not None:
                _log_tracks(rec, track_pts, track_vis, track_rgb, i, trail, track_conf)
                rec.log("plots/frame/visible_tracks_pct", rr.Scalars(100.0 * track_vis[i].mean()))
            if str(i) in per_frame_epe:
                rec.log("plots/frame/epe_mm", rr.Scalars(1000.0 * per_frame_epe[str(i)]))
            frame = recording[rec_idx[i]] if rec_idx is not None else None
            if camera_data and poses is not None and not _static_poses(poses):
                rec.log("world/camera", _transform(pose))
            if frame is not None:
                _log_images(rec, frame, lossless, jpeg_quality, depth_lim)
                if show_removed and getattr(frame, "depth", None) is not None:
                    _log_removed(rec, frame, K, pose, pre, drange)
                if dense and getattr(frame, "depth", None) is not None and camera_data:
                    _log_dense(rec, frame, K, pose, dense, drange)
        if flow is not None:
            _log_flow_series(rec, flow, T, min_speed)
        if cost is not None:
            rec.log("training/cost", rr.BarChart(cost[1], color=COST_COLOR), static=True)
        _log_history(rec, history_lists)
        rec.log(
            "about",
            rr.TextDocument(
                describe(
                    summary,
                    sequence=sequence,
                    labels=labels is not None,
                    names=names,
                    tracks=tracks,
                    flow=flow is not None,
                    speed_max=speed_max,
                    camera=camera_data,
                    dense=dense,
                    lossless=lossless,
                    trail=trail,
                    max_arrows=max_arrows,
                    gain=gain,
                    removed=show_removed,
                    depth_lim=depth_lim,
                    cost=None if cost is None else cost[0],
                ),
                media_type=rr.MediaType.MARKDOWN,
            ),
            static=True,
        )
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


def _per_frame_epe(metrics) -> dict:
    """metrics.json -> {"i": EPE in metres of the flow frame i -> i+1} (empty without)."""
    pf = ((metrics or {}).get("flow") or {}).get("per_frame") or {}
    return {str(k): float(v) for k, v in pf.items() if isinstance(v, (int, float)) and np.isfinite(v)}


def _static_poses(poses) -> bool:
    return poses is None or bool(np.allclose(poses, poses[0], atol=1e-9))


def _transform(pose):
    import rerun as rr

    R = np.eye(3) if pose is None else pose[:3, :3]
    t = np.zeros(3) if pose is None else pose[:3, 3]
    return rr.Transform3D(translation=t, mat3x3=R)


def _annotation_context(labels, tracks, names):
    import rerun as rr

    ids = [np.asarray(lab, np.int64).ravel() for lab in labels]
    if tracks is not None and "label" in tracks:
        ids.append(np.asarray(tracks["label"], np.int64).ravel())
    ids = np.unique(np.concatenate(ids + [np.array(sorted(names), np.int64)]))
    descr = []
    for c in ids.tolist():
        default = "no return" if c < 0 else "background" if c == 0 else f"object {c}"
        descr.append(rr.AnnotationInfo(id=c, label=names.get(c, default), color=object_color(c)))
    return rr.AnnotationContext(descr)


def _speed_scale(flow, T, min_speed) -> float:
    """The speed (m/frame) drawn in the top colour: the 99th percentile of the moving points'."""
    if flow is None:
        return 1.0
    from taichi_flow.analysis.summary import flow_speeds

    s = [v[v >= min_speed] for v in flow_speeds(flow, T)]
    s = np.concatenate(s) if s else np.zeros(0)
    if not len(s):
        return 2.0 * min_speed
    return float(max(np.percentile(s, 99), 1.5 * min_speed))


def arrow_gain(sequence, speed_max: float) -> float:
    """How many times longer than the flow the arrows are drawn, so that the fast ones read as
    arrows at the default camera: a 1-2-5 number (at least 1) that makes ``speed_max`` 5 % of the
    scene's extent (its 5-95 % span, frame 0)."""
    p = np.asarray(sequence.points[0], np.float64)
    if len(p) < 2 or not speed_max > 0:
        return 1.0
    extent = float(np.max(np.percentile(p, 95, axis=0) - np.percentile(p, 5, axis=0)))
    want = 0.05 * extent / speed_max
    for g in (1, 2, 5, 10, 20, 50):
        if g >= want:
            return float(g)
    return 50.0


def default_eye(sequence, poses):
    """(position, look_target, eye_up) of the 3-D views' default camera: behind and above the
    recording's first camera, looking at the median of frame 0's points, so that the scene is
    seen as the camera saw it, with depth. Camera data only (OpenCV axes: y down)."""
    p = np.asarray(sequence.points[0], np.float64)
    if not len(p):
        return None
    pose = np.eye(4) if poses is None else np.asarray(poses[0], np.float64)
    R, c = pose[:3, :3], pose[:3, 3]
    target = _to_world(np.median(p, axis=0)[None], None if poses is None else pose)[0]
    d = float(np.linalg.norm(target - c))
    fwd, down = R[:, 2], R[:, 1]
    pos = c - 0.45 * d * fwd - 0.45 * d * down
    return [float(v) for v in pos], [float(v) for v in target], [float(v) for v in -down]


def _log_flow(rec, flow, sequence, i, pose, min_speed, speed_max, max_arrows, gain=1.0):
    import rerun as rr

    f = np.asarray(flow[f"flow_{i:06d}"], np.float64)
    p = np.asarray(flow.get(f"points_{i:06d}", sequence.points[i]), np.float64)
    moving = np.linalg.norm(f, axis=1) >= min_speed
    c = flow.get(f"confidence_{i:06d}")
    c = None if c is None or len(c) != len(moving) else np.asarray(c, np.float64)[moving]
    f, p = f[moving], p[moving]
    if len(f) > max_arrows:  # the same arrows every time this frame is drawn
        keep = np.sort(np.random.default_rng(i).choice(len(f), max_arrows, replace=False))
        f, p = f[keep], p[keep]
        c = None if c is None else c[keep]
    speed = np.linalg.norm(f, axis=1)
    colors = speed_colors(speed, min_speed, speed_max)
    sure = np.ones(len(f), bool)
    if c is not None:
        from taichi_flow.analysis.confidence import CONFIDENT

        sure = c >= CONFIDENT
        dim = np.clip(0.25 + 1.5 * c[~sure], 0.25, 1.0)[:, None]  # 0.25 at confidence 0, 1 at 0.5
        rec.log(
            "world/flow_unsure",
            rr.Arrows3D(
                origins=_to_world(p[~sure], pose),
                vectors=_vec_to_world(f[~sure] * gain, pose),
                colors=np.rint(dim * FLOW_UNSURE).astype(np.uint8),
                radii=-2.5,
            ),
        )
    rec.log(
        "world/flow",
        rr.Arrows3D(
            origins=_to_world(p[sure], pose),
            vectors=_vec_to_world(f[sure] * gain, pose),
            colors=colors[sure],
            radii=-2.5,
        ),
    )


def _log_flow_series(rec, flow, T, min_speed):
    import rerun as rr

    for i in range(T - 1):
        k = f"flow_{i:06d}"
        if k not in flow or not len(flow[k]):
            continue
        s = np.linalg.norm(np.asarray(flow[k], np.float64), axis=1)
        m = s >= min_speed
        rec.set_time("frame", sequence=i)
        rec.log("plots/frame/moving_pct", rr.Scalars(100.0 * m.mean()))
        rec.log("plots/frame/mean_speed_mm", rr.Scalars(1000.0 * s[m].mean() if m.any() else 0.0))


def _log_series_styles(rec, has_epe, has_tracks):
    import rerun as rr

    for key, (name, color) in SERIES.items():
        if (key == "epe_mm" and not has_epe) or (key == "visible_tracks_pct" and not has_tracks):
            continue
        rec.log(f"plots/frame/{key}", rr.SeriesLines(colors=[color], names=[name], widths=[2.0]), static=True)


def _log_tracks(rec, pts, vis, rgb, i, trail, conf=None):
    import rerun as rr

    lo = max(0, i - int(trail))
    seg = pts[lo : i + 1]  # (L, Q, 3)
    ok = np.all(np.isfinite(seg), axis=(0, 2)) & vis[i]  # a track hidden at frame i is not drawn
    strips = [seg[:, j] for j in np.nonzero(ok)[0]]
    col = rgb[ok].reshape(-1, 3)
    if conf is not None:  # dimmed as the track's confidence at frame i falls (0.3 of its colour at 0)
        col = np.rint(col * (0.3 + 0.7 * np.clip(conf[i, ok], 0, 1))[:, None]).astype(np.uint8)
    rec.log("world/tracks", rr.LineStrips3D(strips, colors=col, radii=-1.5))


def _image_size(K, sequence, frame):
    if frame is not None and getattr(frame, "depth", None) is not None:
        return np.shape(frame.depth)
    if frame is not None and getattr(frame, "color", None) is not None:
        return np.shape(frame.color)[:2]
    if sequence.image_size is not None:
        return sequence.image_size
    return int(round(2 * K[1, 2] + 1)), int(round(2 * K[0, 2] + 1))


def _log_camera_static(rec, K, poses, sequence, first):
    import rerun as rr

    H, W = _image_size(K, sequence, first)
    rec.log(
        "world/camera/image",
        rr.Pinhole(image_from_camera=K, resolution=[W, H], camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.1),
        static=True,
    )
    if _static_poses(poses):
        rec.log("world/camera", _transform(None if poses is None else poses[0]), static=True)


def _depth_limits(recording, rec_idx, drange):
    """(near, far) metres of the depth colour scale: the 1-99 % of the valid depth of the first,
    middle and last frames, inside the fit's depth range."""
    vals = []
    for j in sorted({rec_idx[0], rec_idx[len(rec_idx) // 2], rec_idx[-1]}):
        d = np.asarray(recording[j].depth, np.float64)
        ok = np.isfinite(d) & (d > 0) & (d >= drange[0]) & (d <= drange[1])
        if ok.any():
            vals.append(d[ok][:: max(1, int(ok.sum()) // 20000)])
    if not vals:
        return None
    lo, hi = np.percentile(np.concatenate(vals), [1, 99])
    return float(lo), float(max(hi, lo + 1e-3))


def depth_scale_image(lim, height: int) -> np.ndarray:
    """(H, 90, 3) uint8: the depth colour bar (near at the top), with its ticks in metres."""
    import cv2

    H, bar = max(int(height), 60), 22
    img = np.full((H, 90, 3), 24, np.uint8)
    ramp = colormap(np.linspace(lim[0], lim[1], H), lim[0], lim[1], DEPTH_COLORMAP)
    img[:, 4 : 4 + bar] = ramp[:, None, :]
    scale = max(H / 480.0, 0.35)
    for v in np.linspace(lim[0], lim[1], 5):
        y = int(round((v - lim[0]) / (lim[1] - lim[0]) * (H - 1)))
        cv2.line(img, (4 + bar, y), (4 + bar + 5, y), (255, 255, 255), 1)
        cv2.putText(
            img,
            f"{v:.2f} m",
            (4 + bar + 8, min(max(y + int(5 * scale), int(12 * scale)), H - 3)),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4 * scale,
            (255, 255, 255),
            1,
            cv2.LINE_AA,
        )
    return img


def _log_depth_scale(rec, lim, hw):
    """The depth colour bar, static, to the right of the depth image (pixel space of the camera)."""
    import rerun as rr

    H, W = int(hw[0]), int(hw[1])
    rec.log("world/camera/image/depth_scale", rr.Transform3D(translation=[W + 0.02 * W, 0, 0]), static=True)
    rec.log("world/camera/image/depth_scale", rr.Image(depth_scale_image(lim, H)), static=True)


def _log_removed(rec, frame, K, pose, pre, drange, max_points: int = 8000):
    """``world/removed``: the surface the front end removed (the table plane), recomputed from the
    recording's depth with the same RANSAC, seed and distance (capture.preprocess), dimmed."""
    import rerun as rr
    from capture.geometry import backproject_depth, valid_depth_mask
    from capture.preprocess import plane_inlier_mask

    depth = np.asarray(frame.depth, np.float32)
    mask = valid_depth_mask(depth, depth_range=drange)
    n = int(mask.sum())
    if n < 3:
        return
    stride = int(np.ceil(np.sqrt(max(n / (4 * max_points), 1.0))))
    sub = np.zeros_like(mask)
    sub[::stride, ::stride] = True
    pts, px = backproject_depth(depth, K, mask & sub)
    if len(pts) < 3:
        return
    keep = plane_inlier_mask(pts, float(pre.get("plane_distance") or 0.01), int(pre.get("seed") or 0))
    pts, px = pts[keep], px[keep]
    if len(pts) > max_points:
        sel = np.sort(np.random.default_rng(0).choice(len(pts), max_points, replace=False))
        pts, px = pts[sel], px[sel]
    if getattr(frame, "color", None) is not None:
        col = (np.asarray(frame.color)[px[:, 0], px[:, 1]].astype(np.float64) * REMOVED_DIM).astype(np.uint8)
    else:
        col = np.tile((GREY * REMOVED_DIM).astype(np.uint8), (len(pts), 1))
    rec.log("world/removed", rr.Points3D(_to_world(pts, pose), colors=col, radii=-1.5))


def _cost_curve(lists):
    """("per epoch" | "per step", (n,) costs) for the training-cost bar chart, or None."""
    for key, what in (("epoch_cost", "per epoch"), ("step_cost", "per optimiser step")):
        v = np.asarray(lists.get(key, []), np.float64)
        v = v[np.isfinite(v)]
        if len(v):
            return what, v
    return None


def _log_images(rec, frame, lossless, jpeg_quality, depth_lim=None):
    import rerun as rr

    if getattr(frame, "color", None) is not None:
        img = rr.Image(np.ascontiguousarray(frame.color, np.uint8))
        rec.log("world/camera/image/rgb", img if lossless else img.compress(jpeg_quality=jpeg_quality))
    if getattr(frame, "depth", None) is not None:
        d = np.asarray(frame.depth, np.float32)
        kw = {"colormap": DEPTH_COLORMAP}
        if lossless:
            if depth_lim is not None:
                kw["depth_range"] = list(depth_lim)
            rec.log("world/camera/image/depth", rr.DepthImage(d, meter=1.0, **kw))
        else:
            if depth_lim is not None:
                kw["depth_range"] = [1000.0 * depth_lim[0], 1000.0 * depth_lim[1]]
            with np.errstate(invalid="ignore"):
                mm = np.where(np.isfinite(d) & (d > 0) & (d < 65.535), np.rint(d * 1000.0), 0)
            rec.log("world/camera/image/depth", rr.DepthImage(mm.astype(np.uint16), meter=1000.0, **kw))


def _log_dense(rec, frame, K, pose, stride, drange):
    import rerun as rr
    from capture.geometry import backproject_depth, valid_depth_mask

    depth = np.asarray(frame.depth, np.float32)
    mask = np.zeros(depth.shape, bool)
    mask[::stride, ::stride] = True
    mask &= valid_depth_mask(depth, depth_range=drange)
    pts, px = backproject_depth(depth, K, mask)
    col = np.asarray(frame.color)[px[:, 0], px[:, 1]] if getattr(frame, "color", None) is not None else None
    rec.log("world/dense", rr.Points3D(_to_world(pts, pose), colors=col, radii=-1.5))


def _log_history(rec, lists):
    import rerun as rr

    if "epoch_cost" in lists:
        v = np.asarray(lists["epoch_cost"], np.float64)
        rec.send_columns(
            "training/epoch_cost",
            indexes=[rr.TimeColumn("epoch", sequence=np.arange(len(v)))],
            columns=rr.Scalars.columns(scalars=v),
        )
    if "step_cost" in lists:
        v = np.asarray(lists["step_cost"], np.float64)
        rec.send_columns(
            "training/step_cost",
            indexes=[rr.TimeColumn("step", sequence=np.arange(len(v)))],
            columns=rr.Scalars.columns(scalars=v),
        )


def _hex(rgb) -> str:
    return "#" + "".join(f"{int(v):02x}" for v in rgb)


def describe(
    summary: dict,
    *,
    sequence,
    labels: bool,
    names: dict,
    tracks,
    flow: bool,
    speed_max: float,
    camera: bool,
    dense: int,
    lossless: bool,
    trail: int,
    max_arrows: int,
    gain: float = 1.0,
    removed: bool = False,
    depth_lim=None,
    cost: str | None = None,
) -> str:
    """The Markdown of the ``about`` panel: the colour keys first (what is on screen), then the
    run's summary, in short lines that fit half a 1280x720 window."""
    fps = float(sequence.fps)
    ms = summary["min_speed_m_per_frame"]
    title = os.path.basename(os.path.normpath(sequence.source)) if sequence.source else "taichi-flow run"
    out = [f"**{title}**: {len(sequence)} frames at {fps:g} fps (time panel: `frame`).", "", "#### On screen"]
    out.append(
        "- **points**: the fitted points in their colours"
        + ("." if sequence.colors is not None else " (no colours: viridis by depth).")
    )
    if removed:
        out.append(
            f"- **removed** (dimmed, ×{REMOVED_DIM:g} brightness): the table plane the fit removed, "
            "from the recording's depth; not fitted, no flow."
        )
    if dense:
        out.append(f"- **dense**: every {dense}th depth pixel (display only).")
    if flow:
        g = f", drawn **{gain:g}× longer** than the motion" if gain != 1 else ""
        out.append(
            f"- **flow**: arrows for points moving ≥ {ms * 1000:g} mm/frame{g}; colour = speed, "
            f"{_hex(FLOW_SLOW)} teal {ms * 1000:g} → {_hex(FLOW_FAST)} white ≥ {speed_max * 1000:.1f} mm/frame."
        )
        if summary.get("confident_fraction") is not None:
            out.append(
                f"- **flow_unsure**: the arrows of confidence < {summary.get('confident_threshold', 0.5):g} "
                f"({100 * (1 - summary['confident_fraction']):.0f} % of the vectors), {_hex(FLOW_UNSURE)} orange, "
                "dimmer the less sure; its eye icon hides them."
            )
    if tracks is not None:
        how = "object colour" if "label" in tracks else "one colour per track"
        dim = "; dimmer as its confidence falls" if "confidence" in tracks else ""
        out.append(f"- **tracks**: last {trail} frames, {how}{dim}; hidden tracks are not drawn.")
    if labels:
        out.append(
            "- **labels** (tab *objects*): "
            + ", ".join(f"{names.get(c, c)} {_hex(object_color(c))}" for c in sorted(names) if c >= 0)
            + "."
        )
    if camera:
        d = (
            ""
            if depth_lim is None
            else f" ({DEPTH_COLORMAP}: {depth_lim[0]:.2f} m → {depth_lim[1]:.2f} m, bar at its right)"
        )
        out.append(
            f"- **camera**: colour image; tab *depth*{d}"
            + (", raw colour, float32 m." if lossless else ", JPEG colour, depth in mm.")
        )
        out.append("- Hidden entities (depth in 3-D, labels): blueprint panel → eye icon.")
    out.append(
        "- **per frame**: one plot each, on its own scale: EPE (mm, with ground truth), speed = mean speed "
        "of the moving points (mm/frame), moving = their share (%), visible tracks (%)."
    )
    if cost:
        out.append(f"- **training cost**: the cost {cost} (bar chart; `training/*` on the `step`/`epoch` timelines).")
    out += ["", "#### Run"]
    text = format_summary(summary)
    out += [f"- {line}" for line in text.splitlines()] if text else ["- (no fit history)"]
    return "\n".join(out) + "\n"


# ---- command line and viewer ----------------------------------------------------------------
def rerun_missing() -> str | None:
    """Why no .rrd can be written or viewed here (rerun-sdk not importable), or None."""
    import importlib.util

    try:
        found = importlib.util.find_spec("rerun") is not None
    except (ImportError, ValueError):  # a broken install, or one blocked in sys.modules
        found = False
    return None if found else "rerun-sdk is not installed (pip install rerun-sdk)"


def add_rerun_args(parser):
    """Rerun's own options (--headless, --connect, --serve, --save, ...) on an argparse parser;
    none without rerun-sdk (``rerun_missing``: the commands that need it say so when run)."""
    if rerun_missing():
        return parser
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
        raise RuntimeError(
            f"no display here to open {path_rrd}: copy it to a machine with one and run "
            f"`rerun {os.path.basename(path_rrd)}`, or serve it to a browser with "
            f"`rerun --web-viewer {path_rrd}`"
        )
    cmd = viewer_command()
    if cmd is None:
        raise RuntimeError(f"the Rerun viewer is not installed: `pip install rerun-sdk`, then `rerun {path_rrd}`")
    return subprocess.Popen([*cmd, path_rrd], stdin=subprocess.DEVNULL, start_new_session=True)
