"""Camera conventions: intrinsics in every format we read (Open3D JSON, 3x3/4x4 text, ROS
camera_info YAML, fx,fy,cx,cy), found beside the frames or given on the command line; the depth
range chosen from the recording's depth; `info`'s table; the "nothing left" error naming the
step and the option. Oracles: the matrix and depth images the tests write themselves."""

import json
import os

import cv2
import numpy as np
import pytest

import capture
from capture.errors import CaptureError, IntrinsicsError
from capture.intrinsics import _mini_yaml, load_camera_info_yaml, read_intrinsics_file, resolve_intrinsics
from capture.preprocess import depth_range_from_data
from taichi_flow.app.cli import main

from conftest import SHARED_DATA

H, W = 48, 64
K = np.array([[61.5, 0.0, 30.25], [0.0, 63.0, 22.75], [0.0, 0.0, 1.0]])
FX_FY_CX_CY = f"{K[0, 0]:g},{K[1, 1]:g},{K[0, 2]:g},{K[1, 2]:g}"


def write_k(path, fmt):
    """K written by hand in one of the formats; returns the path."""
    path = os.fspath(path)
    if fmt == "json":  # Open3D: column-major
        with open(path, "w") as f:
            json.dump({"width": W, "height": H, "intrinsic_matrix": K.T.reshape(-1).tolist()}, f)
    elif fmt == "txt3":
        np.savetxt(path, K)
    elif fmt == "txt4":  # DeepDeform / NNRT: a 4x4 with K top-left
        M = np.eye(4)
        M[:3, :3] = K
        np.savetxt(path, M)
    elif fmt == "txt4-commas":
        M = np.eye(4)
        M[:3, :3] = K
        with open(path, "w") as f:
            f.write("# camera K\n" + "\n".join(", ".join(repr(float(v)) for v in r) for r in M) + "\n")
    elif fmt == "yaml":  # ROS camera_calibration's camera_info.yaml, row-major
        with open(path, "w") as f:
            f.write(
                f"image_width: {W}\nimage_height: {H}\ncamera_name: depth\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
                f"  data: [{', '.join(repr(float(v)) for v in K.reshape(-1))}]\n"
                "distortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n"
                "  data: [0, 0, 0, 0, 0]\nrectification_matrix:\n  rows: 3\n  cols: 3\n"
                "  data: [1, 0, 0,\n         0, 1, 0,\n         0, 0, 1]\n"
            )
    return path


def write_folder(root, depths_m, *, k_name="intrinsics.txt", k_fmt="txt4", color_ext=".jpg"):
    """The common RGB-D layout: color/%06d.jpg, depth/%06d.png uint16 millimetres, K beside them."""
    os.makedirs(os.path.join(root, "color"), exist_ok=True)
    os.makedirs(os.path.join(root, "depth"), exist_ok=True)
    rng = np.random.default_rng(0)
    for i, d in enumerate(depths_m):
        cv2.imwrite(os.path.join(root, "depth", f"{300 * (i + 1):06d}.png"), np.round(d * 1000).astype(np.uint16))
        cv2.imwrite(
            os.path.join(root, "color", f"{300 * (i + 1):06d}{color_ext}"),
            rng.integers(0, 256, (H, W, 3)).astype(np.uint8),
        )
    if k_name is not None:
        write_k(os.path.join(root, k_name), k_fmt)
    return os.fspath(root)


def depth_images(lo, hi, n=2, seed=1, holes=0.1):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        d = rng.uniform(lo, hi, (H, W))
        d[rng.random((H, W)) < holes] = 0
        out.append(d)
    return out


# ---- every intrinsics format gives the same K ---------------------------------------------


@pytest.mark.parametrize(
    "fmt,name",
    [
        ("json", "cam.json"),
        ("txt3", "K.txt"),
        ("txt4", "intrinsics.txt"),
        ("txt4-commas", "intrinsics.txt"),
        ("yaml", "camera_info.yaml"),
    ],
)
def test_each_format_reads_the_matrix_written(tmp_path, fmt, name):
    p = write_k(tmp_path / name, fmt)
    intr = read_intrinsics_file(p, H, W)
    np.testing.assert_array_equal(intr.K, K)
    assert (intr.width, intr.height) == (W, H)
    assert resolve_intrinsics(p, H, W, "test") == intr
    np.testing.assert_array_equal(resolve_intrinsics(FX_FY_CX_CY, H, W, "test").K, K)


