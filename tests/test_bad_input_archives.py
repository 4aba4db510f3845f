"""A corrupt member inside a run folder's archives (a CRC error, a missing member,
num_frames beyond the stored frames, a negative frame_offset, a wrong-shaped checkpoint array)
is one line naming the file, exit code 2, never a traceback."""

import json
import os
import shutil
import warnings
import zipfile

import numpy as np
import pytest

from capture.sequence import Sequence, SequenceError
from taichi_flow.app.cli import main


def _rewrite(path, edit):
    """Rewrite an .npz with ``edit(dict of members)`` applied (np.savez, uncompressed)."""
    with np.load(path, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    edit(d)
    np.savez(path, **d)


def _flip_member_byte(path, member):
    """Flip one data byte of ``member`` in place: its CRC no longer matches."""
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo(member)
    with open(path, "r+b") as f:
        f.seek(info.header_offset + 26)
        n, m = np.frombuffer(f.read(4), "<u2")
        pos = info.header_offset + 30 + int(n) + int(m) + info.file_size - 1
        f.seek(pos)
        b = f.read(1)
        f.seek(pos)
        f.write(bytes([b[0] ^ 0xFF]))


@pytest.fixture
def seq_file(tmp_path):
    rng = np.random.default_rng(0)
    s = Sequence(
        points=[rng.normal(size=(50, 3)).astype(np.float32) for _ in range(3)],
        times=[0.0, 0.1, 0.2],
        meta={"frame_indices": [0, 1, 2]},
    )
    p = str(tmp_path / "sequence.npz")
    s.save(p)
    return p


def _header(d, **kw):
    h = json.loads(str(d["header"]))
    for k, v in kw.items():
        if k == "meta":
            h["meta"].update(v)
        else:
            h[k] = v
    d["header"] = np.array(json.dumps(h))


CASES = {
    "crc": lambda p: _flip_member_byte(p, "points_000001.npy"),
    "missing member": lambda p: _rewrite(p, lambda d: d.pop("points_000002")),
    "num_frames beyond": lambda p: _rewrite(p, lambda d: _header(d, num_frames=5)),
    "num_frames not int": lambda p: _rewrite(p, lambda d: _header(d, num_frames="3")),
    "negative frame_offset": lambda p: _rewrite(p, lambda d: _header(d, meta={"frame_offset": -1})),
    "short frame_indices": lambda p: _rewrite(p, lambda d: _header(d, meta={"frame_indices": [0]})),
    "no header": lambda p: _rewrite(p, lambda d: d.pop("header")),
}


@pytest.mark.parametrize("case", list(CASES))
def test_corrupt_sequence_file_is_named(seq_file, case):
    Sequence.load(seq_file)  # the intact file reads
    CASES[case](seq_file)
    with pytest.raises(SequenceError) as e:
        Sequence.load(seq_file)
    assert str(e.value).startswith(seq_file + ":"), e.value


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from capture import synthetic

    root = tmp_path_factory.mktemp("arch")
    rec = synthetic.render(str(root / "rec"), frames=4, width=96, height=72, seed=4)
    out = str(root / "run")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main(["fit", rec, "--out", out, "--field", "grid", "--max-steps", "2", "--no-results", "--quiet"]) == 0
    return rec, out


CKPT = {
    "crc": lambda p: _flip_member_byte(p, "adam_v.npy"),
    "missing member": lambda p: _rewrite(p, lambda d: d.pop("adam_m")),
    "wrong shape": lambda p: _rewrite(p, lambda d: d.__setitem__("params", d["params"][:-1])),
    "bad state": lambda p: _rewrite(
        p, lambda d: d.__setitem__("state", np.array(json.dumps({**json.loads(str(d["state"])), "step": -1})))
    ),
}


@pytest.mark.parametrize("case", list(CKPT))
def test_corrupt_checkpoint_is_named(run, tmp_path, capsys, case):
    rec, out = run
    mine = str(tmp_path / "run")
    shutil.copytree(out, mine)
    CKPT[case](os.path.join(mine, "checkpoint.npz"))
    capsys.readouterr()
    rc = main(["fit", rec, "--out", mine, "--field", "grid", "--max-steps", "4", "--resume", "--no-results", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err and os.path.join(mine, "checkpoint.npz") in err, err


@pytest.mark.parametrize("case", ["crc", "num_frames beyond"])
def test_flow_on_a_corrupt_sequence_npz(run, tmp_path, capsys, case):
    _, out = run
    mine = str(tmp_path / "run")
    shutil.copytree(out, mine)
    CASES[case](os.path.join(mine, "sequence.npz"))
    capsys.readouterr()
    assert main(["flow", mine]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and os.path.join(mine, "sequence.npz") in err, err
