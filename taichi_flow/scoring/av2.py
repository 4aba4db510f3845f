"""Scoring scene flow on an Argoverse 2 pair: the official protocol and the 2024 challenge metrics.

Conventions (av2 scene-flow labels): flow of a first-sweep point p (ego0 frame, metres) is
``p + flow`` = the point's position at t1 **in the t1 ego frame**, ego motion included.

- Official protocol (av2-api ``eval.py``): points with |x| <= 50 m and |y| <= 50 m (ego0), not
  ground, valid; EPE; AccS = EPE < 0.05 m or relative < 5 %; AccR = EPE < 0.10 m or relative
  < 10 % (relative = EPE / |gt|, on the label flow); EPE split by foreground / background and the
  labels' ``dynamic`` flag.
- Challenge metrics (docs/objective.md §6, BSFE): on EGO-MOTION-COMPENSATED flow (ego1_SE3_ego0·p - p
  subtracted from prediction and GT), over points not ground, valid, inside the GLOBAL crop
  (±48 m, ±2.5 m in ego1) and L∞ xy < 35 m in ego1: threeway EPE (0.05 m/frame) over
  BACKGROUND / FOREGROUND meta-classes and the dynamic normalised EPE over the five bucketed
  meta-classes and 51 speed buckets (0.04 m/frame x 50 + [2.0, inf)).
"""

from __future__ import annotations

import numpy as np

from capture.geometry import rigid_transform

from taichi_flow.scoring.metrics import (
    RELATIVE_RELAXED,
    RELATIVE_STRICT,
    _mean,
    accuracy,
    bucket_edges,
    bucketed_epe,
    threeway_epe,
)

# av2 AnnotationCategories in enum order; the labels' class index is position + 1, 0 = NONE
# (av2.evaluation.scene_flow.constants.CATEGORY_TO_INDEX).
AV2_CATEGORIES = (
    "ANIMAL",
    "ARTICULATED_BUS",
    "BICYCLE",
    "BICYCLIST",
    "BOLLARD",
    "BOX_TRUCK",
    "BUS",
    "CONSTRUCTION_BARREL",
    "CONSTRUCTION_CONE",
    "DOG",
    "LARGE_VEHICLE",
    "MESSAGE_BOARD_TRAILER",
    "MOBILE_PEDESTRIAN_CROSSING_SIGN",
    "MOTORCYCLE",
    "MOTORCYCLIST",
    "OFFICIAL_SIGNALER",
    "PEDESTRIAN",
    "RAILED_VEHICLE",
    "REGULAR_VEHICLE",
    "SCHOOL_BUS",
    "SIGN",
    "STOP_SIGN",
    "STROLLER",
    "TRAFFIC_LIGHT_TRAILER",
    "TRUCK",
    "TRUCK_CAB",
    "VEHICULAR_TRAILER",
    "WHEELCHAIR",
    "WHEELED_DEVICE",
    "WHEELED_RIDER",
)
CLASS_NAMES = {0: "BACKGROUND", **{i + 1: n for i, n in enumerate(AV2_CATEGORIES)}}
CLASS_INDEX = {n: i for i, n in CLASS_NAMES.items()}

# BSFE BUCKETED_METACATAGORIES (v2.0.25); ROAD_SIGNS, ANIMAL and DOG are excluded there.
METACLASSES = {
    "BACKGROUND": ("BACKGROUND",),
    "CAR": ("REGULAR_VEHICLE",),
    "OTHER_VEHICLES": (
        "BOX_TRUCK",
        "LARGE_VEHICLE",
        "RAILED_VEHICLE",
        "TRUCK",
        "TRUCK_CAB",
        "VEHICULAR_TRAILER",
        "ARTICULATED_BUS",
        "BUS",
        "SCHOOL_BUS",
    ),
    "PEDESTRIAN": ("PEDESTRIAN", "STROLLER", "WHEELCHAIR", "OFFICIAL_SIGNALER"),
    "WHEELED_VRU": ("BICYCLE", "BICYCLIST", "MOTORCYCLE", "MOTORCYCLIST", "WHEELED_DEVICE", "WHEELED_RIDER"),
}
META_ID = {name: k for k, name in enumerate(METACLASSES)}  # 0 BACKGROUND, 1 CAR, ...

