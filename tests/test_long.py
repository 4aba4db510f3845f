"""Long recordings in bounded memory: the point cap applied while reading,
flow.npz written frame by frame, the checkpoint removed after a complete fit, and a chunked fit
from the command line through every output."""

import json
import os

import numpy as np
import pytest


@pytest.fixture(scope="module")
def rec8(tmp_path_factory):
    from capture import synthetic

    path = str(tmp_path_factory.mktemp("rec") / "rec8")
    synthetic.render(path, frames=8, width=160, height=120, fps=15.0, seed=2, objects=("box", "ball"))
    return path


def test_cap_while_reading_is_the_fits_own_subset(rec8):
    """pipeline.open_input(fit_cap=N) keeps exactly the points the fit's cap_points would keep
    from the uncapped Sequence (same seeded subset per frame), so the fitted points are unchanged."""
    from taichi_flow.app import pipeline
    from taichi_flow.fitting.loop import cap_points

    full, _ = pipeline.open_input(rec8, seed=3)
    early, _ = pipeline.open_input(rec8, seed=3, fit_cap=500)
    late = cap_points(full, 500, 3)
    assert early.num_points == late.num_points == [500] * 8
    for a, b, pa, pb, ca, cb in zip(early.points, late.points, early.pixels, late.pixels, early.colors, late.colors):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(pa, pb)
        np.testing.assert_array_equal(ca, cb)
    assert cap_points(early, 500, 3) is early  # nothing left for the fit to cap


def test_streamed_flow_file_equals_savez_of_the_dict(tmp_path):
    """write_flow_stream reads back (np.load) exactly as np.savez of the same arrays."""
    from taichi_flow.analysis.query import write_flow, write_flow_stream

    rng = np.random.default_rng(0)
    arrays = {}
    for i in range(3):
        arrays[f"points_{i:06d}"] = rng.normal(size=(50 + i, 3)).astype(np.float32)
        arrays[f"pixels_{i:06d}"] = rng.integers(0, 100, size=(50 + i, 2)).astype(np.int64)  # written as int32
        arrays[f"flow_image_{i:06d}"] = rng.normal(size=(12, 16, 3))  # float64, written as float32
    write_flow(str(tmp_path / "a.npz"), arrays)
    assert write_flow_stream(str(tmp_path / "b.npz"), iter(arrays.items())) == 9
    with np.load(tmp_path / "a.npz") as a, np.load(tmp_path / "b.npz") as b:
        assert sorted(a.files) == sorted(b.files)
        for k in a.files:
            assert a[k].dtype == b[k].dtype and a[k].dtype in (np.float32, np.int32)
            np.testing.assert_array_equal(a[k], b[k])
    with pytest.raises(ValueError, match="empty"):
        write_flow_stream(str(tmp_path / "c.npz"), iter(()))
    assert not os.path.exists(tmp_path / "c.npz") and not [n for n in os.listdir(tmp_path) if n.startswith(".tmp")]


def test_checkpoint_removed_after_a_complete_fit_kept_after_a_budget(rec8, tmp_path):
    import capture
    from taichi_flow.fitting.loop import FitConfig, fit

    seq = capture.open(rec8).to_sequence(max_points=200)
    base = dict(preset="tabletop", field="grid", progress=False, arch="cpu", max_points=200)
    done = fit(seq, FitConfig(epochs=2, **base), out=str(tmp_path / "done"))
    assert done.stop_reason == "epochs"
    assert not os.path.exists(tmp_path / "done" / "checkpoint.npz")
    assert os.path.exists(tmp_path / "done" / "field.npz")
    budget = fit(seq, FitConfig(max_steps=3, **base), out=str(tmp_path / "budget"))
    assert budget.stop_reason == "max_steps" and os.path.exists(tmp_path / "budget" / "checkpoint.npz")


def test_chunked_fit_from_the_command_line(rec8, tmp_path, capsys):
    """fit --chunk 5 --overlap 2 on 8 frames: two chunks, every output written, the flow of each
    frame from its owner, `flow` and `eval` work on the run, each chunk's field loaded once per
    frame-ordered pass."""
    from taichi_flow.app import cli
    from taichi_flow.runs.run import load_run
    from taichi_flow.units import time_feature

    run = str(tmp_path / "run")
    assert (
        cli.main(
            [
                "fit",
                rec8,
                "--out",
                run,
                "--field",
                "grid",
                "--max-steps",
                "6",
                "--max-points",
                "300",
                "--chunk",
                "5",
                "--overlap",
                "2",
                "-q",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "2 chunks" in out
    for name in (
        "chunks.json",
        "sequence.npz",
        "config.json",
        "history.json",
        "flow.npz",
        "tracks.npz",
        "metrics.json",
        "recording.rrd",
    ):
        assert os.path.exists(os.path.join(run, name)), name
    assert not os.path.exists(os.path.join(run, "field.npz"))
    doc = json.load(open(os.path.join(run, "chunks.json")))
    assert [(c["start"], c["stop"], c["owned"]) for c in doc["chunks"]] == [(0, 5, [0, 4]), (3, 8, [4, 8])]
    r = load_run(run)
    with np.load(os.path.join(run, "flow.npz")) as z:
        for i in (3, 4):  # frame 3 from chunk 0, frame 4 from chunk 1
            c = 0 if i < 4 else 1
            f_c = r.field.chunk_field(c)
            s, e = doc["chunks"][c]["start"], doc["chunks"][c]["stop"]
            want = r.units.flow_to_metres(
                f_c.evaluate(r.units.to_model(z[f"points_{i:06d}"]), time_feature(i - s, e - s), +1.0)
            )
            np.testing.assert_allclose(z[f"flow_{i:06d}"], want, rtol=1e-5, atol=1e-7)
    r2 = load_run(run)
    from taichi_flow.analysis.query import sequence_flow

    sequence_flow(r2.field, r2.units, r2.sequence, poses=False)
    assert r2.field.loads == 2  # frame by frame: each chunk's field loaded once
    assert cli.main(["flow", run]) == 0
    assert cli.main(["eval", run]) == 0
    m = json.load(open(os.path.join(run, "metrics.json")))
    assert "flow" in m
