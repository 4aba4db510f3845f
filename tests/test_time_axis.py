"""A frame skipped as empty is a real time gap for the field: the time input
comes from the frames' places on the recording's frame axis (``Units.frame_positions``), in the
objective, the grid field's frame slots, flow queries, tracks and chunked runs alike."""

import json
import os

import cv2
import numpy as np
import pytest

from taichi_flow.units import Units, check_positions, frame_of_time, positions_of, time_feature


def test_time_feature_and_its_inverse():
    for T in (2, 5, 9):  # evenly spaced frames: the formula of docs/objective.md §1, unchanged
        for i in np.linspace(0, T - 1, 17):
            assert time_feature(i, T) == i / (T - 1) - 0.5
            assert time_feature(i, T, None) == i / (T - 1) - 0.5
    P = (0, 1, 3, 4)  # recording frames 10, 11, 13, 14: frame 12 was skipped
    assert positions_of([10, 11, 13, 14]) == P and positions_of([3, 4, 5]) is None
    np.testing.assert_allclose([time_feature(i, 4, P) for i in range(4)], [-0.5, -0.25, 0.25, 0.5])
    assert time_feature(1.5, 4, P) == pytest.approx(0.0)  # half-way across the gap: recording frame 12
    for s in (0.0, 0.3, 1.0, 1.5, 2.0, 2.75, 3.0):
        assert frame_of_time(time_feature(s, 4, P), 4, P) == pytest.approx(s, abs=1e-12)
        assert frame_of_time(time_feature(s, 4), 4) == pytest.approx(s, abs=1e-12)
    assert frame_of_time(0.9, 4, P) == 3.0 and frame_of_time(-0.9, 4) == 0.0  # clamped
    with pytest.raises(ValueError, match="increasing integers from 0"):
        check_positions([0, 2, 2])
    with pytest.raises(ValueError, match="increasing integers from 0"):
        Units(35.0, frame_positions=[1, 2])
    u = Units(35.0, frame_positions=[0, 1, 3])
    assert Units(**u.as_dict()).frame_positions == (0, 1, 3)
    assert "frame_positions" not in Units(35.0, frame_positions=[0, 1, 2]).as_dict()  # consecutive: as before


class _Spy:
    """A field that records the times it is asked for and moves nothing."""

    def __init__(self):
        self.times = []

    def evaluate(self, x, t, d):
        self.times.append(float(t))
        return np.zeros_like(np.asarray(x, np.float64))


def test_queries_and_tracks_use_the_time_axis():
    from taichi_flow.analysis.query import flow_at
    from taichi_flow.analysis.tracks import track

    u = Units(35.0, frame_positions=[0, 1, 3, 4])
    pts = np.zeros((3, 3))
    f = _Spy()
    for i in range(3):
        flow_at(f, u, 4, i, pts)
    assert f.times == [u.time(i, 4) for i in range(3)] == [-0.5, -0.25, 0.25]
    f = _Spy()
    track(f, u, 4, pts, 0, substeps=2)
    assert f.times == pytest.approx([time_feature(s, 4, u.frame_positions) for s in (0, 0.5, 1, 1.5, 2, 2.5)])


def test_grid_field_slots_follow_the_time_axis(ti32):
    from taichi_flow.engine.fields import make_field

    frames = [np.random.default_rng(i).uniform(0, 3, (50, 3)) for i in range(4)]
    P = [0, 1, 3, 4]
    g = make_field({"kind": "grid", "frame_positions": P}, frames=frames)
    assert g.config()["frame_positions"] == P
    for i in range(4):  # each frame's time reaches exactly its own slot
        fl0, w0, _, w1 = g._frames_at(time_feature(i, 4, P))
        assert fl0 == i * g.L and w0 == 1.0 and w1 == 0.0
    fl0, w0, fl1, w1 = g._frames_at(time_feature(1.5, 4, P))  # across the gap: half of each side
    assert (fl0, fl1) == (1 * g.L, 2 * g.L) and w0 == pytest.approx(0.5) and w1 == pytest.approx(0.5)
    even = make_field({"kind": "grid"}, frames=frames)
    assert "frame_positions" not in even.config()


def test_objective_times(ti32):
    from taichi_flow.engine import kernels
    from taichi_flow.engine.fields import make_field
    from taichi_flow.engine.objective import Objective

    frames = [np.random.default_rng(i).uniform(0, 3, (40, 3)) for i in range(4)]
    P = (0, 1, 3, 4)
    field = make_field({"kind": "grid", "frame_positions": list(P)}, frames=frames)
    ob = Objective(field, [kernels.from_numpy(p.astype(np.float32)) for p in frames], frame_positions=P)
    assert [ob._tf(i) for i in range(4)] == [time_feature(i, 4, P) for i in range(4)]
    with pytest.raises(ValueError, match="frame_positions has 3 entries for 4 frames"):
        Objective(field, [kernels.from_numpy(p.astype(np.float32)) for p in frames], frame_positions=(0, 1, 3))


@pytest.mark.slow
def test_fit_across_a_skipped_frame_records_the_gap(tmp_path, ti32):
    """A real fit of a recording whose frame 2 is empty: config.json's units place the frames at
    0, 1, 3, 4, 5, the field reloads with that axis, and the frames' flow is queried there."""
    from capture import synthetic
    from taichi_flow.app.cli import main
    from taichi_flow.runs.run import load_run

    rec = synthetic.render(str(tmp_path / "rec"), frames=6, width=120, height=90, seed=3)
    p = os.path.join(rec, "depth", "000002.png")
    cv2.imwrite(p, np.zeros_like(cv2.imread(p, cv2.IMREAD_UNCHANGED)))
    out = str(tmp_path / "run")
    assert main(["-q", "fit", rec, "--out", out, "--field", "grid", "--max-steps", "3", "--no-results"]) == 0
    cfg = json.load(open(os.path.join(out, "config.json")))
    assert cfg["units"]["frame_positions"] == [0, 1, 3, 4, 5]
    run = load_run(out)
    assert run.sequence.recording_frames == [0, 1, 3, 4, 5]
    assert run.units.frame_positions == (0, 1, 3, 4, 5)
    assert run.field.config()["frame_positions"] == [0, 1, 3, 4, 5]
    assert run.units.time(2, 5) == pytest.approx(3 / 5 - 0.5)
