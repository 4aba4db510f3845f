#!/usr/bin/env python
"""Track a deformable object ("track this cloth") from a mask of it in one frame.

    python examples/track_deformable.py RUN MASK.png [--from-frame 0] [--substeps 4]

MASK.png is non-zero on the object in frame --from-frame of the run's recording. Without a mask
file, pass --gt-object NAME to cut the mask from a synthetic recording's ground-truth labels.
Writes RUN/cloth_tracks.npz and one .ply per frame in RUN/cloth_ply/.
"""

import argparse
import json
import os

import cv2
import numpy as np

import capture
import taichi_flow
from taichi_flow.analysis import tracks

ap = argparse.ArgumentParser()
ap.add_argument("run")
ap.add_argument("mask", nargs="?")
ap.add_argument("--gt-object", default=None, help="name from gt/objects.json (synthetic recordings)")
ap.add_argument("--from-frame", type=int, default=0)
ap.add_argument("--substeps", type=int, default=4, choices=(1, 2, 4, 8))
ap.add_argument("--max-points", type=int, default=300)
a = ap.parse_args()

run = taichi_flow.load_run(a.run)
rec = capture.open(run.recording_path)
frame = rec[a.from_frame]
if a.mask:
    mask = cv2.imread(a.mask, cv2.IMREAD_GRAYSCALE) > 0
else:
    names = json.load(open(os.path.join(rec.path, "gt", "objects.json")))["names"]
    ids = [int(k) for k, v in names.items() if v == a.gt_object]
    if not ids:
        raise SystemExit(f"no object {a.gt_object!r} in gt/objects.json (have {sorted(names.values())})")
    mask = np.load(os.path.join(rec.path, "gt", f"label_{a.from_frame:06d}.npy")) == ids[0]
pts, pixels = tracks.points_from_mask(frame.depth, rec.intrinsics.K, mask, max_points=a.max_points, seed=0)
out = os.path.join(a.run, "cloth_tracks.npz")
P = run.track(pts, from_frame=a.from_frame, substeps=a.substeps)  # (T, Q, 3) metres
fr = run.sequence.recording_frames  # the run's frame i is the recording's frame fr[i]
vis = tracks.visibility(P, lambda i: rec[fr[i]].depth, rec.intrinsics.K)  # (T, Q): seen by the camera
tracks.save_tracks(out, P, vis, np.full(len(pts), a.from_frame))
tracks.write_ply_frames(os.path.join(a.run, "cloth_ply"), P, vis)
moved = np.linalg.norm(P[-1] - P[a.from_frame], axis=1)
print(
    f"{len(pts)} points tracked over {run.num_frames} frames; median displacement {np.median(moved) * 100:.1f} cm; "
    f"visible at the end: {vis[-1].mean():.0%}"
)
print("wrote", out)
