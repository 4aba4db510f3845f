"""The steps a run goes through after the fit, shared by the CLI commands and the demo:
flow.npz, tracks.npz, metrics.json and recording.rrd in a run folder."""

from __future__ import annotations

import json
import os

import numpy as np

from capture.files import atomic_write_text

from taichi_flow.errors import BadInput
from taichi_flow.store.folder import naming


def open_input(
    path: str,
    *,
    preset: str = "tabletop",
    max_points=None,
    voxel_size=None,
    seed=0,
    depth_range=None,
    remove_plane=False,
    workspace=None,
    remove_outliers=False,
    open_options=None,
    fit_cap=None,
    plane_distance=None,
    intrinsics=None,
    depth_scale=None,
    recording=None,
):
    """A recording folder/file (any layout capture.open reads) or a Sequence .npz ->
    (Sequence, Recording or None).

    recording: ``path`` already opened (``capture.open(path, **capture_options(...))``, or a
    Recording given to the API): read from, not opened again.

    fit_cap: the fit's cap on points per frame (``FitConfig.points_cap``), applied while the
    frames are read: the same seeded subset the fit takes (``capture.preprocess.cap_indices``,
    keyed by seed and frame), so a long recording's Sequence never holds the uncapped points
    (300 frames at 640x480: 20 M points, 0.5 GB, of which the fit keeps 1.8 M).

    workspace: ((xmin, ymin, zmin), (xmax, ymax, zmax)) camera metres or None; open_options: the
    ``capture.open`` options of ROS bags (depth_topic, ..., start, end, every), kept in the
    Sequence's meta["open_options"] so that later commands reopen the same frames.

    intrinsics, depth_scale: ``capture.open``'s (a file path, ``"fx,fy,cx,cy"`` or a (3, 3) K;
    depth units per metre), kept in meta["open_options"] too (a path made absolute).
    """
    import capture
    from capture.sequence import Sequence, SequenceError

    open_options = capture_options(open_options, intrinsics, depth_scale)
    if recording is None and os.path.isfile(path) and path.endswith(".npz"):
        try:
            seq = Sequence.load(path)
        except Exception as e:  # noqa: BLE001 - capture reads no single .npz file: this error is the one to give
            seq, seq_error = None, e
        if seq is not None:
            if open_options:
                raise BadInput(
                    f"{path}: {', '.join(sorted(open_options))} apply to recordings (the topic options "
                    f"to ROS bags), not to a sequence .npz"
                )
            return seq, None
        import zipfile

        if not zipfile.is_zipfile(path):  # a cut-short .npz has no zip directory at its end
            raise SequenceError(
                f"{path}: a sequence .npz that is truncated or corrupt (not a complete zip "
                f"archive; {os.path.getsize(path)} bytes)"
            )
        raise seq_error  # a sequence file that does not read, named as one (capture reads no single .npz)
    rec = recording if recording is not None else capture.open(path, **open_options)
    from taichi_flow.runs.run import recording_identity

    identity = recording_identity(rec)  # kept in sequence.npz and config.json: later commands check it
    kw = {}
    if getattr(rec, "kind", None) == "av2":
        if max_points is not None:
            kw["max_points"] = max_points
        seq = rec.to_sequence(**kw)
        seq.meta["recording"] = identity
        return seq, rec
    if voxel_size is not None:
        kw["voxel_size"] = voxel_size if voxel_size > 0 else None
    if depth_range is not None:
        kw["depth_range"] = depth_range
    if remove_plane:
        kw["remove_plane"] = True
        if plane_distance is not None:  # metres (--preset auto: presets.auto_preprocess)
            kw["plane_distance"] = plane_distance
    if workspace is not None:
        kw["workspace"] = workspace
    if remove_outliers:
        kw["remove_outliers"] = True
    if fit_cap is not None:
        kw["max_points"] = int(fit_cap)
    seq = rec.to_sequence(seed=seed, **kw)
    seq.meta["recording"] = identity
    reopen = {
        **(getattr(rec, "open_options", None) or {}),
        **{k: open_options[k] for k in ("intrinsics", "depth_scale") if k in open_options},
    }
    if reopen:
        seq.meta["open_options"] = reopen
    return seq, rec


