"""Run folders that remember their recording, and scores that cannot lie.

A run folder keeps the absolute path and the digest of the recording it was fitted to; every
command that needs the recording (eval, flow --full-res, view --dense, export's classes) finds
it there from any folder and refuses a missing, replaced or edited one (exit 2, naming
--gt/--recording). eval, flow and export refuse NaN fields and flows instead of scoring or
writing them; eval refuses a run whose frames are spaced otherwise than the ground truth's;
ground truth is checked before the fit; bad files are one line, not a traceback; a fit shorter
than one epoch ends like any other.

In-process through ``taichi_flow.app.cli.main`` on 4-frame 96x72 recordings and 2-step fits."""

import json
import os
import shutil
import time
import warnings

import numpy as np
import pytest

from capture import synthetic
from taichi_flow.app.cli import main

FIT = ["--preset", "tabletop", "--field", "grid", "--guide", "off", "--quiet"]


def _main(*args):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return main([*map(str, args)])


def _fit(rec, out, *extra):
    return _main("fit", rec, "--out", out, "--max-steps", 2, *FIT, *extra)


@pytest.fixture(scope="module")
def recs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    a = synthetic.render(str(root / "a"), frames=4, width=96, height=72, seed=5)
    b = synthetic.render(str(root / "b"), frames=4, width=96, height=72, seed=6)
    return a, b


@pytest.fixture(scope="module")
def fitted(recs, tmp_path_factory):
    """A run fitted as `fit rec --out run` from the folder that holds both (relative paths, as a
    user types them), with flow.npz, tracks.npz, metrics.json and recording.rrd."""
    a, _ = recs
    root = tmp_path_factory.mktemp("fitted")
    shutil.copytree(a, root / "rec")
    cwd = os.getcwd()
    os.chdir(root)
    try:
        assert _fit("rec", "run") == 0
    finally:
        os.chdir(cwd)
    return str(root / "rec"), str(root / "run")


def _copy_run(run, dst):
    shutil.copytree(run, dst)
    return str(dst)


def _err(capsys):
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.startswith("taichi-flow: error:")]
    assert len(lines) == 1, err
    return lines[0]


def test_config_keeps_the_recordings_absolute_path_and_digest(fitted):
    rec, run = fitted
    doc = json.load(open(os.path.join(run, "config.json")))
    assert doc["recording"]["path"] == os.path.abspath(rec) and os.path.isabs(doc["recording"]["path"])
    assert doc["recording"]["has_gt"] is True and len(doc["recording"]["digest"]) == 64


def _point_run_at(run, path):
    """Make a copied run folder's kept recording path ``path`` (config.json and sequence.npz)."""
    from capture.sequence import Sequence

    doc = json.load(open(os.path.join(run, "config.json")))
    doc["recording"]["path"] = str(path)
    json.dump(doc, open(os.path.join(run, "config.json"), "w"))
    seq = Sequence.load(os.path.join(run, "sequence.npz"))
    seq.meta["recording"]["path"] = str(path)
    seq.save(os.path.join(run, "sequence.npz"))