OFFICIAL_RANGE = 50.0  # m, |x|, |y| in ego0 (av2-api)
CHALLENGE_RANGE = 35.0  # m, L∞ xy in ego1, strict (BSFE av2_eval)
GLOBAL_CROP = (-48.0, -48.0, -2.5, 48.0, 48.0, 2.5)  # BSFE DEFAULT_POINT_CLOUD_RANGE, ego1
STRICT, RELAXED = 0.05, 0.10  # m
DYNAMIC_THRESHOLD = 0.05  # m/frame (0.5 m/s at 10 Hz)
BUCKET_WIDTH, NUM_BUCKETS = 0.04, 50  # m/frame


def metaclass_ids(classes: np.ndarray) -> np.ndarray:
    """(N,) AV2 class index -> (N,) meta-class id (0 BACKGROUND .. 4 WHEELED_VRU), -1 excluded."""
    lut = np.full(256, -1, np.int64)
    for meta, members in METACLASSES.items():
        for n in members:
            lut[CLASS_INDEX[n]] = META_ID[meta]
    return lut[np.asarray(classes, np.int64)]


def _in_box(p: np.ndarray, box) -> np.ndarray:
    return np.all((p > np.asarray(box[:3])) & (p < np.asarray(box[3:])), axis=1)


def score_av2(
    pred_flow: np.ndarray,
    labels: dict,
    points0: np.ndarray | None = None,
    *,
    official_range: float = OFFICIAL_RANGE,
    challenge_range: float = CHALLENGE_RANGE,
) -> dict:
    """Score a prediction on an AV2 pair.

    pred_flow (N, 3) float metres, in the labels' convention (p + flow = position at t1 in the t1
    ego frame); labels: ``capture.readers.argoverse.load_av2_labels`` output (flow, classes, dynamic,
    is_ground, valid, ego_motion); points0 (N, 3) raw first sweep, ego0 metres (default
    labels["points0"]). Returns {"official": {...}, "threeway": {...}, "buckets": {...},
    "dynamic_normalized_epe", "threeway_epe", counts}. NaN where a subset is empty.
    """
    gt = np.asarray(labels["flow"], np.float64)
    N = len(gt)
    p0 = np.asarray(labels["points0"] if points0 is None else points0, np.float64)
    pred = np.asarray(pred_flow, np.float64)
    if pred.shape != (N, 3) or p0.shape != (N, 3):
        raise ValueError(
            f"score_av2: pred_flow {pred.shape} and points0 {p0.shape} must both be ({N}, 3), "
            f"one row per labelled point of the first sweep"
        )
    base = np.asarray(labels["valid"], bool) & ~np.asarray(labels["is_ground"], bool)
    if not np.all(np.isfinite(pred[base])):
        raise ValueError("score_av2: pred_flow has NaN or infinite values at scored points")
    classes = np.asarray(labels["classes"])
    dynamic = np.asarray(labels["dynamic"], bool)
    foreground = classes > 0

    # ---- official protocol (label convention, region in ego0) ----
    m = base & (np.abs(p0[:, 0]) <= official_range) & (np.abs(p0[:, 1]) <= official_range)
    err = np.linalg.norm(pred[m] - gt[m], axis=1)
    spd = np.linalg.norm(gt[m], axis=1)
    fg, dyn = foreground[m], dynamic[m]
    official = {
        "num_points": int(m.sum()),
        "num_dynamic": int(dyn.sum()),
        "epe": _mean(err),
        "acc_strict": accuracy(err, spd, STRICT, RELATIVE_STRICT),
        "acc_relaxed": accuracy(err, spd, RELAXED, RELATIVE_RELAXED),
        "epe_background_static": _mean(err[~fg & ~dyn]),
        "epe_background_dynamic": _mean(err[~fg & dyn]),
        "epe_foreground_static": _mean(err[fg & ~dyn]),
        "epe_foreground_dynamic": _mean(err[fg & dyn]),
        "epe_dynamic": _mean(err[dyn]),
        "epe_static": _mean(err[~dyn]),
        "acc_strict_dynamic": accuracy(err[dyn], spd[dyn], STRICT, RELATIVE_STRICT),
        "acc_relaxed_dynamic": accuracy(err[dyn], spd[dyn], RELAXED, RELATIVE_RELAXED),
        "mean_gt_speed_dynamic": _mean(spd[dyn]),
    }

    # ---- challenge metrics (ego-motion compensated, region in ego1) ----
    E = np.asarray(labels["ego_motion"], np.float64).reshape(4, 4)  # ego1_SE3_ego0
    p1 = rigid_transform(E, p0)
    ego = p1 - p0  # (N, 3) the flow a static point has in the label convention
    mc = base & _in_box(p1, GLOBAL_CROP) & (np.max(np.abs(p1[:, :2]), axis=1) < challenge_range)
    e_c = np.linalg.norm((pred[mc] - ego[mc]) - (gt[mc] - ego[mc]), axis=1)
    s_c = np.linalg.norm(gt[mc] - ego[mc], axis=1)
    meta = metaclass_ids(classes[mc])
    in_tw = meta >= 0
    tw = threeway_epe(e_c[in_tw], s_c[in_tw], meta[in_tw] > 0, DYNAMIC_THRESHOLD)
    names = {k: n for n, k in META_ID.items()}
    bk = bucketed_epe(e_c, s_c, meta, bucket_edges(BUCKET_WIDTH, NUM_BUCKETS), names)
    return {
        "official": official,
        "threeway": tw,
        "threeway_epe": tw["threeway"],
        "dynamic_normalized_epe": bk["mean_dynamic_normalized"],
        "mean_static_epe": bk["mean_static_epe"],
        "buckets": bk,
        "challenge_points": int(mc.sum()),
        "epe": official["epe"],
        "acc_strict": official["acc_strict"],
        "acc_relaxed": official["acc_relaxed"],
    }