def capture_options(open_options=None, intrinsics=None, depth_scale=None) -> dict:
    """``capture.open``'s options: the ROS bag ones given (None = not given) and ``intrinsics``
    (a file path, made absolute, ``"fx,fy,cx,cy"`` or a (3, 3) K, as a list) and ``depth_scale``,
    JSON-able, so that later commands reopen the recording the same way."""
    opts = {k: v for k, v in (open_options or {}).items() if v is not None}
    if intrinsics is not None:
        if isinstance(intrinsics, (str, os.PathLike)) and os.path.exists(intrinsics):
            intrinsics = os.path.abspath(intrinsics)
        elif not isinstance(intrinsics, str):
            intrinsics = np.asarray(intrinsics, dtype=np.float64).tolist()
        opts["intrinsics"] = intrinsics
    if depth_scale is not None:
        opts["depth_scale"] = float(depth_scale)
    return opts


def write_flow_file(run, recording=None, full_res: bool = False) -> str:
    """RUN/flow.npz, computed and written frame by frame (``query.write_flow_stream``): memory
    holds one frame's flow (and, with ``full_res``, one (H, W, 3) flow image), whatever the length."""
    from taichi_flow.analysis.query import flow_image, iter_sequence_flow, write_flow_stream

    seq = run.sequence
    items = iter_sequence_flow(run.field, run.units, seq, poses=run.poses if run.poses is not None else False)
    if full_res and recording is not None and getattr(recording, "intrinsics", None) is not None:
        fr = seq.recording_frames
        K = seq.intrinsics if seq.intrinsics is not None else recording.intrinsics.K
        drange = tuple(seq.meta.get("preprocessing", {}).get("depth_range", (0.0, np.inf)))

        def with_images(it):
            for k, v in it:
                yield k, v
                if k.startswith("flow_") and not k.startswith("flow_back_"):  # frame i's forward flow
                    i = int(k[len("flow_") :])
                    depth = recording[fr[i]].depth
                    img = flow_image(
                        run.field, run.units, run.num_frames, i, depth, K, poses=run.poses, depth_range=drange
                    )
                    yield f"flow_image_{i:06d}", img
                    yield f"confidence_image_{i:06d}", _confidence_image(run, recording, i, depth, K, img, drange)

        items = with_images(items)
    items = _with_confidence(run, recording, items)
    path = run.file("flow.npz")
    with naming(path):
        write_flow_stream(path, _finite(items, path))  # a failure leaves the old flow.npz as it was
    return path


def _confidence_image(run, recording, i, depth, K, img, drange):
    """flow.npz's ``confidence_image_%06d`` (H, W): the confidence at every valid pixel."""
    from taichi_flow.analysis.confidence import confidence_image, settings

    nxt = recording[run.sequence.recording_frames[i + 1]].depth
    poses = run.poses if run.poses is not None else False
    cfg = settings(run.config, run.units)
    kw = dict(flow_image=img, next_depth=nxt, poses=poses, depth_range=drange, **cfg)
    return confidence_image(run.field, run.units, run.sequence, i, depth, K, **kw)


def _with_confidence(run, recording, items):
    """flow.npz's items with ``confidence_%06d`` after each forward flow (analysis/confidence.py;
    the free-space test against the recording's next depth image where there is one)."""
    from taichi_flow.analysis.confidence import settings, with_confidence

    seq, depths = run.sequence, None
    if recording is not None and seq.intrinsics is not None and seq.pixels is not None:
        fr = seq.recording_frames
        depths = lambda i: recording[fr[i]].depth  # noqa: E731
    poses = run.poses if run.poses is not None else False
    cfg = settings(run.config, run.units)
    return with_confidence(items, run.field, run.units, seq, poses=poses, depths=depths, **cfg)


