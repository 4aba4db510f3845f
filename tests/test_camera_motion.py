"""Camera-motion ground truth for a static scene (the real open3d_rgbd sequence with poses)."""

import numpy as np
from scipy.spatial import cKDTree

from conftest import shared_data


def _load():
    import capture

    rec = capture.open(shared_data("open3d_rgbd"))
    seq = rec.to_sequence(depth_range=(0.1, 3.0), voxel_size=0.01)
    return rec, seq


def test_camera_motion_flow_moves_frame0_onto_frame4():
    from taichi_flow.scoring.camera_motion import camera_motion_flow

    rec, seq = _load()
    assert rec.poses is not None and rec.poses.shape == (5, 4, 4)
    p = seq.points[0].astype(np.float64)
    q = p.copy()
    for i in range(4):  # chain the per-frame flows 0 -> 1 -> 2 -> 3 -> 4
        q = q + camera_motion_flow(rec.poses, i, q)
    np.testing.assert_allclose(q, p + camera_motion_flow(rec.poses, 0, p, 4), atol=1e-9)
    tree = cKDTree(seq.points[4])
    moved = tree.query(q)[0].mean()
    still = tree.query(p)[0].mean()
    assert moved < 0.01, moved
    assert still > 0.015, still


def test_zero_flow_field_scores_the_camera_motion(ti32):
    """A field that predicts no motion has EPE equal to the mean camera motion."""
    from taichi_flow.scoring.camera_motion import camera_motion_flow, score_camera_motion
    from taichi_flow.runs.run import Run
    from taichi_flow.units import Units
    from analytic_fields import constant_velocity

    rec, seq = _load()
    field = constant_velocity([0.0, 0.0, 0.0])
    run = Run(
        path="",
        config={},
        field=field,
        units=Units(35.0),
        sequence=seq,
        num_frames=len(seq),
        poses=None,
        history=None,
        best_epoch=0,
    )
    m = score_camera_motion(run, rec.poses)["camera_motion"]
    expect = np.concatenate(
        [np.linalg.norm(camera_motion_flow(rec.poses, i, seq.points[i]), axis=1) for i in range(4)]
    ).mean()
    assert abs(m["epe"] - m["zero_flow_epe"]) < 1e-6
    assert abs(m["zero_flow_epe"] - expect) < 1e-9 and abs(m["relative_epe"] - 1.0) < 1e-5