def test_a_run_used_from_another_folder_uses_its_own_recording(fitted, recs, tmp_path, monkeypatch, capsys):
    """Typed as `fit rec --out run`; used from a folder whose `rec` is another recording. eval
    scored that other one (exit 0); now eval, flow --full-res and export read the fit's own
    recording: the same scores, flow images and classes as from the fit's folder."""
    rec, run = fitted
    run = _copy_run(run, tmp_path / "run")
    ref = json.load(open(os.path.join(run, "metrics.json")))["flow"]["epe"]
    monkeypatch.chdir(os.path.dirname(rec))
    assert _main("flow", run, "--full-res") == 0
    with np.load(os.path.join(run, "flow.npz")) as z:
        img_ref = z["flow_image_000001"]
    assert _main("export", run, "--out", tmp_path / "ex_ref") == 0
    elsewhere = tmp_path / "elsewhere"
    shutil.copytree(recs[1], elsewhere / "rec")
    monkeypatch.chdir(elsewhere)
    assert _main("eval", run) == 0
    assert json.load(open(os.path.join(run, "metrics.json")))["flow"]["epe"] == pytest.approx(ref, rel=1e-6)
    assert _main("flow", run, "--full-res") == 0
    with np.load(os.path.join(run, "flow.npz")) as z:
        np.testing.assert_array_equal(z["flow_image_000001"], img_ref)
    assert _main("export", run, "--out", tmp_path / "ex") == 0
    for i in range(4):
        with (
            np.load(tmp_path / "ex" / "run" / f"frame_{i:06d}.npz") as z,
            np.load(tmp_path / "ex_ref" / "run" / f"frame_{i:06d}.npz") as r,
        ):
            np.testing.assert_array_equal(z["classes"], r["classes"])
    assert _main("view", run, "--dense", 4, "--headless") == 0


def test_a_recording_replaced_by_another_is_refused(fitted, recs, tmp_path, capsys):
    """The fit's recording folder now holds another recording of the same size: eval, flow
    --full-res, view --dense and export refuse, naming --gt/--recording; nothing is rewritten."""
    rec, run = fitted
    run = _copy_run(run, tmp_path / "run")
    _point_run_at(run, tmp_path / "rec")
    shutil.copytree(recs[1], tmp_path / "rec")  # moved away and replaced by another
    flow_before = open(os.path.join(run, "flow.npz"), "rb").read()
    rrd_before = open(os.path.join(run, "recording.rrd"), "rb").read()
    capsys.readouterr()
    for cmd in (
        ["eval", run],
        ["flow", run, "--full-res"],
        ["view", run, "--dense", 4, "--headless"],
        ["export", run, "--out", tmp_path / "ex"],
    ):
        assert _main(*cmd) == 2, cmd
        line = _err(capsys)
        assert str(tmp_path / "rec") in line and ("--gt" in line or "--recording" in line), line
    assert open(os.path.join(run, "flow.npz"), "rb").read() == flow_before
    assert open(os.path.join(run, "recording.rrd"), "rb").read() == rrd_before
    assert not os.path.exists(tmp_path / "ex")
    assert _main("eval", run, "--gt", rec) == 0  # pointed at the fit's own recording


def test_a_moved_recording_is_missing_until_pointed_at(fitted, tmp_path, capsys):
    rec, run = fitted
    run = _copy_run(run, tmp_path / "run")
    moved = tmp_path / "moved"
    shutil.copytree(rec, moved)  # a copy has the same digest
    _point_run_at(run, tmp_path / "gone")  # where the recording was: nothing there now
    capsys.readouterr()
    assert _main("eval", run) == 2
    line = _err(capsys)
    assert "missing" in line and "--gt" in line
    assert _main("flow", run, "--full-res") == 2
    assert "--recording" in _err(capsys)
    assert _main("eval", run, "--gt", moved) == 0
    assert _main("flow", run, "--full-res", "--recording", moved) == 0
    with np.load(os.path.join(run, "flow.npz")) as z:
        assert "flow_image_000000" in z.files
    assert _main("export", run, "--out", tmp_path / "ex", "--recording", moved) == 0
    with np.load(tmp_path / "ex" / "run" / "frame_000000.npz") as z:
        assert "classes" in z.files


