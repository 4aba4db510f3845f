"""The renderer's Kinect-class sensor model and its room scenes (garment, body).

Oracles: the sensor model's documented formulas (sigma(z) = axial_mm (z / 1 m)^2, disparity
grid f b / z), a clean render of the same scene (noise = 0: exact depth, nothing dropped) read
back with cv2, the pinhole projection done here from camera_intrinsic.json, and the files the
default tabletop render writes, compared with a render that names the defaults explicitly.
"""

import hashlib
import json
import os

import cv2
import numpy as np
import pytest

from capture import synthetic
from capture.sensor_noise import CODES
from gt_helpers import depth_m as _depth_m, gt_array as _gt, intrinsics_K as _K


def _ids(path):
    names = json.load(open(os.path.join(path, "gt", "objects.json")))["names"]
    return {v: int(k) for k, v in names.items()}


# artefacts off, so that one effect can be looked at alone
QUIET = dict(lateral_px=0, flying=0, edge_drop=0, grazing_cos=0, shadow=0, border_px=[0, 0, 0, 0])
G = dict(scene="garment", width=200, height=150, queries=32)


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    return synthetic.render(tmp_path_factory.mktemp("g") / "clean", noise=0.0, **G)


def test_axial_noise_std_follows_the_model(tmp_path, clean):
    axial = 2.0
    # white noise: the std in each depth band is the model's
    rec = synthetic.render(tmp_path / "n", seed=3, sensor_options={**QUIET, "axial_mm": axial, "correlated": 0.0}, **G)
    for i in range(2):
        z0, z = _depth_m(clean, i), _depth_m(rec, i)
        code = _gt(rec, "sensor", i)
        ok = (z0 > 0) & (z > 0) & (code == 0)
        assert ok.mean() > 0.9
        r = (z - z0)[ok]
        sigma = axial * 1e-3 * z0[ok] ** 2
        assert abs(np.mean(r / sigma)) < 0.05
        seen = 0
        for lo, hi in ((1.5, 2.1), (2.1, 2.9), (2.9, 3.6)):
            m = (z0[ok] >= lo) & (z0[ok] < hi)
            if m.sum() < 1000:
                continue
            seen += 1
            # within 8 % of the model (plus the PNG's 1 mm rounding)
            expect = np.sqrt(np.mean(sigma[m] ** 2) + 1e-6 / 12)
            assert abs(r[m].std() / expect - 1) < 0.08, (lo, hi, r[m].std(), expect)
        assert seen >= 2
    near = (z - z0)[ok & (z0 < 2.1)].std()
    far = (z - z0)[ok & (z0 > 3.0)].std()
    assert far > 2.0 * near  # the noise grows with depth
    assert abs(_lag1(np.where(ok, z - z0, np.nan))) < 0.1  # white when correlated = 0
    # the default: 90 % of the variance correlated over a few pixels, the same overall size
    cor = synthetic.render(tmp_path / "c", seed=3, sensor_options={**QUIET, "axial_mm": axial}, **G)
    z0, z = _depth_m(clean, 0), _depth_m(cor, 0)
    ok = (z0 > 0) & (z > 0)
    e = np.where(ok, (z - z0) / (axial * 1e-3 * z0**2), np.nan)
    assert abs(np.nanstd(e) - 1) < 0.25
    assert _lag1(e) > 0.6


def _lag1(img):
    """Correlation of horizontally adjacent pixels (NaN = none)."""
    a, b = img[:, 1:].ravel(), img[:, :-1].ravel()
    k = np.isfinite(a) & np.isfinite(b)
    return np.corrcoef(a[k], b[k])[0, 1]


def test_disparity_quantisation_puts_depth_on_the_disparity_grid(tmp_path):
    step, b = 0.125, 0.075
    rec = synthetic.render(tmp_path / "q", seed=1, sensor_options={**QUIET, "disparity_step": step}, **G)
    fb = _K(rec)[0, 0] * b
    z = _depth_m(rec, 0)
    code = _gt(rec, "sensor", 0)
    d = fb / z[(z > 0) & (code == 0)] / step
    # off the grid only by the PNG's 1 mm rounding (< 0.05 of a step at these depths)
    assert np.abs(d - np.rint(d)).max() < 0.05
    assert len(np.unique(np.rint(d))) > 20


