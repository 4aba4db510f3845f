"""A recording frame skipped by the front end (empty after preprocessing) must not
shift the pairing of fitted frames with the recording's images and ground truth.

Oracle: the synthetic renderer's exact ground truth (gt/flow_J.npy is the flow J -> J+1) and
the recording's own depth images, indexed by recording frame."""

import json
import os
import warnings

import cv2
import numpy as np
import pytest

from capture.sequence import Sequence, SequenceError


def _seq(T, meta):
    pts = [np.zeros((2, 3), np.float32) + i for i in range(T)]
    return Sequence(points=pts, times=np.arange(T, dtype=np.float64), meta=meta)


def test_recording_frames_follow_frame_indices_and_slices():
    s = _seq(5, {"frame_indices": [0, 1, 3, 4, 5]})
    assert s.recording_frames == [0, 1, 3, 4, 5]
    assert s[1:4].recording_frames == [1, 3, 4]
    assert s[2:].recording_frames == [3, 4, 5]
    assert _seq(3, {}).recording_frames == [0, 1, 2]
    assert _seq(3, {})[1:].recording_frames == [1, 2]
    with pytest.raises(SequenceError, match="frame_offset"):
        _ = _seq(2, {"frame_offset": -1}).recording_frames
    with pytest.raises(SequenceError, match="frame_indices"):
        _ = _seq(4, {"frame_indices": [0, 1]}).recording_frames


@pytest.fixture(scope="module")
def skipped_run(tmp_path_factory):
    """A 6-frame recording whose frame 2 is pushed beyond the depth range given to the fit (x5,
    3-6 m; the default range, chosen from the data, would keep it), fitted briefly."""
    from capture import synthetic
    from taichi_flow.app.cli import main

    root = tmp_path_factory.mktemp("skip")
    rec = synthetic.render(str(root / "rec"), frames=6, width=96, height=72, seed=1)
    p = os.path.join(rec, "depth", "000002.png")
    d = cv2.imread(p, cv2.IMREAD_UNCHANGED).astype(np.uint32) * 5
    cv2.imwrite(p, np.clip(d, 0, 65535).astype(np.uint16))
    out = str(root / "run")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the skipped frame's warning
        rc = main(
            [
                "fit",
                rec,
                "--out",
                out,
                "--field",
                "grid",
                "--max-steps",
                "4",
                "--no-rrd",
                "--quiet",
                "--depth-range",
                "0.1",
                "1.6",
            ]
        )
    assert rc == 0
    return rec, out


def test_metrics_are_keyed_by_recording_frame_and_gaps_unscored(skipped_run):
    import capture
    from taichi_flow.analysis.query import flow_image
    from taichi_flow.runs.run import load_run

    rec_path, out = skipped_run
    m = json.load(open(os.path.join(out, "metrics.json")))["flow"]
    assert m["recording_frames"] == [0, 1, 3, 4, 5]
    assert sorted(m["per_frame"], key=int) == ["0", "3", "4"]
    assert m["unscored_frames"] == [1]  # the fitted pair 1 -> 3 has no one-step ground truth
    # recording frame 3 is the run's frame 2: its EPE against gt/flow_000003 (3 -> 4)
    run, rec = load_run(out), capture.open(rec_path)
    img = flow_image(
        run.field,
        run.units,
        run.num_frames,
        2,
        rec[3].depth,
        rec.intrinsics.K,
        depth_range=tuple(run.sequence.meta["preprocessing"]["depth_range"]),
    )
    g = np.load(os.path.join(rec_path, "gt", "flow_000003.npy"))
    ok = np.isfinite(img).all(-1) & np.isfinite(g).all(-1)
    assert ok.sum() > 100
    epe = np.linalg.norm(img[ok].astype(np.float64) - g[ok], axis=1).mean()
    assert m["per_frame"]["3"] == pytest.approx(epe, rel=1e-4)


def test_track_visibility_uses_the_kept_frames_depth(skipped_run):
    import capture
    from taichi_flow.analysis.tracks import visibility

    rec_path, out = skipped_run
    z = np.load(os.path.join(out, "tracks.npz"))
    rec = capture.open(rec_path)
    frames = [0, 1, 3, 4, 5]
    want = visibility(z["points"], [rec[j].depth for j in frames], rec.intrinsics.K)
    np.testing.assert_array_equal(z["visible"], want)
    assert z["visible"][2].sum() > 0  # run frame 2 is recording frame 3, a good depth image