def test_eval_gt_refuses_another_or_an_edited_recording(fitted, recs, tmp_path, capsys):
    rec, run = fitted
    run = _copy_run(run, tmp_path / "run")
    capsys.readouterr()
    assert _main("eval", run, "--gt", recs[1]) == 2  # another recording of the same size (today: exit 0)
    assert "--gt" in _err(capsys)
    edited = tmp_path / "edited"
    shutil.copytree(rec, edited)
    assert _main("eval", run, "--gt", edited) == 0  # an unchanged copy is the same recording
    f = os.path.join(edited, "gt", "flow_000001.npy")
    g = np.load(f)
    g[np.isfinite(g)] += 0.001  # the ground truth edited after the fit
    np.save(f, g)
    assert _main("eval", run, "--gt", edited) == 2
    assert "edited" in _err(capsys)
    # the fit's own recording edited in place: eval without --gt refuses too
    shutil.copytree(rec, tmp_path / "rec2")
    _point_run_at(run, tmp_path / "rec2")
    assert _main("eval", run) == 0
    np.save(os.path.join(tmp_path, "rec2", "gt", "flow_000001.npy"), g)
    assert _main("eval", run) == 2
    line = _err(capsys)
    assert "changed" in line and "--gt" in line


def test_an_older_run_folder_falls_back_to_the_source_as_typed_with_a_warning(fitted, tmp_path, monkeypatch, capsys):
    rec, run = fitted
    run = _copy_run(run, tmp_path / "run")
    doc = json.load(open(os.path.join(run, "config.json")))
    del doc["recording"]
    json.dump(doc, open(os.path.join(run, "config.json"), "w"))
    from capture.sequence import Sequence

    seq = Sequence.load(os.path.join(run, "sequence.npz"))
    del seq.meta["recording"]
    seq.save(os.path.join(run, "sequence.npz"))
    monkeypatch.chdir(os.path.dirname(rec))  # the source as typed ("rec") is found from here
    capsys.readouterr()
    assert _main("eval", run) == 0
    assert "older version" in capsys.readouterr().err


def _nan_field(run):
    with np.load(os.path.join(run, "field.npz")) as z:
        d = {k: z[k] for k in z.files}
    d["params"] = np.full_like(d["params"], np.nan)
    np.savez(os.path.join(run, "field.npz"), **d)


def test_a_nan_field_is_refused_not_scored_or_written(fitted, tmp_path, monkeypatch, capsys):
    """NaN weights: eval scored EPE 0 and accuracy 1 (exit 0), flow overwrote flow.npz with NaN,
    export wrote zeros marked invalid. Now each refuses, naming field.npz, and writes nothing."""
    rec, run = fitted
    run = _copy_run(run, tmp_path / "run")
    monkeypatch.chdir(os.path.dirname(rec))  # where the fit was typed: its recording is found either way
    os.remove(os.path.join(run, "metrics.json"))
    _nan_field(run)
    flow_before = open(os.path.join(run, "flow.npz"), "rb").read()
    capsys.readouterr()
    for cmd in (["eval", run], ["flow", run], ["export", run, "--out", tmp_path / "ex"], ["track", run]):
        assert _main(*cmd) == 2, cmd
        line = _err(capsys)
        assert "field.npz" in line and "NaN" in line, line
    assert not os.path.exists(os.path.join(run, "metrics.json"))
    assert open(os.path.join(run, "flow.npz"), "rb").read() == flow_before
    assert not os.path.exists(tmp_path / "ex")


def test_export_refuses_a_flow_file_with_nan(fitted, tmp_path, capsys):
    _, run = fitted
    run = _copy_run(run, tmp_path / "run")
    with np.load(os.path.join(run, "flow.npz")) as z:
        d = {k: z[k] for k in z.files}
    d["flow_000001"] = d["flow_000001"].copy()
    d["flow_000001"][3] = np.nan
    np.savez(os.path.join(run, "flow.npz"), **d)
    capsys.readouterr()
    assert _main("export", run, "--out", tmp_path / "ex") == 2
    line = _err(capsys)
    assert "flow_000001" in line and "NaN" in line
    assert not os.path.exists(tmp_path / "ex")


