"""Scoring a run against ground truth: the synthetic recordings' ``gt/`` layout (flow at every
pixel with ground truth, tracks) and Argoverse 2 labels."""

from __future__ import annotations

import os

import numpy as np

from taichi_flow.errors import BadInput
from taichi_flow.scoring import metrics as M
from taichi_flow.analysis.query import flow_image
from taichi_flow.analysis.tracks import track


def evaluate_rgbd(run, recording_path: str, *, with_tracks: bool = True, substeps: int = 1, recording=None) -> dict:
    """Flow metrics at every pixel with ground truth (the field is queried at full resolution,
    not only at the fitted points), and track metrics when ``gt/tracks.npz`` exists.

    Sequence frames are paired with recording frames by ``Sequence.recording_frames``; per-frame
    scores are keyed by the recording frame j of the pair j -> j+1. A fitted pair whose recording
    frames are not consecutive (an empty frame between was skipped) is not scored and is listed
    in ``flow["unscored_frames"]``. ``recording``: the run's recording, opened already (the fit's
    own): read from when it is ``recording_path``, not opened again."""
    import capture
    from capture.geometry import valid_depth_mask
    from capture.groundtruth import load_gt

    info = getattr(run, "recording_info", None)
    same = info is not None and os.path.abspath(recording_path) == info["path"]
    if same and recording is not None and os.path.abspath(str(getattr(recording, "path", ""))) == info["path"]:
        rec = recording
    else:
        rec = capture.open(recording_path, **((run.sequence.meta.get("open_options") or {}) if same else {}))
    gt = load_gt(recording_path)
    T = run.num_frames
    fr = run.sequence.recording_frames  # sequence frame i -> recording frame fr[i]
    if len(rec) <= fr[-1]:
        raise BadInput(
            f"{recording_path}: has {len(rec)} frames, the run was fitted on recording frames {fr[0]}..{fr[-1]}"
        )
    check_frame_spacing(run, recording_path, gt.fps or rec.fps)
    K = run.sequence.intrinsics if run.sequence.intrinsics is not None else rec.intrinsics.K
    drange = tuple(run.sequence.meta.get("preprocessing", {}).get("depth_range", (0.0, np.inf)))
    # one frame's images at a time, reduced into the scorer: memory does not grow with the frames
    scorer = M.FlowScorer(fps=gt.fps or rec.fps, objects=gt.objects)
    gaps, scored = [], 0
    for i in range(T - 1):
        j = fr[i]
        if fr[i + 1] != j + 1:
            # the fitted pair i -> i+1 spans recording frames j -> fr[i+1] (frames between were
            # skipped as empty); gt/ holds one-step flow j -> j+1, which this pair does not predict
            gaps.append(j)
            continue
        depth = rec[j].depth
        img = flow_image(run.field, run.units, T, i, depth, K, poses=run.poses, depth_range=drange)
        queried = valid_depth_mask(np.asarray(depth, np.float32), depth_range=drange)
        bad = int(np.count_nonzero(~np.isfinite(img[queried]).all(-1)))
        if bad:  # a prediction is never dropped: NaN flow would otherwise score as no error at all
            raise BadInput(
                f"{run.file('field.npz')}: the field predicts NaN or infinite flow at {bad} of "
                f"{int(queried.sum())} pixels of recording frame {j}; nothing scored (refit the run)"
            )
        g = gt.flow(j)
        ok = queried & np.isfinite(g).all(-1)
        scorer.add(img[ok], g[ok], gt.label(j)[ok], j)
        scored += 1
        del img, g, ok, depth
    if not scored:
        raise BadInput(
            f"{recording_path}: no pair of consecutive recording frames was fitted (the run's "
            f"frames are {fr}); nothing to score"
        )
    out = {"flow": scorer.result()}
    out["flow"]["recording_frames"] = fr
    if gaps:
        out["flow"]["unscored_frames"] = gaps
    if with_tracks and gt.tracks is not None:
        G = gt.tracks
        gp = G["points"][fr]
        vis = G["visible"][fr]
        seq_of = {j: i for i, j in enumerate(fr)}
        qf = np.array([seq_of.get(int(q), -1) for q in np.asarray(G["query_frame"])], np.int64)
        keep = qf >= 0
        start = gp[qf[keep], np.nonzero(keep)[0]]
        pred = track(run.field, run.units, T, start, qf[keep], substeps=substeps, poses=run.poses)
        if not np.all(np.isfinite(pred)):
            raise BadInput(
                f"{run.file('field.npz')}: the field's tracks reach NaN or infinite positions; "
                "nothing scored (refit the run)"
            )
        out["tracks"] = M.score_tracks(pred, gp[:, keep], vis[:, keep], qf[keep])
        out["tracks"]["substeps"] = substeps
    return out


