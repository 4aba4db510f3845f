"""Reading a recording's ``gt/`` folder (written by ``capture.synthetic``), the one place that
knows its layout.

Layout (docs/formats.md)::

    gt/flow_%06d.npy    (H, W, 3) float32 metres, frame i -> i+1 at each pixel, NaN = no ground truth
    gt/label_%06d.npy   (H, W) int16 object id, -1 no return, 0 static background
    gt/tracks.npz       points (T, Q, 3) float32 m, visible (T, Q) bool, label (Q,), query_frame (Q,)
    gt/objects.json     {"names": {id: name}, "fps", "static": [...], "deformable": [...]}

``load_gt`` checks the whole layout when it opens it (numbering, array headers, objects.json,
tracks.npz) but reads the flow and label images one frame at a time, on demand, so scoring a
long recording holds one frame's ground truth in memory, not all of them.
"""

from __future__ import annotations

import glob
import json
import math
import os
import re
from dataclasses import dataclass, field

import numpy as np

from capture.errors import CaptureError


class GroundTruthError(CaptureError):
    """A gt/ folder is missing, incomplete or holds a malformed file (the message names it)."""


@dataclass
class GroundTruth:
    """A recording's ground truth. ``flow(i)``/``label(i)`` read frame i's images.

    tracks: None or {"points" (T, Q, 3) float32 m, "visible" (T, Q) bool, "label" (Q,) int64,
    "query_frame" (Q,) int64}. objects: objects.json as read ({} when absent); fps: from
    objects.json or None.
    """

    path: str  # the gt folder
    flow_files: list  # T-1 (or T) paths, frame order
    label_files: list
    image_size: tuple  # (H, W)
    tracks: dict | None = None
    objects: dict = field(default_factory=dict)
    fps: float | None = None

    def __len__(self) -> int:
        return len(self.flow_files)

    def flow(self, i: int) -> np.ndarray:
        """(H, W, 3) float32 metres, frame i -> i + 1; NaN where there is no ground truth."""
        return _load_npy(self.flow_files[i]).astype(np.float32, copy=False)

    def label(self, i: int) -> np.ndarray:
        """(H, W) int16 object ids of frame i (-1 no return, 0 static background)."""
        return _load_npy(self.label_files[i]).astype(np.int16, copy=False)

    def sample(self, frame: int, pixels: np.ndarray) -> tuple:
        """GT at (row, col) pixels of one frame -> (flow (N, 3) float32 m, label (N,) int16)."""
        pixels = np.asarray(pixels)
        if pixels.ndim != 2 or pixels.shape[1] != 2:
            raise GroundTruthError(f"{self.path}: pixels must be (N, 2) (row, col), got {pixels.shape}")
        r, c = pixels[:, 0].astype(np.int64), pixels[:, 1].astype(np.int64)
        H, W = self.image_size
        if len(r) and (r.min() < 0 or c.min() < 0 or r.max() >= H or c.max() >= W):
            raise GroundTruthError(f"{self.path}: frame {frame} pixels fall outside the {H}x{W} image")
        return self.flow(frame)[r, c], self.label(frame)[r, c]

    def object_names(self) -> dict:
        """{object id (int): name} from objects.json's ``names`` ({} when absent): an object
        {"id": name} or a list whose index is the id."""
        names = self.objects.get("names") if isinstance(self.objects, dict) else None
        return names_by_id(names) if isinstance(names, (dict, list)) else {}


def names_by_id(names) -> dict:
    """objects.json's ``names`` -> {object id (int): name}: an object {"1": "box", ...} or a list
    ["background", "box", ...] (index = id); keys that are not integers are left out."""
    items = enumerate(names) if isinstance(names, list) else names.items()
    out = {}
    for k, v in items:
        try:
            out[int(k)] = str(v)
        except (TypeError, ValueError):
            continue
    return out


def has_gt(recording_dir: str) -> bool:
    """Whether ``recording_dir`` has a gt/ folder with flow files."""
    d = os.path.join(recording_dir, "gt")
    return os.path.isdir(d) and bool(_frame_files(d, "flow"))


def _frame_files(d: str, stem: str) -> dict:
    out = {}
    for p in glob.glob(os.path.join(d, f"{stem}_*.npy")):
        m = re.fullmatch(rf"{stem}_(\d+)\.npy", os.path.basename(p))
        if m:
            out[int(m.group(1))] = p
    return out


def _load_npy(path: str, mmap: bool = False) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False, mmap_mode="r" if mmap else None)
    except Exception as e:  # noqa: BLE001 - any unreadable file gets one clear message
        raise GroundTruthError(f"{path}: not a readable .npy array ({e})") from None