def ego_flow_to_label_convention(flow, points0, ego_to_common=None, *, axes: str = "common"):
    """Map a flow fitted in a common frame to the labels' convention.

    flow (N, 3) metres per frame: the fitted displacement of first-sweep points over one frame.
    axes="common": in the common frame's axes (a field fitted on points already in the common
    frame); axes="ego": rotated into ego0 axes (``taichi_flow.analysis.query.flow_at`` with ``poses``).
    points0 (N, 3) ego0 metres. ego_to_common (T >= 2, 4, 4): E_i maps ego_i -> common; None
    means the fit ran in raw ego frames, where p + flow already targets sweep 1's ego frame, so the
    flow is returned unchanged.

    Maths: the point is c0 = E_0 p0 in the (static) common frame, and c0 + f_c at t1 with
    f_c = flow (common axes) or R_0 flow (ego0 axes). In ego1 coordinates that is
    E_1^{-1} (c0 + f_c), so the label-convention flow is E_1^{-1} (E_0 p0 + f_c) - p0. A static
    point (f_c = 0) gets E_1^{-1} E_0 p0 - p0 = ego1_SE3_ego0·p0 - p0, the labels' static flow.

    Also accepts ``(run, keep_index, labels)`` for a fitted run (see ``run_flow_to_label_convention``).
    """
    if hasattr(flow, "field") and hasattr(flow, "sequence"):
        return run_flow_to_label_convention(flow, ego_to_common, keep_index=points0)
    f = np.asarray(flow, np.float64)
    p0 = np.asarray(points0, np.float64)
    if f.shape != p0.shape or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"flow {f.shape} and points0 {p0.shape} must both be (N, 3) metres")
    if axes not in ("common", "ego"):
        raise ValueError(f"axes must be 'common' or 'ego', got {axes!r}")
    if ego_to_common is None:
        return f.astype(np.float32)
    E = np.asarray(ego_to_common, np.float64)
    if E.ndim != 3 or E.shape[0] < 2 or E.shape[1:] != (4, 4):
        raise ValueError(f"ego_to_common must be (T >= 2, 4, 4), got {E.shape}")
    f_c = f if axes == "common" else f @ E[0, :3, :3].T
    return (rigid_transform(np.linalg.inv(E[1]), rigid_transform(E[0], p0) + f_c) - p0).astype(np.float32)