def test_camera_info_without_pyyaml_reads_the_same(tmp_path):
    p = write_k(tmp_path / "camera_info.yaml", "yaml")
    with open(p) as f:
        d = _mini_yaml(f.read(), p)
    assert d["image_width"] == W and d["image_height"] == H and d["camera_matrix"]["rows"] == 3
    np.testing.assert_array_equal(np.reshape(d["camera_matrix"]["data"], (3, 3)), K)
    assert d["rectification_matrix"]["data"] == [1, 0, 0, 0, 1, 0, 0, 0, 1]  # a list over several lines
    try:
        import yaml
    except ImportError:
        return
    with open(p) as f:
        assert yaml.safe_load(f) == d


def test_camera_info_message_dump(tmp_path):
    p = tmp_path / "info.yaml"
    p.write_text(f"height: {H}\nwidth: {W}\nk: [{', '.join(str(v) for v in K.reshape(-1))}]\n")
    np.testing.assert_array_equal(load_camera_info_yaml(p).K, K)


@pytest.mark.parametrize(
    "text,match",
    [
        ("1 2 3\n4 5 6\n", "3x3 or 4x4"),
        ("a b c\n", "numbers"),
        ("1 0 2 0\n0 1 2 0\n0 0 1 0\n0 0 1 1\n", "4x4 intrinsic matrix must be"),
    ],
)
def test_bad_text_matrix_names_the_file(tmp_path, text, match):
    p = tmp_path / "K.txt"
    p.write_text(text)
    with pytest.raises(IntrinsicsError, match=match) as e:
        read_intrinsics_file(p, H, W)
    assert str(p) in str(e.value)


def test_bad_yaml_and_bad_option(tmp_path):
    p = tmp_path / "camera_info.yaml"
    p.write_text(f"image_width: {W}\nimage_height: {H}\n")
    with pytest.raises(IntrinsicsError, match="missing camera_matrix"):
        read_intrinsics_file(p, H, W)
    with pytest.raises(IntrinsicsError, match="fx,fy,cx,cy"):
        resolve_intrinsics("1,2,3", H, W, "test")


# ---- found beside the frames ------------------------------------------------------------------


@pytest.mark.parametrize("name,fmt", [("intrinsics.txt", "txt4"), ("K.txt", "txt3"), ("camera_info.yaml", "yaml")])
def test_found_beside_the_frames(tmp_path, name, fmt):
    root = write_folder(tmp_path / "rec", depth_images(0.5, 1.2), k_name=name, k_fmt=fmt)
    rec = capture.open(root)
    np.testing.assert_array_equal(rec.intrinsics.K, K)
    assert rec.intrinsics.image_size == (H, W)  # the size from the images
    assert rec.intrinsics_source == f"found: {os.path.join(root, name)}"
    seq = rec.to_sequence(voxel_size=None)
    np.testing.assert_array_equal(seq.intrinsics, K)