def test_flying_pixels_only_at_depth_edges_and_between_the_surfaces(tmp_path, clean):
    opts = {**QUIET, "flying": 1.0, "axial_mm": 0.0}
    rec = synthetic.render(tmp_path / "f", seed=2, sensor_options=opts, **G)
    jump = 0.04  # the model's default edge_jump_m
    for i in range(2):
        z0 = _depth_m(clean, i)
        z = _depth_m(rec, i)
        code = _gt(rec, "sensor", i)
        fly = code == 1
        assert fly.sum() > 50
        zz = np.where(z0 > 0, z0, 1e3)
        pad = np.pad(zz, 1, mode="edge")
        nb = np.stack([pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:]])
        at_edge = (np.abs(nb - zz[None]) > jump).any(0)
        assert at_edge[fly].all()
        # the blended depth lies between its own clean depth and a neighbour's (1 mm rounding)
        lo = np.minimum(zz, np.where(nb < 1e3, nb, np.inf).min(0))
        hi = np.maximum(zz, np.where(nb < 1e3, nb, -np.inf).max(0))
        assert (z[fly] >= lo[fly] - 0.001).all() and (z[fly] <= hi[fly] + 0.001).all()
        inside = (z[fly] > lo[fly] + 0.01) & (z[fly] < hi[fly] - 0.01)
        assert inside.mean() > 0.8  # in mid-air, not on either surface
        # their ground truth is a surface's: a label, a finite flow
        assert (_gt(rec, "label", i)[fly] >= 0).all()
        assert np.isfinite(_gt(rec, "flow", i)[fly]).all()
    # away from edges nothing flies, and with flying = 0 nothing does at all
    quiet = synthetic.render(tmp_path / "nf", seed=2, sensor_options={**QUIET, "axial_mm": 0.0}, **G)
    assert not (_gt(quiet, "sensor", 0) == 1).any()


@pytest.mark.parametrize("holes", [0.0, 0.1, 0.25])
def test_hole_fraction_as_configured(tmp_path, holes):
    rec = synthetic.render(tmp_path / "h", seed=4, holes=holes, sensor_options=QUIET, **G)
    for i in range(2):
        code, z = _gt(rec, "sensor", i), _depth_m(rec, i)
        blob = np.mean(code == 6)
        # discs are drawn until they cover the fraction; the last one adds at most one disc
        # (radius <= 8 % of the width)
        max_disc = np.pi * (0.08 * G["width"]) ** 2 / (G["width"] * G["height"])
        assert holes <= blob <= holes + max_disc + 1e-9
        assert set(np.unique(code)) <= set(CODES)
        lost = code >= 2
        assert (z[lost] == 0).all() and (z[~lost] > 0).all()
        assert (_gt(rec, "label", i)[lost] == -1).all()
        assert np.isnan(_gt(rec, "flow", i)[lost]).all()


def test_default_kinect_artefacts_present_and_plausible(tmp_path):
    rec = synthetic.render(tmp_path / "k", seed=5, **G)
    code = np.concatenate([_gt(rec, "sensor", i).ravel() for i in range(2)])
    frac = {k: np.mean(code == k) for k in CODES}
    assert frac[0] > 0.85  # most pixels measured
    assert 0.02 < 1 - frac[0] - frac[1] < 0.15  # a few % without a return
    assert frac[1] > 0 and frac[2] > 0 and frac[7] > 0  # flying pixels, shadows, the border
    assert frac[5] > 0  # the dark bench's patches


def _bilinear(img, u, v):
    h, w = img.shape[:2]
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    a, b = (u - u0)[:, None], (v - v0)[:, None]
    u0, v0 = np.clip(u0, 0, w - 2), np.clip(v0, 0, h - 2)
    return (
        (1 - a) * (1 - b) * img[v0, u0]
        + a * (1 - b) * img[v0, u0 + 1]
        + (1 - a) * b * img[v0 + 1, u0]
        + a * b * img[v0 + 1, u0 + 1]
    )