def _finite(items, path):
    """The (key, array) items of flow.npz, refusing NaN or infinite points and flow (a field
    that predicts them is broken; flow_image_i is NaN by design where a pixel has no depth)."""
    for k, v in items:
        if (
            not k.startswith(("flow_image_", "confidence_image_", "pixels_"))
            and np.asarray(v).dtype.kind == "f"
            and not np.all(np.isfinite(v))
        ):
            raise BadInput(
                f"{path}: {k} would hold NaN or infinite values; not written (the field is broken: refit the run)"
            )
        yield k, v


def _recording_gt(recording):
    """The recording's GroundTruth when it has a gt/ folder, else None."""
    from capture.groundtruth import has_gt, load_gt

    path = getattr(recording, "path", None) if recording is not None else None
    return load_gt(path) if path and os.path.isdir(path) and has_gt(path) else None


def default_track_queries(run, recording=None, max_tracks: int = 400, seed: int = 0):
    """Query points for the run's tracks: the ground-truth query points when the recording has
    gt/tracks.npz (so tracks can be scored), else a seeded sample of frame 0's fitted points."""
    gt = _recording_gt(recording)
    if gt is not None and gt.tracks is not None:
        G = gt.tracks
        fr = run.sequence.recording_frames
        seq_of = {j: i for i, j in enumerate(fr)}
        qf = np.array([seq_of.get(int(q), -1) for q in np.asarray(G["query_frame"])], np.int64)
        keep = np.nonzero(qf >= 0)[0]
        return G["points"][np.asarray(fr)[qf[keep]], keep].astype(np.float64), qf[keep], G["label"][keep]
    p0 = run.sequence.points[0]
    rng = np.random.default_rng(seed)
    sel = np.sort(rng.choice(len(p0), size=min(max_tracks, len(p0)), replace=False))
    return p0[sel].astype(np.float64), np.zeros(len(sel), np.int64), None


def write_tracks_file(
    run,
    points,
    query_frame,
    *,
    label=None,
    recording=None,
    substeps: int = 1,
    out: str | None = None,
    ply_dir: str | None = None,
) -> str:
    from taichi_flow.analysis.tracks import track, visibility, save_tracks, write_ply_frames

    T = run.num_frames
    pts = track(run.field, run.units, T, points, query_frame, substeps=substeps, poses=run.poses)
    occ = None
    if recording is not None and getattr(recording, "intrinsics", None) is not None:
        from taichi_flow.analysis.confidence import track_occlusion

        fr = run.sequence.recording_frames
        vis = visibility(pts, lambda i: recording[fr[i]].depth, recording.intrinsics.K)
        occ = track_occlusion(pts, lambda i: recording[fr[i]].depth, recording.intrinsics.K)
    else:
        vis = np.ones(pts.shape[:2], bool)
    conf = _track_confidence(run, pts, query_frame)
    path = out or run.file("tracks.npz")
    with naming(path):
        save_tracks(path, pts, vis, np.asarray(query_frame), label=label, confidence=conf, occluded=occ)
    if ply_dir:
        with naming(ply_dir):
            write_ply_frames(ply_dir, pts, vis)
    return path


def _track_confidence(run, pts, query_frame):
    """tracks.npz's ``confidence`` (T, Q): each step's confidence multiplied along the track."""
    from taichi_flow.analysis.confidence import settings, track_confidence

    poses = run.poses if run.poses is not None else False
    cfg = settings(run.config, run.units)
    return track_confidence(run.field, run.units, run.sequence, pts, np.asarray(query_frame), poses=poses, **cfg)


def write_metrics_file(run, gt_path: str, static_scene: bool = False, recording=None) -> dict:
    """RUN/metrics.json against ``gt_path``; ``recording``: the run's recording, opened already
    (scored from, not opened again, when it is ``gt_path``)."""
    from taichi_flow.scoring.evaluate import evaluate_run
    from taichi_flow.scoring.metrics import write_metrics

    m = evaluate_run(run, gt_path, static_scene=static_scene, recording=recording)
    with naming(run.file("metrics.json")):
        write_metrics(run.file("metrics.json"), m)
    return m