def test_eval_refuses_nan_predictions_of_a_finite_field(fitted):
    """Weights that overflow float32 in the field's sums: finite parameters, infinite or NaN
    flow. The scorer refuses them instead of keeping only the finite predictions."""
    from taichi_flow.scoring.evaluate import evaluate_rgbd
    from taichi_flow.analysis.query import flow_at
    from taichi_flow.runs.run import load_run

    rec, run_dir = fitted
    run = load_run(run_dir)
    p = run.field.params.to_numpy()
    run.field.load_params(np.full_like(p, 3e38))
    f = flow_at(run.field, run.units, run.num_frames, 0, run.sequence.points[0], direction=+1)
    if np.all(np.isfinite(f)):
        pytest.skip("this field does not overflow to non-finite flow")
    with pytest.raises(ValueError, match="NaN or infinite"):
        evaluate_rgbd(run, rec, with_tracks=False)


def test_eval_refuses_a_run_fitted_to_every_second_frame(tmp_path, capsys):
    """A bag written from a 6-frame recording, fitted with --every 2: its pairs span two frames of
    the recording, whose gt/ holds one-frame flow. eval --gt RECORDING scored them against the
    one-frame flow (exit 0); now it refuses, naming the spacing."""
    pytest.importorskip("rosbags")
    import capture
    from rosbag_helpers import Source, write_bag

    rec = synthetic.render(str(tmp_path / "rec"), frames=6, width=96, height=72, seed=5)
    bag = write_bag(str(tmp_path / "r.bag"), Source(capture.open(rec)))
    run = tmp_path / "run"
    assert _fit(bag, run, "--every", 2, "--no-results") == 0
    capsys.readouterr()
    assert _main("eval", run, "--gt", rec) == 2
    line = _err(capsys)
    assert "apart" in line and "--every" in line
    assert not os.path.exists(run / "metrics.json")
    run1 = tmp_path / "run1"  # every frame: the same bag scores
    assert _fit(bag, run1, "--no-results") == 0
    assert _main("eval", run1, "--gt", rec) == 0


def test_objects_json_names_as_a_list_and_gt_checked_before_the_fit(recs, tmp_path, capsys):
    rec = tmp_path / "rec"
    shutil.copytree(recs[0], rec)
    op = rec / "gt" / "objects.json"
    doc = json.load(open(op))
    ids = sorted(int(k) for k in doc["names"])
    doc["names"] = [doc["names"].get(str(i), f"object {i}") for i in range(max(ids) + 1)]  # index = id
    json.dump(doc, open(op, "w"))
    out = tmp_path / "run"
    assert _fit(rec, out) == 0  # today: the whole fit, then AttributeError in the .rrd writer
    assert (out / "recording.rrd").exists() and (out / "metrics.json").exists()
    from capture.groundtruth import load_gt

    assert load_gt(str(rec)).object_names() == {i: n for i, n in enumerate(doc["names"])}
    doc["names"] = "box"  # neither form: refused before the fit, nothing written
    json.dump(doc, open(op, "w"))
    capsys.readouterr()
    out2 = tmp_path / "run2"
    assert _fit(rec, out2) == 2
    assert "objects.json" in _err(capsys)
    assert not out2.exists() or not os.listdir(out2)


def test_bad_ground_truth_is_found_before_the_fit(recs, tmp_path, capsys):
    rec = tmp_path / "rec"
    shutil.copytree(recs[0], rec)
    os.remove(rec / "gt" / "label_000002.npy")
    out = tmp_path / "run"
    capsys.readouterr()
    t0 = time.perf_counter()
    assert _fit(rec, out, "--max-steps", 50) == 2
    assert "label_000002.npy" in _err(capsys)
    assert not out.exists() or not os.listdir(out)
    assert time.perf_counter() - t0 < 30