def test_colour_texture_moves_with_the_surface(tmp_path):
    rec = synthetic.render(tmp_path / "c", scene="garment", width=320, height=240, noise=0.0, queries=32)
    K = _K(rec)
    c0 = cv2.imread(os.path.join(rec, "color", "000000.png")).astype(float)
    c1 = cv2.imread(os.path.join(rec, "color", "000001.png")).astype(float)
    z0, z1 = _depth_m(rec, 0), _depth_m(rec, 1)
    flow, lab = _gt(rec, "flow", 0), _gt(rec, "label", 0)
    gid = _ids(rec)["garment"]
    r, c = np.nonzero((lab == gid) & (z0 > 0))
    zz = z0[r, c]
    p = np.stack([(c - K[0, 2]) * zz / K[0, 0], (r - K[1, 2]) * zz / K[1, 1], zz], 1) + flow[r, c]
    u, v = K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2], K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]
    inside = (u >= 1) & (u < 318) & (v >= 1) & (v < 238)
    ui, vi = np.rint(u).astype(int).clip(0, 319), np.rint(v).astype(int).clip(0, 239)
    # visible at frame 1: the moved point is (within 2 cm) the surface frame 1 sees there
    seen = inside & (np.abs(z1[vi, ui] - p[:, 2]) < 0.02) & (_gt(rec, "label", 1)[vi, ui] == gid)
    assert seen.sum() > 1000
    warped = np.abs(_bilinear(c1, u[seen], v[seen]) - c0[r[seen], c[seen]]).mean()
    identity = np.abs(c1[r[seen], c[seen]] - c0[r[seen], c[seen]]).mean()
    # the print is there to be tracked: strong contrast, and it follows the cloth (only the
    # shading changes as the cloth turns)
    assert c0[r, c].std() > 10
    assert warped < 0.5 * identity, (warped, identity)


def test_garment_scene_motion_ranges_and_occluding_hand(tmp_path, clean):
    ids = _ids(clean)
    assert {"garment", "hands", "wall", "floor"} <= set(ids)
    meta = json.load(open(os.path.join(clean, "meta.json")))["synthetic"]
    assert meta["scene"] == "garment" and meta["frames"] == 2 and meta["color"]
    for i in range(2):
        lab, f, z = _gt(clean, "label", i), _gt(clean, "flow", i), _depth_m(clean, i)
        g = lab == ids["garment"]
        mag = np.linalg.norm(f[g], axis=1)
        assert 0.18 <= mag.mean() <= 0.35 and mag.max() <= 0.50  # ~23 cm between the frames
        assert z[g].min() > 0.9 and z[z > 0].max() < 4.0
        hand = lab == ids["hands"]
        assert np.linalg.norm(f[hand], axis=1).mean() > 0.2  # the hands move, with their own label
        # a forearm crosses the cloth: hand pixels with cloth pixels left and right on the row
        crossing = 0
        for row in range(lab.shape[0]):
            hc = np.flatnonzero(hand[row])
            gc = np.flatnonzero(g[row])
            if len(hc) and len(gc):
                crossing += int(((gc[:, None] < hc[None]).any(0) & (gc[:, None] > hc[None]).any(0)).sum())
        assert crossing > 20
        static = np.isin(lab, [ids[n] for n in ("wall", "floor", "bench", "stand")])
        assert np.abs(f[static]).max() == 0


def test_body_scene_depth_only_and_tracks_consistent_with_flow(tmp_path):
    rec = synthetic.render(tmp_path / "b", scene="body", width=300, height=250, noise=0.0, queries=128)
    assert not os.path.exists(os.path.join(rec, "color"))
    meta = json.load(open(os.path.join(rec, "meta.json")))["synthetic"]
    assert meta["frames"] == 5 and not meta["color"]
    ids = _ids(rec)
    K = _K(rec)
    tr = np.load(os.path.join(rec, "gt", "tracks.npz"))
    P, vis, tl = tr["points"], tr["visible"], tr["label"]
    body = tl == ids["body"]
    assert body.mean() > 0.7
    step = np.linalg.norm(np.diff(P[:, body], axis=0), axis=2)
    assert 0.08 < step.mean() < 0.18  # ~13 cm/frame
    errs = []
    for i in range(4):
        lab, f, z = _gt(rec, "label", i), _gt(rec, "flow", i), _depth_m(rec, i)
        assert 2.2 < z[z > 0].min() and z[z > 0].max() < 4.0  # 2.3-3.9 m from the camera
        m = vis[i] & body
        p = P[i, m]
        u = np.rint(K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2]).astype(int)
        v = np.rint(K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]).astype(int)
        ok = (lab[v, u] == ids["body"]) & (np.abs(z[v, u] - p[:, 2]) < 0.01)
        assert ok.mean() > 0.8
        # the flow at the track's pixel is the track's own step (the pixel's surface point is
        # within half a pixel of the track's)
        errs.append(np.linalg.norm(f[v[ok], u[ok]] - (P[i + 1, m] - P[i, m])[ok], axis=1))
    e = np.concatenate(errs)
    assert np.median(e) < 0.005 and np.quantile(e, 0.95) < 0.02


