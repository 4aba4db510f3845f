"""Public benchmarks' files as they ship: TAPVid-3D track npz files and DeepDeform / Neural
Non-Rigid Tracking ``.sflow`` / ``.oflow`` flow images; reading, scoring a run against them, and
writing a run's tracks as a TAPVid-3D npz.

TAPVid-3D (one ``.npz`` per video): ``tracks_XYZ`` (T, Q, 3) float32 metres in each frame's
camera (OpenCV axes), ``visibility`` (T, Q) bool, ``queries_xyt`` (Q, 3) float32 (x, y pixel,
t frame), ``fx_fy_cx_cy`` (4,) float32, and in the released files ``images_jpeg_bytes`` (T,)
(the video, read only for its image size). The metrics mirror ``compute_tapvid3d_metrics`` of
google-deepmind/tapnet (tapnet/tapvid3d/evaluation/metrics.py) as evaluate_model.py there calls
it: occlusion accuracy; per pixel threshold d in (1, 2, 4, 8, 16) the fraction of visible ground
truth points whose prediction lies within d * z_gt / sqrt(fx * fy) (intrinsics rescaled to a
256-pixel smallest image side) — averaged: APD 3D; and the Jaccard at each threshold, averaged:
3-D average Jaccard. The predictions are first scaled by the ratio of the median norms of the
points visible in both ground truth and prediction ("median", the benchmark's default); the
unscaled ("none") figures are reported beside them, since our tracks are metric.

DeepDeform (per sequence folder ``SEQ``): ``SEQ/scene_flow/<object>_<source>_<target>.sflow``
(3 channels, metres) and ``SEQ/optical_flow/<object>_<source>_<target>.oflow`` (2 channels,
pixels x, y), each ``uint32 width, height, channels`` then ``float32 [channels, height, width]``
(AljazBozic/DeepDeform utils.load_flow); NaN or infinite = no label; masks
``SEQ/mask/<source>.png`` (or ``<object>_<source>.png``; nonzero = the object). Scored at every
source pixel with a label, a valid depth and (when a mask exists) inside the mask: the 3-D
end-point error of the scene flow (metres) and the 2-D end-point error of the optical flow (our
3-D motion projected with the intrinsics; pixels) with DeepDeform's accuracy (< 20 px,
evaluation/evaluate_flow.py there).
"""

from __future__ import annotations

import os
import re

import numpy as np

from taichi_flow.errors import BadInput, UserError

TAPVID3D_THRESHOLDS = (1, 2, 4, 8, 16)  # pixels at the evaluation resolution
TAPVID3D_EVAL_RESOLUTION = 256  # smallest image side the intrinsics are rescaled to
TAPVID3D_PROTOCOL = (
    "TAPVid-3D compute_tapvid3d_metrics (google-deepmind/tapnet tapvid3d/evaluation/metrics.py): "
    "thresholds 1, 2, 4, 8, 16 px at a 256 px smallest side, depth-scaled"
)
DEEPDEFORM_PIXEL_THRESHOLD = 20.0  # DeepDeform evaluation/evaluate_flow.py: accuracy < 20 px
DEEPDEFORM_PROTOCOL = (
    "DeepDeform / Neural Non-Rigid Tracking flow images: 3-D EPE of the scene flow (m), 2-D EPE "
    "of the optical flow (px) and accuracy < 20 px, at labelled source pixels"
)
FORMATS = ("ours", "av2", "deepdeform", "tapvid3d")


class BenchmarkFileError(UserError, ValueError):
    """A benchmark's file is missing or malformed (the message names it)."""


# ---- format detection ---------------------------------------------------------------------


def _is_av2(path: str) -> bool:
    if not os.path.isdir(path):
        return False
    if os.path.isdir(os.path.join(path, "sensors", "lidar")):
        return True
    return any(os.path.isdir(os.path.join(path, d, "sensors", "lidar")) for d in os.listdir(path))


def _is_deepdeform(path: str) -> bool:
    return os.path.isdir(path) and any(
        os.path.isdir(os.path.join(path, d)) and any(n.endswith(ext) for n in os.listdir(os.path.join(path, d)))
        for d, ext in (("scene_flow", ".sflow"), ("optical_flow", ".oflow"))
    )


