"""`taichi-flow export`: the written files, read back independently (NumPy, pyarrow, Open3D, the
csv module), against the run's flow.npz and the recording's ground truth."""

import csv
import json
import os

import numpy as np
import pytest

from taichi_flow.runs import export as X
from taichi_flow.app.cli import main


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A tiny synthetic recording fitted in-process (grid field, 10 steps), with flow.npz and tracks.npz."""
    from capture import synthetic

    root = tmp_path_factory.mktemp("export")
    rec = synthetic.render(str(root / "rec"), frames=4, width=120, height=90, seed=1)
    out = str(root / "run")
    assert main(["-q", "fit", rec, "--out", out, "--field", "grid", "--max-steps", "10", "--no-results"]) == 0
    assert main(["flow", out]) == 0 and main(["track", out]) == 0  # flow.npz; tracks.npz of gt's queries
    return out, rec


def _truth(run_dir):
    """Per frame: points, flow (zeros + invalid on the last), pixels, classes, is_dynamic, from
    flow.npz and the recording's gt/ files directly."""
    out, rec = run_dir
    F = np.load(os.path.join(out, "flow.npz"))
    objects = json.load(open(os.path.join(rec, "gt", "objects.json")))
    T = sum(k.startswith("points_") for k in F.files)
    frames = []
    for i in range(T):
        p, px = F[f"points_{i:06d}"], F[f"pixels_{i:06d}"]
        last = i == T - 1
        f = np.zeros_like(p) if last else F[f"flow_{i:06d}"]
        lab = np.load(os.path.join(rec, "gt", f"label_{i:06d}.npy"))[px[:, 0], px[:, 1]]
        g = np.load(os.path.join(rec, "gt", f"flow_{i:06d}.npy"))[px[:, 0], px[:, 1]]
        dyn = np.sqrt((g.astype(np.float64) ** 2).sum(1)) * objects["fps"] >= 0.03  # tabletop: 0.03 m/s
        frames.append(dict(points=p, flow=f, valid=np.full(len(p), not last), pixels=px, classes=lab, dynamic=dyn))
    return frames, objects


def test_npz(run_dir, tmp_path):
    out = tmp_path / "x"
    assert main(["export", run_dir[0], "--format", "npz", "--out", str(out)]) == 0
    d = out / "run"
    frames, objects = _truth(run_dir)
    for i, t in enumerate(frames):
        z = np.load(d / f"frame_{i:06d}.npz")
        assert set(z.files) == {"points", "flow", "flow_is_valid", "pixels", "classes", "is_dynamic", "confidence"}
        np.testing.assert_array_equal(z["points"], t["points"])
        np.testing.assert_array_equal(z["flow"], t["flow"])
        np.testing.assert_array_equal(z["flow_is_valid"], t["valid"])
        np.testing.assert_array_equal(z["pixels"], t["pixels"])
        np.testing.assert_array_equal(z["classes"], t["classes"])
        np.testing.assert_array_equal(z["is_dynamic"], t["dynamic"])
    assert any(t["dynamic"].any() for t in frames) and not all(t["dynamic"].all() for t in frames)
    meta = json.load(open(d / "meta.json"))
    assert meta["num_frames"] == len(frames) and meta["has_ground_truth"]
    assert meta["class_names"] == {str(k): v for k, v in objects["names"].items()}
    tr, src = np.load(d / "tracks.npz"), np.load(os.path.join(run_dir[0], "tracks.npz"))
    np.testing.assert_array_equal(tr["points"], src["points"])


def test_feather(run_dir, tmp_path):
    import pyarrow.feather as pf

    out = tmp_path / "x"
    assert main(["export", run_dir[0], "--format", "feather", "--out", str(out)]) == 0
    frames, _ = _truth(run_dir)
    for i, t in enumerate(frames):
        tab = pf.read_table(str(out / "run" / f"frame_{i:06d}.feather"))
        assert tab.column_names == [
            "x",
            "y",
            "z",
            "flow_tx_m",
            "flow_ty_m",
            "flow_tz_m",
            "flow_is_valid",
            "row",
            "col",
            "classes",
            "is_dynamic",
            "confidence",
        ]
        c = {k: tab[k].to_numpy() for k in tab.column_names}
        np.testing.assert_array_equal(np.stack([c["x"], c["y"], c["z"]], 1), t["points"])
        np.testing.assert_array_equal(np.stack([c["flow_tx_m"], c["flow_ty_m"], c["flow_tz_m"]], 1), t["flow"])
        np.testing.assert_array_equal(c["flow_is_valid"], t["valid"])
        np.testing.assert_array_equal(np.stack([c["row"], c["col"]], 1), t["pixels"])
        np.testing.assert_array_equal(c["classes"], t["classes"])
        np.testing.assert_array_equal(c["is_dynamic"], t["dynamic"])
    tr = pf.read_table(str(out / "run" / "tracks.feather"))
    src = np.load(os.path.join(run_dir[0], "tracks.npz"))
    T, Q, _ = src["points"].shape
    assert tr.num_rows == T * Q
    fr, tk = tr["frame"].to_numpy(), tr["track"].to_numpy()
    np.testing.assert_array_equal(tr["x"].to_numpy(), src["points"][fr, tk, 0])
    np.testing.assert_array_equal(tr["visible"].to_numpy(), src["visible"][fr, tk])


