"""Ground truth for a static scene seen by a moving camera with known poses.

In a static scene every point's motion in the camera's coordinates is the camera's own motion:
a point x_i in camera i's coordinates is seen in frame j at x_j = T_j^-1 T_i x_i, where T_i is
camera i's camera-to-world pose (4, 4). A field fitted in the cameras' own coordinates (no
poses given to the fit) should therefore report flow_i(x) = T_{i+1}^-1 T_i x - x.
"""

import numpy as np

from capture.geometry import rigid_transform

from taichi_flow.analysis.query import flow_at
from taichi_flow.errors import BadInput


def relative_pose(poses: np.ndarray, i: int, j: int) -> np.ndarray:
    """(4, 4) T_j^-1 T_i: camera i's coordinates -> camera j's."""
    return np.linalg.inv(poses[j]) @ poses[i]


def camera_motion_flow(poses: np.ndarray, i: int, points_m: np.ndarray, j: int | None = None) -> np.ndarray:
    """(N, 3) metres: where camera i's points (N, 3) appear in camera j (default i+1), minus themselves."""
    j = i + 1 if j is None else j
    T = relative_pose(np.asarray(poses, np.float64), i, j)
    p = np.asarray(points_m, np.float64)
    return rigid_transform(T, p) - p


def score_camera_motion(run, poses: np.ndarray) -> dict:
    """EPE (m) of a run's forward flow at its fitted points against the camera motion the poses
    imply, per frame and over all; plus the zero-flow baseline.

    Sequence frame i is recording frame ``seq.recording_frames[i]`` (empty frames may have been
    skipped): the pair i -> i+1 is scored against the camera motion between those recording
    frames, whatever their distance. ``per_frame`` entries name both."""
    seq = run.sequence
    fr = seq.recording_frames
    poses = np.asarray(poses, np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(poses) <= fr[-1]:
        raise BadInput(f"poses must be (N, 4, 4) with N > {fr[-1]} (the run's last recording frame), got {poses.shape}")
    errs, zero, per_frame = [], [], []
    for i in range(len(seq) - 1):
        p = seq.points[i].astype(np.float64)
        gt = camera_motion_flow(poses, fr[i], p, fr[i + 1])
        pred = flow_at(run.field, run.units, run.num_frames, i, p, poses=run.poses)
        e = np.linalg.norm(pred - gt, axis=1)
        errs.append(e)
        zero.append(np.linalg.norm(gt, axis=1))
        per_frame.append(
            {
                "frame": i,
                "recording_frames": [fr[i], fr[i + 1]],
                "epe": float(e.mean()),
                "camera_motion": float(zero[-1].mean()),
            }
        )
    e, z = np.concatenate(errs), np.concatenate(zero)
    return {
        "camera_motion": {
            "epe": float(e.mean()),
            "epe_median": float(np.median(e)),
            "zero_flow_epe": float(z.mean()),
            "relative_epe": float(e.mean() / z.mean()),
            "num_points": int(len(e)),
            "per_frame": per_frame,
        }
    }
