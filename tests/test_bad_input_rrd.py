"""`taichi-flow view` on a truncated or foreign .rrd: one line naming the file, exit 2, and no
output written (Rerun's own `rerun rrd verify` is the oracle of what a complete file is)."""

import os

import numpy as np
import pytest

from taichi_flow.app.cli import main
from taichi_flow.viz.recording import viewer_command

pytestmark = pytest.mark.skipif(viewer_command() is None, reason="needs the rerun binary (rerun-sdk)")


def _write_rrd(path):
    import rerun as rr

    rec = rr.RecordingStream("taichi-flow-test")
    rec.save(str(path))
    for i in range(20):
        rec.set_time("frame", sequence=i)
        rec.log("points", rr.Points3D(np.random.default_rng(i).random((500, 3))))
    rec.flush()
    rec.disconnect()
    return path


def test_truncated_and_foreign_rrd_exit_2(tmp_path, capsys):
    good = _write_rrd(tmp_path / "good.rrd")
    data = good.read_bytes()
    cut = tmp_path / "cut.rrd"
    cut.write_bytes(data[: len(data) // 2])
    foreign = tmp_path / "foreign.rrd"
    foreign.write_bytes(b"PK\x03\x04 not a recording" * 8)
    for bad, why in ((cut, "footer"), (foreign, "RRD")):
        out = tmp_path / f"out-{bad.stem}.rrd"
        assert main(["view", str(bad), "--save", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and str(bad) in err[0] and "not a complete Rerun recording" in err[0] and why in err[0]
        assert not out.exists()
    out = tmp_path / "copy.rrd"
    assert main(["view", str(good), "--save", str(out)]) == 0
    assert out.exists() and os.path.getsize(out) > 0