def run_flow_to_label_convention(run, labels: dict, *, keep_index=None, crop=GLOBAL_CROP) -> np.ndarray:
    """A fitted run's flow of the labelled first sweep, in the labels' convention, (N, 3) float32.

    The field is queried at every raw first-sweep point inside the range crop (ego0, strict; the
    field is continuous, so points dropped only by a point cap still get its flow); points outside
    it get the static flow ego1_SE3_ego0·p - p. The frame the fit used is read from the run:
    ``run.poses`` (fit in the common frame of ``use_poses``), else the Sequence's
    ``meta["ego_to_common"]`` when its points are in the common frame, else raw ego frames.
    keep_index: the Sequence's ``point_data["keep_index"][0]``, checked against the labels.
    A run fitted on de-skewed points (``taichi_flow.fitting.deskew``: ``meta["deskewed"]``) is
    queried, at each fitted point, where it fitted that point (the raw point plus its
    ``point_data["deskew_shift"]``): the motion over one frame of the surface the raw point sampled.
    """
    from capture.readers.argoverse import in_range
    from taichi_flow.analysis.query import flow_at

    seq = run.sequence
    if int(seq.meta.get("frame_offset", 0)) != 0:
        raise ValueError(
            f"the AV2 labels are for the log's first sweep; this run starts at frame {seq.meta['frame_offset']}"
        )
    p0 = np.asarray(labels["points0"], np.float64)
    N = len(p0)
    if keep_index is not None:
        k = np.asarray(keep_index)
        if len(k) != len(seq.points[0]) or (len(k) and (k.min() < 0 or k.max() >= N)):
            raise ValueError(
                f"keep_index ({len(k)} points, max {k.max() if len(k) else None}) does not index the "
                f"labelled sweep of {N} points; was the run fitted on this log?"
            )
    q = in_range(p0, crop) if crop is not None else np.ones(N, bool)
    E_lab = np.asarray(labels["ego_motion"], np.float64).reshape(4, 4)
    out = (rigid_transform(E_lab, p0) - p0).astype(np.float32)  # static flow everywhere first
    T = run.num_frames
    if run.poses is not None:
        E = np.asarray(run.poses, np.float64)
        f = flow_at(run.field, run.units, T, 0, p0[q], poses=E)  # ego0 axes
        out[q] = ego_flow_to_label_convention(f, p0[q], E, axes="ego")
    elif seq.meta.get("common_frame") and "ego_to_common" in seq.meta:
        E = np.asarray(seq.meta["ego_to_common"], np.float64)
        at = rigid_transform(E[0], p0)
        if seq.meta.get("deskewed") and "deskew_shift" in seq.point_data:
            k = np.asarray(seq.point_data["keep_index"][0] if keep_index is None else keep_index)
            at[k] += np.asarray(seq.point_data["deskew_shift"][0], np.float64)
        f = flow_at(run.field, run.units, T, 0, at[q])  # common axes
        out[q] = ego_flow_to_label_convention(f, p0[q], E, axes="common")
    else:
        out[q] = flow_at(run.field, run.units, T, 0, p0[q])
    return out
