"""A frame skipped as empty by ``to_sequence`` shifts nothing: export labels and camera-motion
ground truth are read from the recording frame each sequence frame came from
(``Sequence.recording_frames``), not from ``frame_offset + i``."""

import os

import cv2
import numpy as np
import pytest

from conftest import shared_data


@pytest.fixture(scope="module")
def rec_with_gap(tmp_path_factory):
    """A 4-frame synthetic recording whose frame 1 has no depth (so it is skipped)."""
    from capture import synthetic

    root = tmp_path_factory.mktemp("gap")
    rec = synthetic.render(str(root / "rec"), frames=4, width=120, height=90, seed=2)
    p = os.path.join(rec, "depth", "000001.png")
    cv2.imwrite(p, np.zeros_like(cv2.imread(p, cv2.IMREAD_UNCHANGED)))
    return rec


def _run(seq, preset="tabletop"):
    from taichi_flow.runs.run import Run
    from taichi_flow.units import Units

    return Run(
        path="",
        config={"fit": {"preset": preset}},
        field=None,
        units=Units(35.0),
        sequence=seq,
        num_frames=len(seq),
        poses=None,
        history=None,
        best_epoch=0,
    )


def test_export_labels_come_from_the_recording_frame(rec_with_gap):
    import capture
    from taichi_flow.runs import export as X

    with pytest.warns(UserWarning, match="skipped"):
        seq = capture.open(rec_with_gap).to_sequence()
    assert seq.recording_frames == [0, 2, 3]
    flow = {}
    for i in range(len(seq)):
        flow[f"points_{i:06d}"] = seq.points[i]
        flow[f"pixels_{i:06d}"] = seq.pixels[i]
        if i < len(seq) - 1:
            flow[f"flow_{i:06d}"] = np.zeros_like(seq.points[i])
    frames, meta = X.frame_tables(_run(seq), flow)
    assert meta["has_ground_truth"]
    for i, j in enumerate(seq.recording_frames):  # the oracle: the label image of recording frame j
        lab = np.load(os.path.join(rec_with_gap, "gt", f"label_{j:06d}.npy"))
        px = seq.pixels[i]
        np.testing.assert_array_equal(frames[i]["classes"], lab[px[:, 0], px[:, 1]])
    # frame 1 of the sequence is recording frame 2: its labels are not recording frame 1's
    lab1 = np.load(os.path.join(rec_with_gap, "gt", "label_000001.npy"))
    assert not np.array_equal(frames[1]["classes"], lab1[seq.pixels[1][:, 0], seq.pixels[1][:, 1]])


def test_camera_motion_across_a_skipped_frame(ti32):
    """open3d_rgbd with frame 2 dropped: the pair 1 -> 3 is scored against the camera motion 1 -> 3."""
    import capture
    from capture.sequence import Sequence
    from taichi_flow.scoring.camera_motion import camera_motion_flow, score_camera_motion
    from analytic_fields import constant_velocity

    rec = capture.open(shared_data("open3d_rgbd"))
    full = rec.to_sequence(depth_range=(0.1, 3.0), voxel_size=0.02)
    keep = [0, 1, 3, 4]
    seq = Sequence(
        points=[full.points[k] for k in keep],
        times=full.times[keep],
        source=full.source,
        meta={**full.meta, "frame_indices": keep},
    )
    run = _run(seq)
    run.field = constant_velocity([0.0, 0.0, 0.0])
    m = score_camera_motion(run, rec.poses)["camera_motion"]
    expect = [
        np.linalg.norm(camera_motion_flow(rec.poses, a, seq.points[i], b), axis=1).mean()
        for i, (a, b) in enumerate(zip(keep[:-1], keep[1:]))
    ]
    np.testing.assert_allclose([f["camera_motion"] for f in m["per_frame"]], expect, rtol=1e-9)
    assert [f["recording_frames"] for f in m["per_frame"]] == [[0, 1], [1, 3], [3, 4]]
    one_step = np.linalg.norm(camera_motion_flow(rec.poses, 1, seq.points[1], 2), axis=1).mean()
    assert abs(expect[1] - one_step) > 1e-4  # the gap's motion is not one step's