def write_rrd(run, recording=None, path: str | None = None, metrics: dict | None = None, **options) -> str:
    """RUN/recording.rrd (``viz.write_recording``; ``options``: its dense, lossless, min_speed, ...),
    with the object names of gt/objects.json and the scores of ``metrics`` (default: RUN/metrics.json)."""
    from taichi_flow.viz.recording import write_recording

    if metrics is None and os.path.exists(run.file("metrics.json")):
        with open(run.file("metrics.json")) as f:
            metrics = json.load(f)
    flow = None
    if os.path.exists(run.file("flow.npz")):
        from taichi_flow.store.folder import RunFolderError

        try:
            with np.load(run.file("flow.npz")) as z:  # the recording shows points and their flow, not flow images
                flow = {k: z[k] for k in z.files if not k.startswith("flow_image_")}
        except Exception as e:  # noqa: BLE001 - a cut-short or foreign file: one line, before any writing
            raise RunFolderError(f"{run.file('flow.npz')}: not a readable .npz ({e})") from None
    tracks = run.folder.read_npz("tracks.npz")  # None when absent; a cut-short file is a RunFolderError
    labels = None
    gt = _recording_gt(recording)
    if gt is not None and run.sequence.pixels is not None:
        fr = run.sequence.recording_frames
        labels = [
            gt.sample(fr[i], run.sequence.pixels[i])[1].astype(np.int32)
            for i in range(run.num_frames)
            if fr[i] < len(gt)
        ]
        if len(labels) != run.num_frames:
            labels = None
    path = path or run.file("recording.rrd")
    with naming(path):
        return write_recording(
            path,
            run.sequence,
            flow=flow,
            tracks=tracks,
            history=run.history,
            recording=recording,
            labels=labels,
            metrics=metrics,
            class_names=gt.object_names() if gt is not None else None,
            **options,
        )


def write_results(
    run, recording=None, *, full_res: bool = False, rrd: bool = True, gt_path: str | None = None, say=print, phases=None
):
    """Everything after the fit: flow.npz, tracks.npz, metrics.json (when ``gt_path`` is given),
    cost.png and recording.rrd; ``say`` gets the run's summary (``summary.format_summary``).
    ``phases``: the command's ``progress.Phases``: each output is announced as it starts, its
    seconds are added to history.json's ``phases`` (written again) and the summary ends with
    where the command's time went; the summary then leaves out its own "fit:" line (the fit
    printed its timing line already). Returns (paths written, metrics or None)."""
    from taichi_flow.analysis import summary
    from taichi_flow.fitting.progress import Phases

    ph = phases if phases is not None else Phases(enabled=False)
    with ph.phase("flow", "writing flow.npz"):
        written = [write_flow_file(run, recording, full_res=full_res)]
    with ph.phase("tracks", "writing tracks.npz"):
        pts, qf, lab = default_track_queries(run, recording)
        written.append(write_tracks_file(run, pts, qf, label=lab, recording=recording))
    metrics = None
    if gt_path:
        with ph.phase("metrics", "scoring against the ground truth: metrics.json"):
            metrics = write_metrics_file(run, gt_path, recording=recording)
        written.append(run.file("metrics.json"))
    with ph.phase("cost_png"), naming(run.file("cost.png")):
        cost = summary.write_cost_png(run.file("cost.png"), run.history)
    if cost:
        written.append(cost)
    if rrd:
        with ph.phase("rrd", "writing recording.rrd (the viewer's recording)"):
            written.append(write_rrd(run, recording, metrics=metrics))
    ph.quiet()
    if phases is not None and isinstance(run.history, dict):
        run.history["phases"] = {**(run.history.get("phases") or {}), **phases.as_dict()}
        from taichi_flow.store.folder import RunFolder

        RunFolder(run.path).write_history(run.history)
    if say is not None:
        with np.load(written[0]) as flow, np.load(written[1]) as tracks:  # lazy: a member is read when used
            say(
                summary.format_summary(
                    summary.run_summary(
                        run.history, flow, tracks, num_frames=run.num_frames, fps=run.sequence.fps, metrics=metrics
                    ),
                    fit_line=phases is None,
                )
            )
    return written, metrics


def save_json(path: str, obj) -> None:
    with naming(path):
        atomic_write_text(path, json.dumps(obj, indent=1, default=float))