def test_depth_only_render_of_a_colour_scene(tmp_path):
    """color=False: the same frames (depth, ground truth) without color/, as a depth-only sensor
    records them, and read without colour; meta.json says so."""
    import capture

    kw = dict(scene="garment", width=96, height=72, queries=16, seed=3)
    a = synthetic.render(tmp_path / "rgbd", **kw)
    d = synthetic.render(tmp_path / "depth", color=False, **kw)
    assert os.path.isdir(os.path.join(a, "color")) and not os.path.exists(os.path.join(d, "color"))
    for sub in ("depth", "gt"):
        assert sorted(os.listdir(os.path.join(a, sub))) == sorted(os.listdir(os.path.join(d, sub)))
    assert _digest(os.path.join(a, "depth")) == _digest(os.path.join(d, "depth"))
    assert json.load(open(os.path.join(d, "meta.json")))["synthetic"]["color"] is False
    assert json.load(open(os.path.join(a, "meta.json")))["synthetic"]["color"] is True
    assert capture.open(a)[0].color is not None and capture.open(d)[0].color is None


def _digest(path):
    h = hashlib.sha256()
    for root, dirs, files in os.walk(path):
        dirs.sort()
        for f in sorted(files):
            p = os.path.join(root, f)
            h.update(os.path.relpath(p, path).encode())
            h.update(open(p, "rb").read())
    return h.hexdigest()


def test_tabletop_defaults_unchanged_by_the_new_options(tmp_path):
    kw = dict(frames=3, width=96, height=72, seed=4, queries=32)
    a = synthetic.render(tmp_path / "a", **kw)
    b = synthetic.render(
        tmp_path / "b",
        scene="tabletop",
        sensor="legacy",
        sensor_options=None,
        objects=synthetic.OBJECTS,
        fps=15.0,
        noise=1.0,
        holes=0.0,
        **kw,
    )
    assert _digest(a) == _digest(b)
    assert not any(f.startswith("sensor_") for f in os.listdir(os.path.join(a, "gt")))
    meta = json.load(open(os.path.join(a, "meta.json")))["synthetic"]
    assert set(meta) == {
        "frames",
        "fps",
        "width",
        "height",
        "seed",
        "noise",
        "objects",
        "queries",
        "holes",
        "pan_m_per_s",
        "start_s",
        "camera_R_wc",
        "camera_center_m",
    }
    # the tabletop with the new sensor model is a different recording with the same geometry
    c = synthetic.render(tmp_path / "c", sensor="kinect", **kw)
    assert _digest(c) != _digest(a)
    za, zc = _depth_m(a, 0), _depth_m(c, 0)
    both = (za > 0) & (zc > 0)
    assert np.median(np.abs(za - zc)[both]) < 0.005


@pytest.mark.parametrize(
    "kw, words",
    [
        (dict(scene="attic"), "unknown scene"),
        (dict(sensor="tof"), "unknown sensor"),
        (dict(scene="body", objects=("box",)), "unknown object"),
        (dict(scene="garment", sensor_options={"noise": 1}), "unknown sensor option"),
        (dict(scene="garment", sensor_options={"holes": 0.1}), "unknown sensor option"),
        (dict(scene="garment", sensor_options={"axial_mm": -1}), "axial_mm"),
        (dict(scene="garment", sensor_options={"range_m": 3}), "range_m"),
        (dict(sensor_options={"axial_mm": 1.0}), "sensor='kinect'"),
        (dict(color="no"), "color must be"),
    ],
)
def test_invalid_scene_options_raise(tmp_path, kw, words):
    with pytest.raises(ValueError, match=words):
        synthetic.render(tmp_path / "x", width=32, height=24, queries=8, **kw)
    assert not os.path.exists(tmp_path / "x")