def test_bad_run_files_are_one_line(fitted, tmp_path, capsys):
    """config.json = [] (flow, eval, export, view --dense), "fit": "x" (export), a cut-short
    tracks.npz (view --dense: the .rrd is left as it was): one line, exit 2, no traceback."""
    _, run = fitted
    bad = _copy_run(run, tmp_path / "list")
    open(os.path.join(bad, "config.json"), "w").write("[]")
    capsys.readouterr()
    for cmd in (
        ["flow", bad],
        ["eval", bad],
        ["export", bad, "--out", tmp_path / "ex"],
        ["view", bad, "--dense", 4, "--headless"],
    ):
        assert _main(*cmd) == 2, cmd
        assert "config.json" in _err(capsys)
    fitx = _copy_run(run, tmp_path / "fitx")
    doc = json.load(open(os.path.join(fitx, "config.json")))
    doc["fit"] = "x"
    json.dump(doc, open(os.path.join(fitx, "config.json"), "w"))
    assert _main("export", fitx, "--out", tmp_path / "ex") == 2
    assert "'fit'" in _err(capsys)
    cut = _copy_run(run, tmp_path / "cut")
    data = open(os.path.join(cut, "tracks.npz"), "rb").read()
    open(os.path.join(cut, "tracks.npz"), "wb").write(data[: len(data) // 2])
    rrd = open(os.path.join(cut, "recording.rrd"), "rb").read()
    assert _main("view", cut, "--dense", 4, "--headless") == 2
    assert "tracks.npz" in _err(capsys)
    assert open(os.path.join(cut, "recording.rrd"), "rb").read() == rrd


def test_bad_inputs_are_refused_before_work(fitted, recs, tmp_path, capsys):
    """synth 100000x100000 (149 GiB a frame) refused before allocating; meta.json fps 1e308
    refused when the recording is opened (it fitted to the end and left a sequence.npz no command
    read); a cut-short sequence .npz named as one (it was an "unknown recording file type")."""
    t0 = time.perf_counter()
    capsys.readouterr()
    assert _main("synth", tmp_path / "big", "--width", 100000, "--height", 100000) == 2
    assert "100000x100000" in _err(capsys) and time.perf_counter() - t0 < 10
    assert not (tmp_path / "big").exists() or not os.listdir(tmp_path / "big")
    rec = tmp_path / "rec"
    shutil.copytree(recs[0], rec)
    os.remove(rec / "timestamps.txt")
    meta = json.load(open(rec / "meta.json"))
    meta["fps"] = 1e308
    json.dump(meta, open(rec / "meta.json", "w"))
    assert _fit(rec, tmp_path / "run") == 2
    assert "meta.json" in _err(capsys)
    assert not (tmp_path / "run").exists() or not os.listdir(tmp_path / "run")
    _, run = fitted
    data = open(os.path.join(run, "sequence.npz"), "rb").read()
    cut = tmp_path / "cut.npz"
    cut.write_bytes(data[: len(data) // 2])
    assert _fit(cut, tmp_path / "run2") == 2
    line = _err(capsys)
    assert "truncated" in line and "unknown recording" not in line


def test_a_fit_shorter_than_one_epoch_ends_like_any_other(tmp_path, capsys):
    """8 frames, window 5: an epoch is several steps; 2 steps finish none, so history.json has
    no epoch rows. The cost image and the .rrd were a KeyError; the summary said "epoch -1, cost inf"."""
    rec = synthetic.render(str(tmp_path / "rec"), frames=8, width=96, height=72, seed=5)
    out = tmp_path / "run"
    capsys.readouterr()
    assert _fit(rec, out, "--max-steps", 1) == 0
    text = capsys.readouterr()
    assert "Traceback" not in text.err
    h = json.load(open(out / "history.json"))
    assert h["epoch_cost"] == [] and len(h["step_cost"]) == 1  # the premise: no epoch finished
    assert "epoch -1" not in text.out and "inf" not in text.out
    assert (out / "cost.png").exists() and (out / "recording.rrd").exists()
    from taichi_flow.analysis.summary import cost_image

    img = cost_image({"step_cost": [2.0, 1.5, 1.2]})  # no epoch rows at all
    assert img is not None and img.shape == (360, 640, 3)
