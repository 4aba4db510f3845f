"""``taichi-flow demo`` deletes only folders it provably made, and only with
--overwrite. The refusals happen before any rendering or fitting (no Taichi work)."""

import json
import os

import pytest

from capture import synthetic
from taichi_flow.app.cli import main
from taichi_flow.app.demo import MARKER, _mark, _not_ours


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    return synthetic.render(str(tmp_path_factory.mktemp("demo") / "src"), frames=2, width=32, height=24, seed=0)


def _copy(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return str(dst)


def _tree(path):
    return sorted(os.path.relpath(os.path.join(d, f), path) for d, _, fs in os.walk(path) for f in fs)


def test_without_overwrite_a_users_recording_is_kept(synth, tmp_path, capsys):
    rec = _copy(synth, tmp_path / "out-recording")
    open(os.path.join(rec, "notes.txt"), "w").write("mine")
    before = _tree(rec)
    assert main(["demo", "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "out-recording" in err and "--overwrite" in err and "Traceback" not in err
    assert _tree(rec) == before


def test_overwrite_refuses_a_folder_with_any_config_json(synth, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "config.json").write_text(json.dumps({"source": "/somewhere/else"}))
    (out / "thesis.tex").write_text("x")
    assert main(["demo", "--out", str(out), "--overwrite", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert str(out) in err and "not made by this demo" in err
    assert sorted(os.listdir(out)) == ["config.json", "thesis.tex"]


def test_overwrite_refuses_an_unmarked_synth_recording(synth, tmp_path, capsys):
    rec = _copy(synth, tmp_path / "out-recording")
    before = _tree(rec)
    assert main(["demo", "--out", str(tmp_path / "out"), "--overwrite", "--quiet"]) == 2
    assert "not made by this demo" in capsys.readouterr().err
    assert _tree(rec) == before


def test_provably_ours_means_marker_and_only_demo_files(synth, tmp_path):
    rec = _copy(synth, tmp_path / "out-recording")
    _mark(rec, rec)
    assert _not_ours(rec, rec, is_recording=True) is None
    assert "not made by this demo" in _not_ours(rec, str(tmp_path / "other-recording"), is_recording=True)
    open(os.path.join(rec, "notes.txt"), "w").write("mine")
    assert "notes.txt" in _not_ours(rec, rec, is_recording=True)
    run = tmp_path / "out"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"source": rec}))  # a demo fit killed before its marker
    (run / "field.npz").write_bytes(b"")
    assert _not_ours(str(run), rec, is_recording=False) is None
    assert MARKER not in os.listdir(run)
