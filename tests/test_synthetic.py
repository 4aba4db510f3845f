"""The synthetic tabletop renderer: layout, exact GT flow against the rendered depth, tracks.

Oracles are independent of the renderer's internals: depth PNGs are read back with cv2 and
back-projected here (column-major intrinsics parsed here), and nearest neighbours come from
scipy's cKDTree.
"""

import json
import os

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from capture import synthetic
from gt_helpers import backproject as _backproject, depth_m as _depth_m, gt_array as _gt, intrinsics_K as _K

T, W, H = 6, 320, 240
MOVERS = {3: "box", 4: "ball", 5: "cloth", 6: "rod"}


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "rec"
    return synthetic.render(out, frames=T, fps=15.0, width=W, height=H, seed=3)


def test_layout_files_dtypes_shapes(rec):
    for i in range(T):
        c = cv2.imread(os.path.join(rec, "color", f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        assert c.dtype == np.uint8 and c.shape == (H, W, 3)
        d = cv2.imread(os.path.join(rec, "depth", f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        assert d.dtype == np.uint16 and d.shape == (H, W)
        f, lab = _gt(rec, "flow", i), _gt(rec, "label", i)
        assert f.dtype == np.float32 and f.shape == (H, W, 3)
        assert lab.dtype == np.int16 and lab.shape == (H, W)
    assert not os.path.exists(os.path.join(rec, "color", f"{T:06d}.png"))
    K = _K(rec)
    assert K[0, 0] > 0 and np.isclose(K[0, 2], (W - 1) / 2) and np.isclose(K[1, 2], (H - 1) / 2)
    assert K[2, 2] == 1 and K[0, 1] == 0 and K[1, 0] == 0
    js = json.load(open(os.path.join(rec, "camera_intrinsic.json")))
    assert (js["width"], js["height"]) == (W, H)
    meta = json.load(open(os.path.join(rec, "meta.json")))
    assert meta["fps"] == 15.0 and meta["depth_scale"] == 1000 and meta["synthetic"]["seed"] == 3
    times = np.loadtxt(os.path.join(rec, "timestamps.txt"))
    np.testing.assert_allclose(times, np.arange(T) / 15.0, atol=1e-9)
    objs = json.load(open(os.path.join(rec, "gt", "objects.json")))
    assert objs["names"]["0"] == "table" and objs["fps"] == 15.0
    assert set(objs["deformable"]) == {"cloth", "rod"}
    assert "table" in objs["static"] and not set(objs["static"]) & set(MOVERS.values())
    tr = np.load(os.path.join(rec, "gt", "tracks.npz"))
    Q = tr["label"].shape[0]
    assert Q == 256
    assert tr["points"].shape == (T, Q, 3) and tr["points"].dtype == np.float32
    assert tr["visible"].shape == (T, Q) and tr["visible"].dtype == bool
    assert tr["query_frame"].shape == (Q,) and (tr["query_frame"] == 0).all()
    # queries spread over the objects, more on movers and deformables than on static ones
    counts = {k: int((tr["label"] == k).sum()) for k in range(7)}
    assert all(counts[k] >= 30 for k in MOVERS) and all(counts[k] >= 5 for k in (0, 1, 2))
    assert not [p for p in os.listdir(os.path.dirname(rec)) if ".tmp-" in p]


def test_depth_range_labels_and_static_zero_flow(rec):
    for i in range(T):
        z, f, lab = _depth_m(rec, i), _gt(rec, "flow", i), _gt(rec, "label", i)
        valid = z > 0
        np.testing.assert_array_equal(valid, lab >= 0)  # a label exactly where depth is
        assert np.isfinite(f[valid]).all() and np.isnan(f[~valid]).all()
        assert z[valid].max() < 1.6 and z[valid].min() > 0.3  # the reference drops > 1.6 m
        static = np.isin(lab, (0, 1, 2))
        assert static.sum() > 0.5 * valid.sum()
        assert (f[static] == 0).all()
        assert set(np.unique(lab[valid])) == set(range(7))
        # some missing pixels (edges, grazing), but not many
        assert 0 < (~valid & (lab == -1)).sum()


def test_flow_moves_points_onto_next_frame_surface(rec):
    """Frame i's back-projected points plus GT flow land on frame i+1's back-projected points."""
    K = _K(rec)
    d0s, d1s, labs, moving, floor = [], [], [], [], []
    for i in range(T - 1):
        p, r, c = _backproject(_depth_m(rec, i), K)
        q, _, _ = _backproject(_depth_m(rec, i + 1), K)
        f = _gt(rec, "flow", i)[r, c].astype(np.float64)
        lab = _gt(rec, "label", i)[r, c]
        tree = cKDTree(q)
        d0, d1 = tree.query(p)[0], tree.query(p + f)[0]
        mv = lab >= 3
        d0s.append(d0[mv]), d1s.append(d1[mv]), labs.append(lab[mv])
        moving.append(np.linalg.norm(f[mv], axis=1) > 0.003)
        floor.append(d0[lab == 0])  # the table does not move: the noise/sampling floor
    d0, d1, lab, moving, floor = map(np.concatenate, (d0s, d1s, labs, moving, floor))
    floor = np.median(floor)
    # where zero flow leaves a point clearly off the next surface (> 1 cm), GT flow brings it on
    off = d0 > 0.01
    assert off.sum() > 500
    assert np.median(d1[off]) * 5 <= np.median(d0[off])
    # on every mover the warped points sit at the static floor, and closer than with zero flow
    # (in-plane motions such as a box top sliding are invisible to nearest neighbours, hence
    # the milder per-object bound)
    assert np.median(d1) < 1.3 * floor
    for k, name in MOVERS.items():
        m = (lab == k) & moving
        assert m.sum() > 50, name
        assert np.median(d1[m]) < 0.8 * np.median(d0[m]), name
        assert np.median(d1[m]) < 1.5 * floor, name


def test_motion_magnitudes_per_frame(rec):
    f = _gt(rec, "flow", 0)
    lab = _gt(rec, "label", 0)
    speed = {k: np.linalg.norm(f[lab == k], axis=1) for k in MOVERS}
    assert 0.02 <= speed[4].max() <= 0.03  # the fast ball, 2-3 cm/frame
    for k in (3, 5, 6):
        assert 0.003 <= speed[k].max() <= 0.015, MOVERS[k]
    for i in range(T):
        assert np.nanmax(np.linalg.norm(_gt(rec, "flow", i), axis=-1)) < 0.04


def test_tracks_agree_with_depth_and_flow(rec):
    K = _K(rec)
    tr = np.load(os.path.join(rec, "gt", "tracks.npz"))
    P, vis, lab = tr["points"].astype(np.float64), tr["visible"], tr["label"]
    assert vis[0].all()
    # frame 0: queries sit on pixel centres; the depth there is the track's z within noise
    u = K[0, 0] * P[0, :, 0] / P[0, :, 2] + K[0, 2]
    v = K[1, 1] * P[0, :, 1] / P[0, :, 2] + K[1, 2]
    col, row = np.rint(u).astype(int), np.rint(v).astype(int)
    np.testing.assert_allclose(u, col, atol=1e-3)
    np.testing.assert_allclose(v, row, atol=1e-3)
    z = _depth_m(rec, 0)[row, col]
    assert (z > 0).all()
    sigma = 0.0012 + 0.0019 * (P[0, :, 2] - 0.4) ** 2
    err = np.abs(z - P[0, :, 2])
    assert (err < 5 * sigma + 0.0006).all() and np.median(err) < 2 * np.median(sigma)
    pts = np.stack([(col - K[0, 2]) * z / K[0, 0], (row - K[1, 2]) * z / K[1, 1], z], 1)
    assert np.median(np.linalg.norm(pts - P[0], axis=1)) < 0.003
    np.testing.assert_array_equal(_gt(rec, "label", 0)[row, col], lab)
    # the track's first step is the GT flow image at its query pixel
    np.testing.assert_allclose(P[1] - P[0], _gt(rec, "flow", 0)[row, col], atol=2e-6)
    # static tracks stay put; movers move
    static = np.isin(lab, (0, 1, 2))
    assert np.abs(P[:, static] - P[0, static]).max() < 1e-6
    assert (np.linalg.norm(P[-1, ~static] - P[0, ~static], axis=1) > 0.002).mean() > 0.5
    # visible tracks project onto pixels whose label and depth agree with them
    agree, n = 0, 0
    for t in range(T):
        m = vis[t]
        c = np.rint(K[0, 0] * P[t, m, 0] / P[t, m, 2] + K[0, 2]).astype(int).clip(0, W - 1)
        r = np.rint(K[1, 1] * P[t, m, 1] / P[t, m, 2] + K[1, 2]).astype(int).clip(0, H - 1)
        zt, lt = _depth_m(rec, t)[r, c], _gt(rec, "label", t)[r, c]
        ok = (lt == lab[m]) & (np.abs(zt - P[t, m, 2]) < 0.01)
        agree, n = agree + ok.sum(), n + m.sum()
    assert agree >= 0.9 * n


def test_deterministic_for_a_seed(tmp_path):
    kw = dict(frames=3, width=64, height=48, queries=32)
    a = synthetic.render(tmp_path / "a", seed=7, **kw)
    b = synthetic.render(tmp_path / "b", seed=7, **kw)
    c = synthetic.render(tmp_path / "c", seed=8, **kw)
    for rel in ["depth/000002.png", "color/000001.png"]:
        ia = cv2.imread(os.path.join(a, rel), cv2.IMREAD_UNCHANGED)
        ib = cv2.imread(os.path.join(b, rel), cv2.IMREAD_UNCHANGED)
        ic = cv2.imread(os.path.join(c, rel), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(ia, ib)
        assert (ia != ic).any()
    np.testing.assert_array_equal(_gt(a, "flow", 1), _gt(b, "flow", 1))
    ta, tb = np.load(os.path.join(a, "gt/tracks.npz")), np.load(os.path.join(b, "gt/tracks.npz"))
    for k in ta.files:
        np.testing.assert_array_equal(ta[k], tb[k])


def test_noise_free_depth_is_exact_and_objects_selectable(tmp_path):
    out = synthetic.render(tmp_path / "r", frames=2, width=80, height=60, noise=0.0, objects=("ball",), queries=16)
    lab = _gt(out, "label", 0)
    assert set(np.unique(lab)) == {-1, 0, 1, 2, 4}
    names = json.load(open(os.path.join(out, "gt", "objects.json")))["names"]
    assert names == {"0": "table", "1": "mug", "2": "book", "4": "ball"}
    tr = np.load(os.path.join(out, "gt", "tracks.npz"))
    K = _K(out)
    P = tr["points"][0].astype(np.float64)
    col = np.rint(K[0, 0] * P[:, 0] / P[:, 2] + K[0, 2]).astype(int)
    row = np.rint(K[1, 1] * P[:, 1] / P[:, 2] + K[1, 2]).astype(int)
    # no noise: the only depth error is millimetre quantisation
    assert np.abs(_depth_m(out, 0)[row, col] - P[:, 2]).max() <= 0.0005 + 1e-6


@pytest.mark.parametrize(
    "kw, words",
    [
        (dict(frames=1), "frames"),
        (dict(frames=2.5), "frames"),
        (dict(fps=0), "fps"),
        (dict(fps=-3.0), "fps"),
        (dict(width=0), "width"),
        (dict(height=-5), "height"),
        (dict(objects=("box", "teapot")), "teapot"),
        (dict(noise=-1), "noise"),
        (dict(objects=("box", "box")), "twice"),
    ],
)
def test_invalid_options_raise(tmp_path, kw, words):
    out = tmp_path / "bad"
    with pytest.raises(ValueError, match=words):
        synthetic.render(out, **kw)
    assert not out.exists() and os.listdir(tmp_path) == []


def test_refuses_to_overwrite_unless_asked(tmp_path):
    out = tmp_path / "rec"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    with pytest.raises(FileExistsError, match="rec"):
        synthetic.render(out, frames=2, width=32, height=24, queries=8)
    assert (out / "keep.txt").exists() and sorted(os.listdir(tmp_path)) == ["rec"]
    synthetic.render(out, frames=2, width=32, height=24, queries=8, overwrite=True, progress=True)
    assert not (out / "keep.txt").exists() and (out / "depth" / "000001.png").exists()
    empty = tmp_path / "empty"
    empty.mkdir()  # an empty folder is fine without overwrite
    synthetic.render(empty, frames=2, width=32, height=24, queries=8)
    assert (empty / "gt" / "tracks.npz").exists()
    assert sorted(os.listdir(tmp_path)) == ["empty", "rec"]  # no temp folders left


def test_reads_back_with_capture_open(rec):
    """Round trip through the readers (skipped while capture.open is not there)."""
    import capture

    if not hasattr(capture, "open"):
        pytest.skip("capture.open not available yet")
    r = capture.open(rec)
    assert len(r) == T and abs(r.fps - 15.0) < 1e-6
    np.testing.assert_allclose(r.intrinsics.K, _K(rec))
    np.testing.assert_allclose(r[2].depth, _depth_m(rec, 2), atol=1e-6)
    c = cv2.cvtColor(cv2.imread(os.path.join(rec, "color", "000002.png")), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(r[2].color, c)


def test_flow_through_capture_to_sequence(rec):
    """The same flow check on the points of ``Recording.to_sequence(voxel_size=None)``, which
    keep their source pixels (skipped while the readers are not there)."""
    import capture

    if not hasattr(capture, "open"):
        pytest.skip("capture.open not available yet")
    try:
        seq = capture.open(rec).to_sequence(voxel_size=None)
    except ImportError as e:
        pytest.skip(f"capture preprocessing not available yet: {e}")
    assert len(seq) == T
    K = _K(rec)
    d0s, d1s = [], []
    for i in range(T - 1):
        p, pix = np.asarray(seq.points[i], np.float64), np.asarray(seq.pixels[i])
        z = _depth_m(rec, i)[pix[:, 0], pix[:, 1]]
        local = np.stack([(pix[:, 1] - K[0, 2]) * z / K[0, 0], (pix[:, 0] - K[1, 2]) * z / K[1, 1], z], 1)
        np.testing.assert_allclose(p, local, atol=1e-5)
        f = _gt(rec, "flow", i)[pix[:, 0], pix[:, 1]].astype(np.float64)
        lab = _gt(rec, "label", i)[pix[:, 0], pix[:, 1]]
        tree = cKDTree(np.asarray(seq.points[i + 1], np.float64))
        mv = lab >= 3
        d0s.append(tree.query(p[mv])[0]), d1s.append(tree.query(p[mv] + f[mv])[0])
    d0, d1 = np.concatenate(d0s), np.concatenate(d1s)
    off = d0 > 0.01
    assert off.sum() > 500 and np.median(d1[off]) * 5 <= np.median(d0[off])