def detect_format(path: str, none_ok: bool = False) -> str | None:
    """Which ground truth ``path`` holds: "tapvid3d" (an .npz with ``tracks_XYZ``), "av2"
    (Argoverse 2 logs), "deepdeform" (scene_flow/ or optical_flow/ flow images), "ours" (gt/).
    Raises BenchmarkFileError when more than one fits, or none (None with ``none_ok``)."""
    if not os.path.exists(path):
        raise BenchmarkFileError(f"{path}: no such file or folder")
    if os.path.isfile(path):
        if path.endswith(".npz"):
            try:
                with np.load(path, allow_pickle=False) as z:
                    if "tracks_XYZ" in z.files:
                        return "tapvid3d"
            except Exception as e:  # noqa: BLE001
                raise BenchmarkFileError(f"{path}: not a readable .npz ({e})") from None
            raise BenchmarkFileError(f"{path}: an .npz without tracks_XYZ (not a TAPVid-3D file)")
        if none_ok:  # a recording file (a bag, an .mkv): ground truth lies elsewhere
            return None
        raise BenchmarkFileError(
            f"{path}: not ground truth this tool reads (a TAPVid-3D .npz, a DeepDeform "
            "sequence folder, Argoverse 2 logs or a recording with gt/)"
        )
    found = [
        f
        for f, ok in (
            ("av2", _is_av2(path)),
            ("deepdeform", _is_deepdeform(path)),
            ("ours", os.path.isdir(os.path.join(path, "gt"))),
        )
        if ok
    ]
    if len(found) == 1:
        return found[0]
    if not found:
        if none_ok:
            return None
        raise BenchmarkFileError(
            f"{path}: no ground truth found (no gt/, no scene_flow/ or optical_flow/ flow "
            "images, no Argoverse 2 sensors/lidar)"
        )
    raise BenchmarkFileError(
        f"{path}: holds ground truth in more than one format ({', '.join(found)}); pass --format to choose"
    )


# ---- TAPVid-3D ----------------------------------------------------------------------------