def test_option_wins_over_the_file_and_depth_scale(tmp_path):
    root = write_folder(tmp_path / "rec", depth_images(0.5, 1.2))
    other = "100,100,32,24"
    rec = capture.open(root, intrinsics=other, depth_scale=2000)
    np.testing.assert_array_equal(rec.intrinsics.K, [[100, 0, 32], [0, 100, 24], [0, 0, 1]])
    assert rec.intrinsics_source.startswith("option") and rec.depth_scale_source == "option"
    raw = cv2.imread(os.path.join(root, "depth", "000300.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(rec[0].depth, raw / 2000.0, rtol=1e-6)


# ---- the command line ----------------------------------------------------------------------


def _table(out: str) -> dict:
    rows = {}
    for ln in out.splitlines()[1:]:
        parts = [p for p in ln.strip().split("  ") if p.strip()]
        rows[parts[0].strip()] = [p.strip() for p in parts[1:]]
    return rows


def test_info_table(tmp_path, capsys):
    depths = depth_images(0.5, 1.2, n=3)
    root = write_folder(tmp_path / "rec", depths)
    assert main(["info", root]) == 0
    t = _table(capsys.readouterr().out)
    assert t["frames"] == ["3"]
    assert t["image size"][0].startswith(f"{W} x {H}")
    assert t["intrinsics"] == [
        f"fx {K[0, 0]:g}, fy {K[1, 1]:g}, cx {K[0, 2]:g}, cy {K[1, 2]:g}",
        f"found: {os.path.join(root, 'intrinsics.txt')}",
    ]
    assert t["depth scale"] == ["1000 units per metre", "assumed (16-bit millimetres)"]
    assert t["fps"] == ["30", "assumed"]
    # the depth range: the sensor's 0.1 m to percentile 99.5 of the written valid depth (every 2nd
    # pixel) widened 10 %
    v = np.concatenate([np.round(d * 1000)[::2, ::2].ravel() / 1000 for d in depths])
    hi = np.percentile(v[v > 0], 99.5)
    assert t["depth range"][0] == f"0.10-{hi * 1.1:.2f} m" and t["depth range"][1].startswith("from the data")
    # without a file beside the frames: --intrinsics fx,fy,cx,cy
    os.unlink(os.path.join(root, "intrinsics.txt"))
    assert main(["info", root]) == 2
    assert "no intrinsics" in capsys.readouterr().err
    assert main(["info", root, "--intrinsics", FX_FY_CX_CY, "--depth-scale", "500"]) == 0
    t = _table(capsys.readouterr().out)
    assert t["intrinsics"][1] == f"option (fx,fy,cx,cy {FX_FY_CX_CY})"
    assert t["depth scale"] == ["500 units per metre", "option"]
    assert main(["info", root, "--intrinsics", str(tmp_path / "missing.txt")]) == 2
    assert "missing.txt: intrinsics file not found" in capsys.readouterr().err


def test_fit_with_intrinsics_option_keeps_it_for_later_commands(tmp_path, capsys):
    root = write_folder(tmp_path / "rec", depth_images(0.5, 1.2), k_name=None)
    out = str(tmp_path / "run")
    assert (
        main(
            [
                "-q",
                "fit",
                root,
                "--out",
                out,
                "--intrinsics",
                FX_FY_CX_CY,
                "--max-steps",
                "3",
                "--no-rrd",
                "--guide",
                "off",
                "--preset",
                "tabletop",
            ]
        )
        == 0
    )
    err = capsys.readouterr().err
    assert "depth range" in err and "from the data" in err
    from capture.sequence import Sequence

    seq = Sequence.load(os.path.join(out, "sequence.npz"))
    np.testing.assert_array_equal(seq.intrinsics, K)
    assert seq.meta["open_options"]["intrinsics"] == FX_FY_CX_CY
    rec = capture.open(root, **seq.meta["open_options"])  # as `flow`/`track` reopen it
    np.testing.assert_array_equal(rec.intrinsics.K, K)


# ---- the depth range from the data ---------------------------------------------------------------


def _valid_pixels(root):
    rec = capture.open(root)
    return [int(np.count_nonzero(rec[i].depth > 0)) for i in range(len(rec))]


def test_far_scene_keeps_its_points(tmp_path):
    root = write_folder(tmp_path / "far", depth_images(2.0, 4.0))
    seq = capture.open(root).to_sequence(voxel_size=None)
    assert seq.num_points == _valid_pixels(root)  # every return kept
    lo, hi = seq.meta["preprocessing"]["depth_range"]
    assert lo == 0.1 and 4.0 < hi <= 10.0 and seq.meta["preprocessing"]["depth_range_from"] == "data"
    with (
        pytest.warns(UserWarning, match="no points left"),
        pytest.raises(
            CaptureError,
            match=r"only 0 usable.*the depth range 0.1-1.6 m \(given\) removed every "
            r"point \(the depth lies at 2.*--depth-range",
        ),
    ):
        capture.open(root).to_sequence(voxel_size=None, depth_range=(0.1, 1.6))  # the old fixed range


def test_tabletop_scene_keeps_what_the_old_range_kept(tmp_path):
    root = write_folder(tmp_path / "table", depth_images(0.6, 1.3, n=4))
    rec = capture.open(root)
    new, old = rec.to_sequence(voxel_size=0.01), rec.to_sequence(voxel_size=0.01, depth_range=(0.1, 1.6))
    assert new.num_points == old.num_points == [len(p) for p in old.points]
    for a, b in zip(new.points, old.points):
        np.testing.assert_array_equal(a, b)


def test_depth_range_from_data_rule():
    rng = np.random.default_rng(3)
    d = rng.uniform(1.0, 3.0, (200, 200))
    d[0, :100] = 50.0  # a few far junk returns (0.25 %): left out
    d[1:10] = 0.0
    d[10, :100] = 0.3  # a few near returns (a hand close to the camera): kept
    (lo, hi), info = depth_range_from_data([d], stride=1)
    p = np.percentile(d[d > 0], 99.5)
    assert (lo, hi) == (0.1, round(p * 1.1, 4)) and 3.0 < hi < 50
    assert info["frames"] == 1 and info["pixels"] == int((d > 0).sum())
    (lo, hi), _ = depth_range_from_data([np.full((4, 4), 0.02)])  # outside a depth camera's range
    assert (lo, hi) == (0.1, 10.0)
    (lo, hi), info = depth_range_from_data([np.zeros((4, 4))])
    assert (lo, hi) == (0.1, 10.0) and info["pixels"] == 0


# ---- the "nothing left" error names the step and the option --------------------------------------


@pytest.mark.parametrize(
    "args,step,option",
    [
        (["--depth-range", "5", "6"], "the depth range 5-6 m (given)", "--depth-range MIN MAX"),
        (["--depth-scale", "1000000"], "is the depth scale right?", "--depth-scale"),
        (["--workspace", "5", "5", "5", "6", "6", "6"], "the workspace step", "--workspace"),
    ],
)
def test_nothing_left_names_step_and_option(tmp_path, capsys, args, step, option):
    root = write_folder(tmp_path / "rec", depth_images(0.5, 1.2))
    out = str(tmp_path / "run")
    with pytest.warns(UserWarning, match="no points left"):
        rc = main(["-q", "fit", root, "--out", out, "--preset", "tabletop", "--guide", "off", *args])
    assert rc == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("taichi-flow: error:")]
    assert len(err) == 1 and root in err[0] and step in err[0] and option in err[0]
    assert "only 0 usable frame(s) of 2" in err[0]
    assert not os.path.exists(os.path.join(out, "field.npz"))


# ---- the shared real pair (skipped without ../shared/data) ---------------------------------------

GARMENT = os.path.join(SHARED_DATA, "garment_pair_nogt")


@pytest.mark.skipif(not os.path.isdir(GARMENT), reason="needs ../shared/data/garment_pair_nogt")
def test_shared_garment_pair_opens_without_options(capsys):
    rec = capture.open(GARMENT)
    M = np.loadtxt(os.path.join(GARMENT, "intrinsics.txt"))
    np.testing.assert_array_equal(rec.intrinsics.K, M[:3, :3])
    assert len(rec) == 2 and rec.intrinsics.image_size == rec[0].depth.shape
    assert main(["info", GARMENT]) == 0
    t = _table(capsys.readouterr().out)
    assert t["intrinsics"][1].endswith("intrinsics.txt")
    lo, hi = (float(x) for x in t["depth range"][0].split()[0].split("-"))
    d = rec[0].depth
    assert lo <= np.percentile(d[d > 0], 1) and hi >= np.percentile(d[d > 0], 99)  # the person 1.5-3 m is kept


# ---- the widest truncation radius follows the motion estimate, within the scene's size ------------


def test_motion_estimate_measures_the_scene_size():
    from taichi_flow.fitting import motion

    rng = np.random.default_rng(0)
    size = np.array([1.0, 2.0, 0.5])
    frames = [rng.uniform(0, 1, (20000, 3)) * size for _ in range(3)]
    est = motion.estimate(frames)
    assert est.extent == pytest.approx(0.98 * np.linalg.norm(size), rel=0.02)  # the 1st-99th percentile box


def test_widest_radius_follows_the_motion_up_to_a_fraction_of_the_scene():
    import math
    from taichi_flow.fitting import motion
    from taichi_flow.fitting import presets

    tau, scale = 2.0, 35.0
    m = presets.PRESETS["tabletop"].motion
    kw = dict(scale=scale, tau=tau, factor=m["factor"], max_radius=m["max_radius"], min_wide=m["min_wide"])
    fast = motion.MotionEstimate(bound=0.28, median=0.01, quantile=0.999, pairs=1, extent=3.4)  # a real garment
    assert motion.choose(fast, **kw).radii[0] == pytest.approx(0.56)  # 2 x the bound: no fixed 15 cm cap
    small = motion.MotionEstimate(bound=0.28, median=0.01, quantile=0.999, pairs=1, extent=1.0)
    assert motion.choose(small, **kw).radii[0] == pytest.approx(motion.MAX_SCENE_FRACTION * 1.0)
    unknown = motion.MotionEstimate(bound=0.28, median=0.01, quantile=0.999, pairs=1)  # extent not measured
    assert motion.choose(unknown, **{**kw, "max_radius": 0.3}).radii[0] == pytest.approx(0.3)
    slow = motion.MotionEstimate(bound=0.005, median=0.002, quantile=0.999, pairs=3, extent=1.0)
    assert motion.choose(slow, **kw).radii == (pytest.approx(math.sqrt(tau) / scale),)