def check_frame_spacing(run, recording_path: str, fps: float) -> None:
    """Refuse (BadInput, a ValueError) a run whose consecutive fitted frames are not one ground-truth frame
    interval apart (a recording subsampled with --every, retimed, or another recording): gt/ holds
    the flow over one interval, frame j -> j+1, which such a pair does not predict."""
    seq = run.sequence
    fr = seq.recording_frames
    if not fps or len(seq) < 2:
        return
    for i in range(len(seq) - 1):
        steps = fr[i + 1] - fr[i]
        dt = float(seq.times[i + 1] - seq.times[i])
        if abs(dt * fps - steps) > 0.25:
            raise BadInput(
                f"{recording_path}: the run's frames {i} -> {i + 1} are {dt:.4g} s apart, {dt * fps:.3g} of the "
                f"ground truth's frame intervals ({1 / fps:.4g} s at {fps:g} fps) where its recording frames "
                f"{fr[i]} -> {fr[i + 1]} are {steps}: the run was fitted to a subsampled or retimed recording "
                "(--every, --start, another fps) and gt/ holds one-interval flow; nothing scored"
            )


def evaluate_av2(run, log_dir: str) -> dict:
    """The official protocol on an Argoverse 2 pair (frame 0 -> 1 of the run)."""
    from capture.readers.argoverse import load_av2_labels

    if not os.path.isdir(os.path.join(log_dir, "sensors", "lidar")):
        logs = [d for d in os.listdir(log_dir) if os.path.isdir(os.path.join(log_dir, d, "sensors", "lidar"))]
        log_dir = os.path.join(log_dir, logs[0])
    from taichi_flow.scoring.av2 import score_av2, ego_flow_to_label_convention

    labels = load_av2_labels(log_dir)
    seq = run.sequence
    keep = seq.point_data["keep_index"][0]
    raw0 = np.asarray(labels["points0"]) if "points0" in labels else None
    out = score_av2(ego_flow_to_label_convention(run, keep, labels), labels, raw0)
    out["protocol"] = (
        "Argoverse 2 scene flow: av2-api eval.py (official) and the 2024 challenge's "
        "bucketed normalised EPE (BSFE v2.0.25 meta-classes and speed buckets)"
    )
    return out


def evaluate_run(run, gt_path: str | None = None, *, static_scene: bool = False, recording=None, **kw) -> dict:
    """Metrics of a run against ground truth: a recording's gt/ folder, Argoverse 2 labels, or,
    with ``static_scene``, the camera motion implied by the recording's poses. ``recording``: the
    run's recording, opened already (``evaluate_rgbd``)."""
    path = gt_path or run.recording_path
    if path is None:
        raise BadInput("no ground truth: pass --gt RECORDING (the run's source recording is not found)")
    if static_scene:
        import capture
        from taichi_flow.scoring.camera_motion import score_camera_motion

        rec = capture.open(path)
        if rec.poses is None:
            raise BadInput(f"{path}: --static-scene needs camera poses (a trajectory.log), and there are none")
        return score_camera_motion(run, rec.poses)
    if (
        os.path.isdir(os.path.join(path, "sensors", "lidar"))
        or os.path.isdir(path)
        and any(os.path.isdir(os.path.join(path, d, "sensors", "lidar")) for d in os.listdir(path))
    ):
        return evaluate_av2(run, path)
    if not os.path.isdir(os.path.join(path, "gt")):
        raise BadInput(f"{path}: no gt/ folder with ground truth")
    return evaluate_rgbd(run, path, recording=recording, **kw)