def load_tapvid3d(path: str) -> dict:
    """A TAPVid-3D npz, checked: {"tracks" (T, Q, 3) float64, "visible" (T, Q) bool, "queries"
    (Q, 3) (x, y, t), "fx_fy_cx_cy" (4,), "image_hw" (H, W) or None (without images)}."""
    try:
        z = np.load(path, allow_pickle=True)  # images_jpeg_bytes is an object array, as released
        files = set(z.files)
    except Exception as e:  # noqa: BLE001
        raise BenchmarkFileError(f"{path}: not a readable .npz ({e})") from None
    need = ("tracks_XYZ", "visibility", "queries_xyt", "fx_fy_cx_cy")
    missing = [k for k in need if k not in files]
    if missing:
        raise BenchmarkFileError(f"{path}: not a TAPVid-3D file: no {', '.join(missing)}")
    tr = np.asarray(z["tracks_XYZ"], np.float64)
    vis = np.asarray(z["visibility"])
    q = np.asarray(z["queries_xyt"], np.float64)
    intr = np.asarray(z["fx_fy_cx_cy"], np.float64).reshape(-1)
    if tr.ndim != 3 or tr.shape[2] != 3 or tr.shape[1] == 0:
        raise BenchmarkFileError(f"{path}: tracks_XYZ must be (T, Q, 3), got shape {tr.shape}")
    T, Q, _ = tr.shape
    if vis.shape != (T, Q):
        raise BenchmarkFileError(f"{path}: visibility must be (T, Q) = ({T}, {Q}), got shape {vis.shape}")
    if q.shape != (Q, 3):
        raise BenchmarkFileError(f"{path}: queries_xyt must be (Q, 3) = ({Q}, 3), got shape {q.shape}")
    if intr.shape != (4,) or not np.all(np.isfinite(intr)) or intr[0] <= 0 or intr[1] <= 0:
        raise BenchmarkFileError(f"{path}: fx_fy_cx_cy must be 4 finite numbers with fx, fy > 0, got {intr}")
    t = np.round(q[:, 2])
    if not np.all(np.isfinite(q)) or t.min() < 0 or t.max() > T - 1:
        raise BenchmarkFileError(f"{path}: queries_xyt holds query frames outside 0..{T - 1} or NaN")
    hw = None
    if "images_jpeg_bytes" in files and len(z["images_jpeg_bytes"]):
        import cv2

        img = cv2.imdecode(np.frombuffer(bytes(z["images_jpeg_bytes"][0]), np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise BenchmarkFileError(f"{path}: images_jpeg_bytes[0] is not a readable JPEG")
        hw = img.shape[:2]
    return {"tracks": tr, "visible": vis.astype(bool), "queries": q, "fx_fy_cx_cy": intr, "image_hw": hw}


def eval_intrinsics(fx_fy_cx_cy, image_hw, resolution: int = TAPVID3D_EVAL_RESOLUTION):
    """The intrinsics at the evaluation resolution (the smallest image side -> ``resolution``),
    as TAPVid-3D's evaluate_model.py rescales them: (fx_fy_cx_cy * s, s)."""
    s = resolution / float(min(image_hw))
    return np.asarray(fx_fy_cx_cy, np.float64) * s, s


def tapvid3d_metrics(gt_occluded, gt_tracks, pred_occluded, pred_tracks, intrinsics, scaling: str = "median") -> dict:
    """TAPVid-3D's metrics of one video, arrays in (T, Q) / (T, Q, 3) order (``order='t n'``):
    {"occlusion_accuracy", "pts_within_D", "jaccard_D" for D in 1, 2, 4, 8, 16,
    "average_pts_within_thresh" (APD 3D), "average_jaccard" (3-D AJ), "scale_factor"}.
    intrinsics: fx, fy, cx, cy at the evaluation resolution (``eval_intrinsics``). scaling:
    "median" (the predictions times the ratio of the median norms, over points visible in both)
    or "none". Mirrors google-deepmind/tapnet tapvid3d/evaluation/metrics.py."""
    go = np.asarray(gt_occluded, bool)
    po = np.asarray(pred_occluded, bool)
    g = np.asarray(gt_tracks, np.float64)
    p = np.asarray(pred_tracks, np.float64)
    if scaling == "median":
        both = ~(go | po)
        gn = np.sqrt(np.maximum(1e-12, np.sum(g * g, -1)))[both]
        pn = np.sqrt(np.maximum(1e-12, np.sum(p * p, -1)))[both]
        scale = float(np.median(gn) / np.median(pn)) if both.any() else float("nan")
    elif scaling == "none":
        scale = 1.0
    else:
        raise ValueError(f"scaling must be 'median' or 'none', got {scaling!r}")
    p = p * scale
    out = {"occlusion_accuracy": float(np.mean(po == go))}
    visible, pred_visible = ~go, ~po
    f = np.asarray(intrinsics, np.float64)
    multiplier = g[..., 2] / np.sqrt(f[0] * f[1])
    within_all, jac_all = [], []
    n_visible = int(visible.sum())
    for d in TAPVID3D_THRESHOLDS:
        within = np.sum((p - g) ** 2, -1) < (d * multiplier) ** 2
        correct = within & visible
        frac = correct.sum() / n_visible if n_visible else float("nan")
        tp = np.sum(correct & pred_visible)
        fp = np.sum((~visible & pred_visible) | (~within & pred_visible))
        jac = tp / (n_visible + fp) if n_visible + fp else float("nan")
        out[f"pts_within_{d}"] = float(frac)
        out[f"jaccard_{d}"] = float(jac)
        within_all.append(frac)
        jac_all.append(jac)
    out["average_pts_within_thresh"] = float(np.mean(within_all))
    out["average_jaccard"] = float(np.mean(jac_all))
    out["scale_factor"] = scale
    return out


def _track_in_chunks(run, points, from_frame, rows=None, *, substeps: int = 1, chunk: int = 20000):
    """run.track over chunks of points (memory (T, chunk, 3)); ``rows``: keep only these frames."""
    pts = np.asarray(points, np.float64)
    q = np.broadcast_to(np.asarray(from_frame), (len(pts),))
    parts = []
    for a in range(0, len(pts), chunk):
        tr = run.track(pts[a : a + chunk], q[a : a + chunk], substeps=substeps)
        parts.append(tr if rows is None else tr[rows])
    return np.concatenate(parts, 1) if parts else np.zeros((run.num_frames if rows is None else len(rows), 0, 3))


def evaluate_tapvid3d(run, path: str, recording=None, *, substeps: int = 1) -> dict:
    """Score a run against a TAPVid-3D npz: tracks from the run at its queries (the 3-D query
    point is the ground truth's at its query frame), visibility from the recording's depth images
    (``tracks.visibility``; every point visible when the recording is not found), TAPVid-3D's
    metrics with "median" scaling at the top level and unscaled under "metric". The npz's frame
    j is recording frame j; frames the run did not fit and queries on them are left out."""
    gt = load_tapvid3d(path)
    fr = list(run.sequence.recording_frames)
    T_gt = len(gt["tracks"])
    if fr[-1] >= T_gt:
        raise BenchmarkFileError(
            f"{path}: holds {T_gt} frames, the run was fitted on recording frames {fr[0]}..{fr[-1]}"
        )
    seq_of = {j: i for i, j in enumerate(fr)}
    qt = np.round(gt["queries"][:, 2]).astype(np.int64)
    keep = np.array([int(t) in seq_of for t in qt])
    if not keep.any():
        raise BenchmarkFileError(f"{path}: none of its {len(qt)} queries lies on a frame the run was fitted on")
    idx = np.nonzero(keep)[0]
    qf = np.array([seq_of[int(t)] for t in qt[keep]], np.int64)
    start = gt["tracks"][qt[keep], idx]
    if not np.all(np.isfinite(start)):
        raise BenchmarkFileError(f"{path}: tracks_XYZ is NaN or infinite at some queries' own frames")
    pred = _track_in_chunks(run, start, qf, substeps=substeps)
    if not np.all(np.isfinite(pred)):
        raise BadInput(
            f"{run.file('field.npz')}: the field's tracks reach NaN or infinite positions; "
            "nothing scored (refit the run)"
        )
    g_tr = gt["tracks"][fr][:, idx]
    g_vis = gt["visible"][fr][:, idx]
    K = run.sequence.intrinsics
    if recording is not None and K is None and recording.intrinsics is not None:
        K = recording.intrinsics.K
    if recording is not None and K is not None:
        from taichi_flow.analysis.tracks import visibility

        p_vis = visibility(pred, lambda i: recording[fr[i]].depth, K)
        vis_source = "the recording's depth images"
    else:
        p_vis = np.ones(pred.shape[:2], bool)
        vis_source = "none (the recording is not found): every point predicted visible"
    hw = gt["image_hw"] or run.sequence.image_size
    if hw is None:
        raise BenchmarkFileError(
            f"{path}: has no images_jpeg_bytes and the run keeps no image size: the evaluation resolution is unknown"
        )
    intr, s = eval_intrinsics(gt["fx_fy_cx_cy"], hw)
    med = tapvid3d_metrics(~g_vis, g_tr, ~p_vis, pred, intr, "median")
    out = {
        "format": "tapvid3d",
        "protocol": TAPVID3D_PROTOCOL,
        "scaling": "median",
        **med,
        "metric": tapvid3d_metrics(~g_vis, g_tr, ~p_vis, pred, intr, "none"),
        "num_queries": int(keep.sum()),
        "unscored_queries": int((~keep).sum()),
        "frames": fr,
        "image_hw": [int(v) for v in hw],
        "intrinsics_scale": s,
        "predicted_visibility": vis_source,
        "substeps": substeps,
        "gt": os.path.abspath(path),
    }
    out["metric"]["scaling"] = "none"
    return out


def tapvid3d_arrays(tracks: dict, K) -> dict:
    """A run's tracks (RUN/tracks.npz: points (T, Q, 3) metres in each frame's camera, visible,
    query_frame) as TAPVid-3D's arrays: tracks_XYZ float32, visibility bool, queries_xyt float32
    (the query point projected with K: x = column, y = row; t = its query frame), fx_fy_cx_cy."""
    from capture.geometry import project_points

    pts = np.asarray(tracks["points"], np.float32)
    T, Q, _ = pts.shape
    qf = np.asarray(tracks["query_frame"], np.int64)
    Km = np.asarray(K, np.float64)
    rc = project_points(pts[qf, np.arange(Q)], Km) if Q else np.zeros((0, 2))
    queries = np.stack([rc[:, 1], rc[:, 0], qf.astype(np.float64)], 1).astype(np.float32)
    return {
        "tracks_XYZ": pts,
        "visibility": np.asarray(tracks["visible"], bool),
        "queries_xyt": queries,
        "fx_fy_cx_cy": np.array([Km[0, 0], Km[1, 1], Km[0, 2], Km[1, 2]], np.float32),
    }


# ---- DeepDeform / Neural Non-Rigid Tracking -----------------------------------------------

_PAIR = re.compile(r"^(?P<object>.*?)_?(?P<src>\d+)_(?P<tgt>\d+)\.(?P<kind>[so])flow$")


def read_flow_file(path: str, channels: int | None = None) -> np.ndarray:
    """A DeepDeform .sflow / .oflow image -> (C, H, W) float32 (NaN / inf: no label)."""
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except OSError as e:
        raise BenchmarkFileError(f"{path}: not readable ({e.strerror or e})") from None
    if len(raw) < 12:
        raise BenchmarkFileError(f"{path}: {len(raw)} bytes, shorter than the 12-byte header (width, height, channels)")
    w, h, c = (int(v) for v in np.frombuffer(raw[:12], "<u4"))
    need = 12 + 4 * w * h * c
    if len(raw) != need or w == 0 or h == 0:
        raise BenchmarkFileError(f"{path}: holds {len(raw)} bytes; its header ({w} x {h} x {c}) needs {need}")
    if channels is not None and c != channels:
        raise BenchmarkFileError(f"{path}: {c} channels, a {'.sflow' if channels == 3 else '.oflow'} has {channels}")
    return np.frombuffer(raw[12:], "<f4").reshape(c, h, w).astype(np.float32)


def write_flow_file(path: str, flow) -> None:
    """Write a (C, H, W) flow image in DeepDeform's layout (atomically)."""
    from capture.files import atomic_write

    a = np.ascontiguousarray(np.asarray(flow, "<f4"))
    if a.ndim != 3:
        raise BenchmarkFileError(f"{path}: flow must be (C, H, W), got shape {a.shape}")
    c, h, w = a.shape

    def write(tmp):
        with open(tmp, "wb") as f:
            f.write(np.array([w, h, c], "<u4").tobytes())
            f.write(a.tobytes())

    atomic_write(path, write, os.path.splitext(path)[1])


def deepdeform_pairs(folder: str) -> list:
    """The labelled frame pairs of a DeepDeform sequence folder, sorted: dicts {"object", "source",
    "target" (frame numbers), "sflow", "oflow", "mask" (paths or None)}."""
    pairs = {}
    for sub in ("scene_flow", "optical_flow"):
        d = os.path.join(folder, sub)
        if not os.path.isdir(d):
            continue
        for name in sorted(os.listdir(d)):
            m = _PAIR.match(name)
            if m is None:
                continue
            key = (m["object"], int(m["src"]), int(m["tgt"]))
            p = pairs.setdefault(
                key, {"object": key[0], "source": key[1], "target": key[2], "sflow": None, "oflow": None, "mask": None}
            )
            p["sflow" if m["kind"] == "s" else "oflow"] = os.path.join(d, name)
    for (obj, src, _), p in pairs.items():
        for name in ([f"{obj}_{src:06d}.png"] if obj else []) + [f"{src:06d}.png"]:
            mp = os.path.join(folder, "mask", name)
            if os.path.isfile(mp):
                p["mask"] = mp
                break
    return [pairs[k] for k in sorted(pairs)]


def _read_mask(path: str, hw) -> np.ndarray:
    import cv2

    m = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if m is None:
        raise BenchmarkFileError(f"{path}: not a readable mask image")
    if m.ndim == 3:
        m = m[..., 0]
    if m.shape != tuple(hw):
        raise BenchmarkFileError(f"{path}: mask is {m.shape[1]}x{m.shape[0]}, the depth images {hw[1]}x{hw[0]}")
    return m > 0


def evaluate_deepdeform(run, folder: str, recording, *, substeps: int = 1) -> dict:
    """Score a run against a DeepDeform sequence folder's flow images (``deepdeform_pairs``).
    Source frame s and target t are recording frames; the run's motion from s to t is its track
    from frame s to frame t (``Run.track``). ``recording``: the sequence's depth images and
    intrinsics (the source pixels are lifted with them)."""
    from capture.geometry import pixels_to_points, project_points, valid_depth_mask

    pairs = deepdeform_pairs(folder)
    if not pairs:
        raise BenchmarkFileError(
            f"{folder}: no <object>_<source>_<target>.sflow / .oflow under scene_flow/ or optical_flow/"
        )
    fr = list(run.sequence.recording_frames)
    seq_of = {j: i for i, j in enumerate(fr)}
    K = run.sequence.intrinsics if run.sequence.intrinsics is not None else recording.intrinsics.K
    sum3 = sum2 = 0.0
    n3 = n2 = acc2 = 0
    per_pair, unscored = [], []
    for p in pairs:
        name = f"{p['object']}_{p['source']:06d}_{p['target']:06d}".lstrip("_")
        if p["source"] not in seq_of or p["target"] not in seq_of:
            unscored.append(name)
            continue
        depth = np.asarray(recording[p["source"]].depth, np.float32)
        hw = depth.shape
        sf = read_flow_file(p["sflow"], 3) if p["sflow"] else None
        of = read_flow_file(p["oflow"], 2) if p["oflow"] else None
        for arr, fp in ((sf, p["sflow"]), (of, p["oflow"])):
            if arr is not None and arr.shape[1:] != hw:
                raise BenchmarkFileError(f"{fp}: {arr.shape[2]}x{arr.shape[1]}, the depth images are {hw[1]}x{hw[0]}")
        ok = valid_depth_mask(depth)
        if p["mask"]:
            ok &= _read_mask(p["mask"], hw)
        lab3 = ok & np.isfinite(sf).all(0) if sf is not None else np.zeros(hw, bool)
        lab2 = ok & np.isfinite(of).all(0) if of is not None else np.zeros(hw, bool)
        rows, cols = np.nonzero(lab3 | lab2)
        if not len(rows):
            unscored.append(name)
            continue
        pts = pixels_to_points(rows, cols, depth[rows, cols], K)
        end = _track_in_chunks(run, pts, seq_of[p["source"]], [seq_of[p["target"]]], substeps=substeps)[0]
        if not np.all(np.isfinite(end)):
            raise BadInput(f"{run.file('field.npz')}: the field's motion is NaN or infinite; nothing scored")
        rec = {"pair": name, "source": p["source"], "target": p["target"], "mask": p["mask"] is not None}
        s3 = lab3[rows, cols]
        if s3.any():
            e3 = np.linalg.norm((end - pts)[s3] - sf[:, rows[s3], cols[s3]].T, axis=1)
            sum3 += float(e3.sum())
            n3 += int(s3.sum())
            rec.update(epe3d=float(e3.mean()), count3d=int(s3.sum()))
        s2 = lab2[rows, cols]
        if s2.any():
            rc = project_points(end[s2], K)
            pred2 = np.stack([rc[:, 1] - cols[s2], rc[:, 0] - rows[s2]], 1)
            e2 = np.linalg.norm(pred2 - of[:, rows[s2], cols[s2]].T, axis=1)
            e2 = np.where(np.isfinite(e2), e2, np.inf)  # a point carried behind the camera: no 2-D flow
            sum2 += float(e2.sum())
            n2 += int(s2.sum())
            acc2 += int(np.count_nonzero(e2 <= DEEPDEFORM_PIXEL_THRESHOLD))
            rec.update(
                epe2d_px=float(e2.mean()),
                accuracy_20px=float(np.mean(e2 <= DEEPDEFORM_PIXEL_THRESHOLD)),
                count2d=int(s2.sum()),
            )
        per_pair.append(rec)
    if not per_pair:
        raise BenchmarkFileError(
            f"{folder}: no labelled pair lies on frames the run was fitted on "
            f"(recording frames {fr[0]}..{fr[-1]}); nothing scored"
        )
    out = {
        "format": "deepdeform",
        "protocol": DEEPDEFORM_PROTOCOL,
        "epe3d": sum3 / n3 if n3 else float("nan"),
        "count3d": n3,
        "epe2d_px": sum2 / n2 if n2 else float("nan"),
        "accuracy_20px": acc2 / n2 if n2 else float("nan"),
        "count2d": n2,
        "pairs": per_pair,
        "substeps": substeps,
        "gt": os.path.abspath(folder),
    }
    if unscored:
        out["unscored_pairs"] = unscored
    return out


# ---- dispatch -----------------------------------------------------------------------------


def _run_recording(run):
    """The recording the run was fitted to, opened with the fit's options (digest-checked by
    ``Run.find_recording``), or None when it is not found."""
    import capture

    path = run.find_recording(None, required=False)
    if path is None:
        return None
    return capture.open(path, **(run.sequence.meta.get("open_options") or {}))


def evaluate_benchmark(run, path: str, fmt: str, *, substeps: int = 1) -> dict:
    """Score a run against a benchmark's own files: "tapvid3d" (an .npz) or "deepdeform" (a
    sequence folder with scene_flow/ / optical_flow/)."""
    if fmt == "tapvid3d":
        if not os.path.isfile(path):
            raise BenchmarkFileError(f"{path}: no such TAPVid-3D .npz file")
        return evaluate_tapvid3d(run, path, _run_recording(run), substeps=substeps)
    if fmt == "deepdeform":
        if not os.path.isdir(path):
            raise BenchmarkFileError(f"{path}: no such DeepDeform sequence folder")
        rec = _run_recording(run)
        if rec is None:  # the sequence folder is a recording too: color/, depth/, intrinsics.txt
            import capture

            rec = capture.open(path)
        return evaluate_deepdeform(run, path, rec, substeps=substeps)
    raise ValueError(f"unknown benchmark format {fmt!r}; choose from {', '.join(FORMATS)}")
