"""Every fit option is checked before any work (finite, in range, known) and
named in its one-line error, exit code 2, nothing written. These never compile a kernel."""

import os

import pytest

from taichi_flow.app.cli import main

BAD = [
    (["--lr", "inf"], "--lr"),
    (["--lr", "nan"], "--lr"),
    (["--lr", "0"], "--lr"),
    (["--cycle-weight", "nan"], "--cycle-weight"),
    (["--cycle-weight", "-1"], "--cycle-weight"),
    (["--max-seconds", "nan"], "--max-seconds"),
    (["--max-seconds", "-5"], "--max-seconds"),
    (["--scale", "inf"], "--scale"),
    (["--seed", "-1"], "--seed"),
    (["--window", "1"], "--window"),
    (["--checkpoint-every", "0"], "--checkpoint-every"),
    (["--voxel", "-1"], "--voxel"),
    (["--voxel", "nan"], "--voxel"),
    (["--depth-range", "1.0", "0.5"], "--depth-range"),
    (["--depth-range", "0.1", "inf"], "--depth-range"),
    (["--workspace", "0", "0", "0", "1", "nan", "1"], "--workspace"),
    (["--gt", "/nonexistent/gt"], "/nonexistent/gt"),
    (["--field", "grid", "--field-option", "smooth=Infinity"], "smooth"),
    (["--field", "grid", "--field-option", "smooth=[1]"], "smooth"),
    (["--field", "grid", "--field-option", "smooth=null"], "smooth"),
    (["--field", "grid", "--field-option", "smooth=abc"], "smooth"),
    (["--field", "grid", "--field-option", "reach=abc"], "reach"),
    (["--field", "grid", "--field-option", "reach=-1"], "reach"),
    (["--field", "grid", "--field-option", "gain=0"], "gain"),
    (["--field", "grid", "--field-option", "cells=[1,nan]"], "cells"),
    (["--field", "grid", "--field-option", "cells=3"], "cells"),
    (["--field", "grid", "--field-option", "bogus=1"], "bogus"),
    (["--field", "mlp", "--field-option", "smooth=1"], "smooth"),
]


@pytest.mark.parametrize("args,needle", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_fit_option_is_named_and_nothing_is_written(small_recording, tmp_path, capsys, args, needle):
    out = tmp_path / "run"
    rc = main(["fit", small_recording, "--out", str(out), "--no-rrd", "--quiet", *args])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert needle in err, err
    assert not out.exists()


def test_points_far_from_the_origin_name_the_recording(small_recording, tmp_path, capsys):
    """§11: intrinsics with cx = -1e9 would back-project points millions of metres away; the error
    names the recording's intrinsics file and the principal point (not the grid field's cell-size
    message), when the recording is opened, before any kernel is compiled."""
    import json
    import shutil

    rec = str(tmp_path / "rec")
    shutil.copytree(small_recording, rec)
    p = os.path.join(rec, "camera_intrinsic.json")
    j = json.load(open(p))
    j["intrinsic_matrix"][6] = -1e9  # column-major: cx
    json.dump(j, open(p, "w"))
    out = tmp_path / "run"
    assert main(["fit", rec, "--out", str(out), "--field", "grid", "--max-steps", "2", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert p in err and "principal point cx=-1e+09" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_mlp_width_option_is_known_and_checked():
    from taichi_flow.fitting.loop import FitConfig

    assert FitConfig(preset="tabletop", field="mlp", field_options={"width": 64}).field_config()["width"] == 64
    with pytest.raises(ValueError, match="width"):
        FitConfig(preset="tabletop", field="mlp", field_options={"width": 0})
    with pytest.raises(ValueError, match="width"):
        FitConfig(preset="tabletop", field="mlp", field_options={"width": 2.5})