def test_csv_and_objects(run_dir, tmp_path):
    out = tmp_path / "x"
    assert main(["export", run_dir[0], "--format", "csv", "--out", str(out)]) == 0
    frames, objects = _truth(run_dir)
    rows = list(csv.DictReader(open(out / "run" / "flow.csv")))
    assert list(rows[0]) == [
        "frame",
        "point",
        "x",
        "y",
        "z",
        "flow_tx_m",
        "flow_ty_m",
        "flow_tz_m",
        "flow_is_valid",
        "row",
        "col",
        "classes",
        "is_dynamic",
        "confidence",
    ]
    assert len(rows) == sum(len(t["points"]) for t in frames)
    for r in rows[::37]:
        t, j = frames[int(r["frame"])], int(r["point"])
        np.testing.assert_allclose([float(r[k]) for k in ("x", "y", "z")], t["points"][j], rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(
            [float(r[k]) for k in ("flow_tx_m", "flow_ty_m", "flow_tz_m")], t["flow"][j], rtol=1e-5, atol=1e-7
        )
        assert int(r["flow_is_valid"]) == t["valid"][j] and int(r["classes"]) == t["classes"][j]
        assert int(r["is_dynamic"]) == t["dynamic"][j] and (int(r["row"]), int(r["col"])) == tuple(t["pixels"][j])
    # one file per object with exactly its rows
    ids = np.concatenate([t["classes"] for t in frames])
    files = sorted(os.listdir(out / "run" / "objects"))
    assert files == sorted(f"{c}-{objects['names'][str(c)]}.csv" for c in np.unique(ids))
    for fn in files:
        cid = int(fn.split("-")[0])
        sub = list(csv.DictReader(open(out / "run" / "objects" / fn)))
        assert len(sub) == int((ids == cid).sum()) and all(int(r["classes"]) == cid for r in sub)
    trows = list(csv.DictReader(open(out / "run" / "tracks.csv")))
    src = np.load(os.path.join(run_dir[0], "tracks.npz"))
    assert len(trows) == src["points"].shape[0] * src["points"].shape[1]


def test_ply(run_dir, tmp_path):
    import open3d as o3d

    out = tmp_path / "x"
    assert main(["export", run_dir[0], "--format", "ply", "--out", str(out)]) == 0
    frames, _ = _truth(run_dir)
    for i, t in enumerate(frames):
        path = str(out / "run" / f"flow_{i:06d}.ply")
        pc = o3d.io.read_point_cloud(path)
        np.testing.assert_allclose(np.asarray(pc.points), t["points"], rtol=0, atol=1e-6)
        # the extra properties, parsed from the header and the binary body with NumPy
        raw = open(path, "rb").read()
        head, body = raw.split(b"end_header\n", 1)
        props = [ln.split()[1:] for ln in head.decode().splitlines() if ln.startswith("property")]
        dt = np.dtype([(n, {"float": "<f4", "uchar": "u1"}[ty]) for ty, n in props])
        a = np.frombuffer(body, dt)
        assert len(a) == len(t["points"])
        fl = np.stack([a["flow_tx_m"], a["flow_ty_m"], a["flow_tz_m"]], 1)
        np.testing.assert_array_equal(fl, t["flow"])
        np.testing.assert_allclose(a["speed_m"], np.linalg.norm(t["flow"], axis=1), rtol=1e-6)
        np.testing.assert_array_equal(a["flow_is_valid"].astype(bool), t["valid"])
    T = len(frames)
    assert all((out / "run" / f"tracks_{i:06d}.ply").exists() for i in range(T))


def test_tapvid3d_has_the_track_confidence_and_min_confidence_drops_its_steps(run_dir, tmp_path, capsys):
    """tapvid3d.npz's ``confidence`` is tracks.npz's, beside ``visibility``; with
    ``--min-confidence C`` the visible steps below C are not visible any more (their positions
    stay) and meta.json says C and how many went; a tracks.npz without a confidence is refused
    with --min-confidence, exported without one otherwise."""
    import shutil

    with np.load(os.path.join(run_dir[0], "tracks.npz")) as t:
        points, visible, conf = t["points"], t["visible"], t["confidence"]
    T, Q, _ = points.shape
    assert main(["export", run_dir[0], "--format", "tapvid3d", "--out", str(tmp_path / "a")]) == 0
    with np.load(tmp_path / "a" / "run" / "tapvid3d.npz", allow_pickle=True) as z:
        assert z["confidence"].dtype == np.float32 and z["confidence"].shape == (T, Q)
        np.testing.assert_array_equal(z["confidence"], conf)
        np.testing.assert_array_equal(z["visibility"], visible)
    later = visible & (conf < 1)  # the visible steps after (or before) the query frame
    cut = float(np.median(conf[later]))
    want = visible & (conf >= cut)
    assert 0 < want.sum() < visible.sum()
    assert (
        main(["export", run_dir[0], "--format", "tapvid3d", "--out", str(tmp_path / "b"), "--min-confidence", str(cut)])
        == 0
    )
    with np.load(tmp_path / "b" / "run" / "tapvid3d.npz", allow_pickle=True) as z:
        np.testing.assert_array_equal(z["visibility"], want)
        np.testing.assert_array_equal(z["tracks_XYZ"], points)  # the positions stay
        np.testing.assert_array_equal(z["confidence"], conf)
    meta = json.load(open(tmp_path / "b" / "run" / "meta.json"))
    assert meta["min_confidence"] == cut and meta["dropped_visible_steps"] == int(visible.sum() - want.sum())
    assert "confidence" in meta["columns"]
    # a tracks.npz written before the confidence
    old = tmp_path / "old"
    shutil.copytree(run_dir[0], old)
    with np.load(old / "tracks.npz") as t:
        np.savez(old / "tracks.npz", **{k: t[k] for k in t.files if k not in ("confidence", "occluded")})
    assert (
        main(["export", str(old), "--format", "tapvid3d", "--out", str(tmp_path / "c"), "--min-confidence", "0.5"]) == 2
    )
    err = capsys.readouterr().err
    assert "tracks.npz: has no confidence for --min-confidence" in err and "Traceback" not in err
    assert not (tmp_path / "c" / "old").exists()
    assert main(["export", str(old), "--format", "tapvid3d", "--out", str(tmp_path / "d")]) == 0
    with np.load(tmp_path / "d" / "old" / "tapvid3d.npz", allow_pickle=True) as z:
        assert "confidence" not in z.files
        np.testing.assert_array_equal(z["visibility"], visible)


def test_bad_input_and_no_half_written_output(run_dir, tmp_path, capsys):
    assert main(["export", str(tmp_path / "nope"), "--out", str(tmp_path / "x")]) == 2
    assert "nope: no such run folder" in capsys.readouterr().err
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(run_dir[0], broken)
    os.unlink(broken / "flow.npz")
    assert main(["export", str(broken), "--out", str(tmp_path / "y")]) == 2
    err = capsys.readouterr().err
    assert "flow.npz: missing" in err and "Traceback" not in err
    y = tmp_path / "y"
    assert not (y / "broken").exists() and not (y.exists() and [p for p in os.listdir(y) if p.startswith(".tmp")])
    (tmp_path / "z" / "run").mkdir(parents=True)
    (tmp_path / "z" / "run" / "old.txt").write_text("x")
    assert main(["export", run_dir[0], "--out", str(tmp_path / "z")]) == 2  # a taken name: said, not piled up
    err = capsys.readouterr().err
    assert "run: exists; pass --overwrite" in err and "Traceback" not in err
    assert os.listdir(tmp_path / "z") == ["run"] and os.listdir(tmp_path / "z" / "run") == ["old.txt"]
    assert main(["export", run_dir[0], "--out", str(tmp_path / "z"), "--overwrite"]) == 0  # replaced
    assert sorted(os.listdir(tmp_path / "z")) == ["run"]
    assert (tmp_path / "z" / "run" / "frame_000000.npz").exists() and not (tmp_path / "z" / "run" / "old.txt").exists()


def test_label_convention_flow_against_homogeneous_transforms():
    """Points and flow in the common frame or in ego_i axes give the same AV2-convention flow:
    p + flow is where the point is at sweep i+1, in sweep i+1's ego frame."""
    rng = np.random.default_rng(0)

    def pose(a, t):
        c, s = np.cos(a), np.sin(a)
        P = np.eye(4)
        P[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        P[:3, 3] = t
        return P

    P, Q = pose(0.3, [1.0, 2.0, 0.1]), pose(0.35, [2.0, 2.5, 0.1])
    p = rng.normal(size=(50, 3)) * 10  # ego_i
    d = rng.normal(size=(50, 3)) * 0.5  # true displacement, common axes
    d[:10] = 0  # static points
    hom = lambda M, x: (np.c_[x, np.ones(len(x))] @ M.T)[:, :3]
    c = hom(P, p)
    want = hom(np.linalg.inv(Q), c + d) - p
    p1, f1 = X.label_convention_flow(c, d, P, Q, points_in_common=True)
    np.testing.assert_allclose(p1, p, atol=1e-4)
    np.testing.assert_allclose(f1, want, atol=1e-4)
    p2, f2 = X.label_convention_flow(p, d @ P[:3, :3], P, Q, points_in_common=False)  # flow in ego_i axes
    np.testing.assert_allclose(f2, want, atol=1e-4)
    # a static point's flow is the ego motion's: ego1_SE3_ego0 p - p
    np.testing.assert_allclose(f1[:10], hom(np.linalg.inv(Q) @ P, p[:10]) - p[:10], atol=1e-4)
