"""The Python API a reader expects: ``FitConfig()`` is what ``taichi-flow fit`` runs,
``FitResult.save`` writes a run folder that ``load_run`` opens, and ``Run.flow`` /
``Run.track`` give the fitted field's flow and tracks."""

import numpy as np
import pytest


def test_fitconfig_default_is_the_cli_default():
    from taichi_flow.app.cli import build_parser, _fit_config
    from taichi_flow.fitting.loop import FitConfig

    a = build_parser().parse_args(["fit", "REC", "--out", "RUN"])
    cli = _fit_config(a)
    api = FitConfig()
    for k in ("preset", "field", "guide", "stop", "max_points", "scale", "lr", "seed", "epochs", "patience"):
        assert getattr(api, k) == getattr(cli, k), k
    assert (api.preset, api.field, api.guide) == ("auto", "auto", "auto")


@pytest.fixture(scope="module")
def saved(small_recording, tmp_path_factory):
    import capture
    import taichi_flow
    from taichi_flow.fitting.loop import FitConfig

    seq = capture.open(small_recording).to_sequence(max_points=800)
    res = taichi_flow.fit(seq, FitConfig(preset="tabletop", field="grid", max_steps=20, progress=False, arch="cpu"))
    out = str(tmp_path_factory.mktemp("api") / "run")
    assert res.save(out) == out and res.out == out
    return res, taichi_flow.load_run(out)


def test_saved_run_gives_the_results_flow_and_tracks(saved):
    from taichi_flow.analysis.query import flow_at
    from taichi_flow.analysis.tracks import track

    res, run = saved
    T = len(res.sequence)
    assert run.num_frames == T and run.config["fit"]["field"] == "grid" and run.history["step_cost"]
    for i in (0, T - 2):
        want = flow_at(res.field, res.units, T, i, res.sequence.points[i])  # the result's own field
        np.testing.assert_allclose(run.flow(i), want, atol=1e-6)
        assert run.flow(i).shape == (len(run.sequence.points[i]), 3)
    back = run.flow(3, direction=-1)
    np.testing.assert_allclose(
        back, flow_at(res.field, res.units, T, 3, res.sequence.points[3], direction=-1), atol=1e-6
    )
    q = res.sequence.points[2][:25]
    P = run.track(q, from_frame=2, substeps=2)
    assert P.shape == (T, 25, 3)
    np.testing.assert_array_equal(P[2], q.astype(np.float32))  # the query row is the input
    np.testing.assert_allclose(P, track(res.field, res.units, T, q, 2, substeps=2), atol=1e-6)
    with pytest.raises(ValueError, match="outside"):
        run.flow(T)


def test_save_refuses_a_folder_in_use(saved, tmp_path):
    from taichi_flow.fitting.loop import FitError

    res, _ = saved
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "keep.txt").write_text("x")
    with pytest.raises(FitError, match="not empty"):
        res.save(str(tmp_path / "x"))
    assert [p.name for p in (tmp_path / "x").iterdir()] == ["keep.txt"]