def load_gt(recording_dir: str) -> GroundTruth:
    """Open ``recording_dir/gt`` (or ``recording_dir`` itself if it holds the gt files).

    Checks every file's presence and array header (shape, dtype) without reading the images;
    raises GroundTruthError naming the file when something is missing or malformed.
    """
    d = os.path.join(recording_dir, "gt")
    if not os.path.isdir(d):
        if _frame_files(recording_dir, "flow"):
            d = recording_dir
        else:
            raise GroundTruthError(f"{d}: no ground-truth folder (expected gt/flow_%06d.npy, gt/label_%06d.npy)")
    flows, labels = _frame_files(d, "flow"), _frame_files(d, "label")
    if not flows:
        raise GroundTruthError(f"{d}: no flow_%06d.npy files")
    n = len(flows)
    if sorted(flows) != list(range(n)):
        raise GroundTruthError(
            f"{d}: flow files are not numbered 0..{n - 1} without gaps (found {sorted(flows)[:5]}...)"
        )
    size = None
    for i in range(n):
        f = _load_npy(flows[i], mmap=True)  # the header only
        if f.ndim != 3 or f.shape[2] != 3 or f.dtype.kind != "f":
            raise GroundTruthError(f"{flows[i]}: expected (H, W, 3) float flow, got {f.shape} {f.dtype}")
        if size is not None and f.shape[:2] != size:
            raise GroundTruthError(f"{flows[i]}: {f.shape[0]}x{f.shape[1]}, the other frames are {size[0]}x{size[1]}")
        size = f.shape[:2]
        if i not in labels:
            raise GroundTruthError(
                f"{os.path.join(d, f'label_{i:06d}.npy')}: missing (flow_{i:06d}.npy has no label image)"
            )
        lab = _load_npy(labels[i], mmap=True)
        if lab.shape != f.shape[:2] or lab.dtype.kind not in "iu":
            raise GroundTruthError(
                f"{labels[i]}: expected ({f.shape[0]}, {f.shape[1]}) integer labels, got {lab.shape} {lab.dtype}"
            )
        del f, lab
    objects, fps = {}, None
    op = os.path.join(d, "objects.json")
    if os.path.exists(op):
        try:
            with open(op) as fh:
                objects = json.load(fh)
        except Exception as e:  # noqa: BLE001
            raise GroundTruthError(f"{op}: not valid JSON ({e})") from None
        if not isinstance(objects, dict):
            raise GroundTruthError(f"{op}: expected a JSON object with names, fps, static, deformable")
        if objects.get("names") is not None and not isinstance(objects["names"], (dict, list)):
            raise GroundTruthError(
                f"{op}: names must be an object {{id: name}} or a list (index = id), "
                f"got {type(objects['names']).__name__}"
            )
        if objects.get("fps") is not None:
            try:
                fps = float(objects["fps"])
            except (TypeError, ValueError):
                fps = float("nan")
            if not (fps > 0 and math.isfinite(fps)):
                raise GroundTruthError(f"{op}: fps must be a positive number, got {objects['fps']!r}")
    tracks = None
    tp = os.path.join(d, "tracks.npz")
    if os.path.exists(tp):
        tracks = _load_tracks(tp)
    return GroundTruth(
        path=d,
        flow_files=[flows[i] for i in range(n)],
        label_files=[labels[i] for i in range(n)],
        image_size=tuple(int(s) for s in size),
        tracks=tracks,
        objects=objects,
        fps=fps,
    )


def _load_tracks(tp: str) -> dict:
    try:
        z = np.load(tp, allow_pickle=False)
        t = {k: z[k] for k in ("points", "visible", "label", "query_frame") if k in z}
    except Exception as e:  # noqa: BLE001
        raise GroundTruthError(f"{tp}: not a readable .npz ({e})") from None
    for k in ("points", "visible", "query_frame"):
        if k not in t:
            raise GroundTruthError(f"{tp}: missing key {k!r} (needs points, visible, label, query_frame)")
    P, V = t["points"], t["visible"]
    if P.ndim != 3 or P.shape[2] != 3 or V.shape != P.shape[:2]:
        raise GroundTruthError(f"{tp}: points must be (T, Q, 3) and visible (T, Q); got {P.shape}, {V.shape}")
    Q = P.shape[1]
    if t["query_frame"].shape != (Q,) or ("label" in t and t["label"].shape != (Q,)):
        raise GroundTruthError(f"{tp}: label and query_frame must be ({Q},)")
    t["points"] = P.astype(np.float32, copy=False)
    t["visible"] = V.astype(bool)
    t["query_frame"] = t["query_frame"].astype(np.int64)
    t["label"] = t["label"].astype(np.int64) if "label" in t else np.zeros(Q, np.int64)
    return t