def test_cli_synth_scenes(tmp_path, capsys):
    from taichi_flow.app import cli

    out = tmp_path / "body"
    assert (
        cli.main(
            ["synth", str(out), "--scene", "body", "--width", "120", "--height", "100", "--frames", "2", "--quiet"]
        )
        == 0
    )
    assert "body" in capsys.readouterr().out
    assert os.path.isdir(out / "depth") and not os.path.exists(out / "color")
    assert os.path.exists(out / "gt" / "sensor_000000.npy")
    flat = tmp_path / "flat"
    args = ["synth", str(flat), "--width", "64", "--height", "48", "--frames", "2", "--no-color", "--quiet"]
    assert cli.main(args) == 0
    assert os.path.isdir(flat / "depth") and not os.path.exists(flat / "color")
    assert json.load(open(flat / "meta.json"))["synthetic"]["color"] is False
    assert (
        cli.main(
            [
                "synth",
                str(tmp_path / "g"),
                "--scene",
                "garment",
                "--width",
                "80",
                "--height",
                "60",
                "--sensor-option",
                "disparity_step=0.125",
                "--holes",
                "0.05",
                "--quiet",
            ]
        )
        == 0
    )
    meta = json.load(open(tmp_path / "g" / "meta.json"))["synthetic"]
    assert meta["sensor_model"]["disparity_step"] == 0.125 and meta["holes"] == 0.05
    assert cli.main(["synth", str(tmp_path / "bad"), "--scene", "garment", "--sensor-option", "axial_mm"]) == 2
    assert "--sensor-option" in capsys.readouterr().err


def test_quality_suite_reads_every_guide_in_the_history():
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "quality_suite", os.path.join(os.path.dirname(__file__), "..", "benchmarks", "quality_suite.py")
    )
    qs = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(qs)
    rigid = {
        "guide": {
            "seconds": 3.5,
            "coverage": 0.088,
            "moving": 0.4,
            "clusters": 193,
            "warm_start": {"steps": 40, "seconds": 1.0},
        }
    }
    assert qs.guide_summary(rigid) == {"rigid": {"seconds": 3.5, "coverage": 0.088, "moving": 0.4, "clusters": 193}}
    # chained guides (fit_loop.make_guide): the chain's totals, then each guide's own figures
    both = {
        "guide": {
            "guides": ["appearance", "rigid"],
            "coverage": 0.95,
            "seconds": 4.0,
            "moving": 0.4,
            "clusters": 193,
            "appearance": {"coverage": 0.92, "seconds": 0.5, "flow_seconds": 1.0, "pairs": 1},
            "rigid": {"coverage": 0.088, "seconds": 3.5, "moving": 0.4, "clusters": 193},
            "warm_start": {"steps": 40, "seconds": 1.0},
        }
    }
    got = qs.guide_summary(both)
    assert list(got) == ["all", "appearance", "rigid"]
    assert got["appearance"] == {"coverage": 0.92, "seconds": 0.5, "flow_seconds": 1.0}
    assert got["all"] == {"coverage": 0.95, "seconds": 4.0, "moving": 0.4, "clusters": 193}
    assert qs.guide_summary({"guide": {"nonrigid_coverage": 0.95}}) == {"nonrigid": {"coverage": 0.95}}
    assert qs.guide_summary({}) == {} and qs.guide_summary(None) == {}
    text = qs._guide_text(got)
    assert "rigid 8.8% 3.5s 193cl" in text and "appearance 92.0% 0.5s (+1.0s reading)" in text
    assert text.startswith("guide all 95.0% 4.0s")


def test_sensor_model_is_seeded(tmp_path):
    kw = dict(scene="garment", width=96, height=72, queries=16, holes=0.05)
    a = synthetic.render(tmp_path / "a", seed=7, **kw)
    b = synthetic.render(tmp_path / "b", seed=7, **kw)
    c = synthetic.render(tmp_path / "c", seed=8, **kw)
    assert _digest(a) == _digest(b)
    for i in range(2):
        assert not np.array_equal(_depth_m(a, i), _depth_m(c, i))
        assert not np.array_equal(_gt(a, "sensor", i), _gt(c, "sensor", i))
    # the geometry and its ground truth do not depend on the seed: where both measured the
    # true surface without a lateral shift, the flow is the same
    fa, fc = _gt(a, "flow", 0), _gt(c, "flow", 0)
    both = np.isfinite(fa).all(-1) & np.isfinite(fc).all(-1)
    assert np.median(np.linalg.norm(fa[both] - fc[both], axis=1)) < 1e-6
