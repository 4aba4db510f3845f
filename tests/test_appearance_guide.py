"""The appearance guide (capture/appearance.py): colour optical flow lifted to 3-D through the depth.

Oracles: a textured plane rendered in NumPy (its texture a fixed random image in the plane's own
coordinates) and moved by a known 3-D translation, so every point's true 3-D flow is that
translation; exact analytic 2-D flows for the checks themselves; the renderer's ground truth
(capture/synthetic.py) for a whole recording.
"""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest

from capture import appearance as A
from capture.geometry import backproject_depth

W, H, F = 240, 180, 200.0
K = np.array([[F, 0, (W - 1) / 2], [0, F, (H - 1) / 2], [0, 0, 1.0]])
TEXEL = 0.001  # metres per texel of the plane's texture


def _texture(seed, n=900):
    rng = np.random.default_rng(seed)
    t = np.zeros((n, n), np.float32)
    for sigma in (3, 8, 20):
        t += cv2.GaussianBlur(rng.standard_normal((n, n)).astype(np.float32), (0, 0), sigma) * sigma
    return (t - t.mean()) / t.std()


TEX, TEX_OCCLUDER = _texture(3), _texture(4)


def _sample(tex, X, Y):
    n = tex.shape[0]
    return cv2.remap(
        tex,
        (X / TEXEL + n / 2).astype(np.float32),
        (Y / TEXEL + n / 2).astype(np.float32),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REFLECT,
    )


def _render(z, shift=(0.0, 0.0), box=None, box_z=0.6):
    """A fronto-parallel plane at depth z whose texture is moved by shift (x, y metres); box
    (r0, r1, c0, c1): an occluder with another texture at depth box_z over those pixels.
    Returns colour (H, W, 3) uint8 and depth (H, W) metres."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    X, Y = (u - K[0, 2]) * z / F, (v - K[1, 2]) * z / F
    g = 128 + 40 * _sample(TEX, X - shift[0], Y - shift[1])
    depth = np.full((H, W), float(z))
    if box is not None:
        r0, r1, c0, c1 = box
        g[r0:r1, c0:c1] = (128 + 40 * _sample(TEX_OCCLUDER, X, Y))[r0:r1, c0:c1]
        depth[r0:r1, c0:c1] = box_z
    img = np.clip(np.rint(g), 0, 255).astype(np.uint8)
    return np.repeat(img[..., None], 3, 2), depth


MOTION = np.array([0.03, -0.02, 0.03])  # metres: the plane from z = 1.0 to 1.03, 6 px sideways


def _pair(box=None):
    c0, d0 = _render(1.0)
    c1, d1 = _render(1.0 + MOTION[2], MOTION[:2], box)
    p0, px0 = backproject_depth(d0, K)
    p1, px1 = backproject_depth(d1, K)
    return A.pair_guesses(A.to_gray(c0), A.to_gray(c1), d0, d1, K, px0, p0, px1, p1), p0


def _target_pixels(points, motion):
    """(N, 2) (row, col) where each point lands after ``motion`` (the true 2-D flow's end)."""
    X = points.astype(np.float64) + motion
    uv = X @ K.T
    return np.stack([uv[:, 1] / uv[:, 2], uv[:, 0] / uv[:, 2]], 1)


def test_lifted_guesses_match_a_known_translation():
    (fw, fw_w, bw, bw_w, info), _ = _pair()
    ok = fw_w > 0
    assert ok.mean() > 0.9, ok.mean()  # all but the border that leaves the view
    err = np.linalg.norm(fw[ok] - MOTION, axis=1)
    assert np.median(err) < 0.001 and np.percentile(err, 99) < 0.004, (np.median(err), np.percentile(err, 99))
    okb = bw_w > 0  # the other direction: the reverse translation
    assert okb.mean() > 0.9
    assert np.median(np.linalg.norm(bw[okb] + MOTION, axis=1)) < 0.001
    assert info["flow_seconds"] > 0 and info["fw"]["points"] == len(fw)
    assert fw.dtype == np.float32 and fw_w.dtype == np.float32 and fw_w.min() >= 0 and fw_w.max() <= 1


def test_an_occluder_that_appears_is_rejected():
    box = (60, 110, 60, 110)
    (fw, fw_w, _, _, _), p0 = _pair(box)
    rc = _target_pixels(p0, MOTION)
    hidden = (rc[:, 0] >= box[0]) & (rc[:, 0] < box[1]) & (rc[:, 1] >= box[2]) & (rc[:, 1] < box[3])
    clear = ~(
        (rc[:, 0] >= box[0] - 10) & (rc[:, 0] < box[1] + 10) & (rc[:, 1] >= box[2] - 10) & (rc[:, 1] < box[3] + 10)
    )
    assert hidden.sum() > 2000
    assert (fw_w[hidden] > 0).mean() < 0.3, (fw_w[hidden] > 0).mean()  # 0.17 measured; 0.88 without the checks
    assert (fw_w[clear] > 0).mean() > 0.9
    ok = clear & (fw_w > 0)
    assert np.median(np.linalg.norm(fw[ok] - MOTION, axis=1)) < 0.001


def _exact_flows(points, motion):
    """The true forward flow field (H, W, 2) of the plane and its exact reverse."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    z0, z1 = 1.0, 1.0 + motion[2]
    X, Y = (u - K[0, 2]) * z0 / F, (v - K[1, 2]) * z0 / F
    fu, fv = F * (X + motion[0]) / z1 + K[0, 2] - u, F * (Y + motion[1]) / z1 + K[1, 2] - v
    X1, Y1 = (u - K[0, 2]) * z1 / F, (v - K[1, 2]) * z1 / F
    bu, bv = F * (X1 - motion[0]) / z0 + K[0, 2] - u, F * (Y1 - motion[1]) / z0 + K[1, 2] - v
    return np.dstack([fu, fv]).astype(np.float32), np.dstack([bu, bv]).astype(np.float32)


def test_forward_backward_check_rejects_inconsistent_flow():
    d0, d1 = np.full((H, W), 1.0), np.full((H, W), 1.0 + MOTION[2])
    p0, px0 = backproject_depth(d0, K)
    f, b = _exact_flows(p0, MOTION)
    g, w, counts = A.lift(f, b, d0, d1, K, px0, p0)
    inside = w > 0
    assert inside.mean() > 0.9 and np.abs(g[inside] - MOTION).max() < 2e-4  # exact flows: exact guesses
    assert np.allclose(w[inside], 1.0, atol=1e-3)
    bad = b.copy()
    bad[40:90, 100:150] += np.float32([4.0, -3.0])  # a 5 px disagreement over a patch of frame 1
    g2, w2, counts2 = A.lift(f, bad, d0, d1, K, px0, p0)
    rc = _target_pixels(p0, MOTION)
    hit = (rc[:, 0] >= 42) & (rc[:, 0] < 88) & (rc[:, 1] >= 102) & (rc[:, 1] < 148)
    assert hit.sum() > 1000 and np.all(w2[hit] == 0) and np.all(g2[hit] == 0)
    assert np.allclose(w2[inside & ~hit & (np.abs(rc[:, 0] - 65) > 30)], 1.0, atol=1e-3)
    assert counts2["fb_ok"] < counts["fb_ok"]


def test_confidence_falls_where_depth_is_inconsistent():
    d0, d1 = np.full((H, W), 1.0), np.full((H, W), 1.0 + MOTION[2])
    p0, px0 = backproject_depth(d0, K)
    f, b = _exact_flows(p0, MOTION)
    rng = np.random.default_rng(0)
    flying = rng.random((H, W)) < 0.02  # flying pixels in frame 1: half way to a background 1 m behind
    flying[95:115, 15:35] = False
    d1f = d1.copy()
    d1f[flying] = 1.53
    d1f[100:110, 20:30] += rng.normal(0.0, 0.015, (10, 10))  # noisy depth: mostly within the tolerance
    g, w, _ = A.lift(f, b, d0, d1f, K, px0, p0)
    rcf = _target_pixels(p0, MOTION)
    rc = np.rint(rcf).astype(int)
    tie = (np.abs(np.abs(rcf - np.floor(rcf)) - 0.5) < 0.01).any(1)  # half way between two pixels: either
    ok = (rc[:, 0] >= 3) & (rc[:, 0] < H - 3) & (rc[:, 1] >= 3) & (rc[:, 1] < W - 3) & ~tie
    on_flying = ok & flying[np.clip(rc[:, 0], 0, H - 1), np.clip(rc[:, 1], 0, W - 1)]
    assert on_flying.sum() > 200 and np.all(w[on_flying] == 0)  # a flying pixel disagrees with its window
    clean = ok & ~on_flying & (w > 0)
    assert clean.sum() > 0.8 * ok.sum()
    assert np.median(np.linalg.norm(g[clean] - MOTION, axis=1)) < 1e-3
    noisy = ok & (rc[:, 0] >= 102) & (rc[:, 0] < 108) & (rc[:, 1] >= 22) & (rc[:, 1] < 28)
    far = clean & (np.abs(rc[:, 0] - 105) > 20)
    assert noisy.sum() > 20 and np.median(w[far]) > 0.99
    assert w[noisy].mean() < 0.92 and (w[noisy] > 0).mean() > 0.5, w[noisy]  # less confident, mostly kept
    # a flying pixel at the source: no guess for it
    d0f = d0.copy()
    d0f[50, 50] = 1.5
    p0f, px0f = backproject_depth(d0f, K)
    _, wf, _ = A.lift(f, b, d0f, d1, K, px0f, p0f)
    assert wf[np.flatnonzero((px0f[:, 0] == 50) & (px0f[:, 1] == 50))[0]] == 0


def test_options_are_checked():
    with pytest.raises(ValueError, match="preset"):
        A.AppearanceOptions(preset="slow")
    with pytest.raises(ValueError, match="fb_px"):
        A.AppearanceOptions(fb_px=0)
    with pytest.raises(ValueError, match="window"):
        A.AppearanceOptions(window=True)
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="workers"):
            A.AppearanceOptions(workers=bad)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    from capture import synthetic

    out = str(tmp_path_factory.mktemp("app") / "rec")
    synthetic.render(out, frames=3, width=320, height=240, seed=4, objects=("box", "cloth"), queries=16)
    return out


def test_recording_carries_the_guesses_through_cap_save_and_slice(recording, tmp_path):
    import capture
    from capture.sequence import Sequence
    from taichi_flow.fitting.loop import cap_points

    seq = capture.open(recording).to_sequence()
    T = len(seq)
    assert set(A.POINT_DATA_KEYS) <= set(seq.point_data)
    pd = seq.point_data
    assert all(len(pd[k]) == T for k in A.POINT_DATA_KEYS)
    assert not pd["guide_fw_w"][-1].any() and not pd["guide_bw_w"][0].any()  # no next / previous frame
    summary = seq.meta["appearance"]
    assert summary["pairs"] == T - 1 and 0.5 < summary["coverage_fw"] <= 1 and summary["seconds"] > 0
    # against the renderer's ground truth at the guessed points
    errs, speed = [], []
    for i in range(T - 1):
        gt = np.load(os.path.join(recording, "gt", f"flow_{i:06d}.npy"))[seq.pixels[i][:, 0], seq.pixels[i][:, 1]]
        ok = (pd["guide_fw_w"][i] > 0.5) & np.isfinite(gt).all(1)
        errs.append(np.linalg.norm(pd["guide_fw"][i][ok] - gt[ok], axis=1))
        speed.append(np.linalg.norm(gt[ok], axis=1))
    e, s = np.concatenate(errs), np.concatenate(speed)
    mv = s > 0.002
    # medians measured: moving 1.8 mm of 5.2 mm motion, static 1.2 mm (1 mm depth steps)
    assert mv.sum() > 1000 and np.median(e[mv]) < 0.5 * np.median(s[mv]) and np.median(e[~mv]) < 0.002, (
        np.median(e[mv]),
        np.median(s[mv]),
        np.median(e[~mv]),
    )
    # the cap picks the same points of every per-point array
    cap = cap_points(seq, 500, seed=1)
    for i in range(T):
        key = {tuple(r): j for j, r in enumerate(seq.pixels[i])}
        idx = np.array([key[tuple(r)] for r in cap.pixels[i]])
        for k in A.POINT_DATA_KEYS:
            assert np.array_equal(cap.point_data[k][i], pd[k][i][idx])
    path = str(tmp_path / "seq.npz")
    seq.save(path)
    back = Sequence.load(path)
    for k in A.POINT_DATA_KEYS:
        assert all(np.array_equal(a, b) for a, b in zip(back.point_data[k], pd[k]))
    assert back.meta["appearance"] == seq.meta["appearance"]
    tail = seq[1:]
    assert np.array_equal(tail.point_data["guide_fw"][0], pd["guide_fw"][1])
    off = capture.open(recording).to_sequence(appearance=False)
    assert not off.point_data and "appearance" not in off.meta
    assert np.array_equal(off.points[0], seq.points[0])  # the guide changes no point


def test_depth_only_recording_has_no_guesses(recording, tmp_path):
    import shutil
    import capture
    from capture.errors import CaptureError
    from taichi_flow.fitting.loop import FitConfig, FitError, fit

    dst = str(tmp_path / "depth-only")
    shutil.copytree(recording, dst)
    shutil.rmtree(os.path.join(dst, "color"))
    seq = capture.open(dst).to_sequence()
    assert seq.colors is None and not seq.point_data and "appearance" not in seq.meta
    with pytest.raises(CaptureError, match="depth-only.*colour"):
        capture.open(dst).to_sequence(appearance=True)
    with pytest.raises(FitError, match="appearance guide needs"):
        fit(seq, FitConfig(guide="appearance", max_steps=1, progress=False))


def test_guide_values_and_resolution(recording):
    import capture
    from taichi_flow.fitting import presets
    from taichi_flow.fitting.loop import FitConfig, resolve

    for v in presets.GUIDE_CHOICES:
        assert FitConfig(guide=v).guide == v
    for bad in ("icp", "rigid+icp", "appearance+", "", None):
        with pytest.raises(ValueError, match="guide"):
            FitConfig(guide=bad)
    pre = presets.auto_preprocess(True)  # as the plain fit reads it: the table plane removed
    seq = capture.open(recording).to_sequence(**pre)
    assert resolve(FitConfig(preset="auto"), seq).guide == "rigid+appearance"
    assert resolve(FitConfig(preset="auto"), seq).auto["guide"] == "rigid+appearance"
    assert resolve(FitConfig(preset="tabletop", field="grid"), seq).guide == "off"  # a named preset: off
    depth_only = capture.open(recording).to_sequence(appearance=False, **pre)
    assert resolve(FitConfig(preset="auto"), depth_only).guide == "rigid"
    # with the table kept, the capped sample of its plane falls apart into DBSCAN fragments
    # (rigid_guide.fragmentation): the deformation graph instead of the rigid guide
    raw = capture.open(recording).to_sequence()
    assert resolve(FitConfig(preset="auto"), raw).guide == "appearance+nonrigid"


def test_guide_in_model_units_and_through_poses():
    """The stored guess is X' (frame t+1's own camera) - p; with poses the fit's guess is the
    common-frame displacement T_{t+1} X' - T_t p, here a known world motion."""
    from capture.geometry import rigid_transform
    from capture.sequence import Sequence
    from taichi_flow.fitting.loop import appearance_guide, merge_guides
    from taichi_flow.units import Units

    rng = np.random.default_rng(0)
    pts = [rng.uniform(-0.3, 0.3, (50, 3)).astype(np.float32) + np.float32([0, 0, 1]) for _ in range(2)]
    a = 0.3
    poses = np.stack([np.eye(4), np.eye(4)])
    poses[1, :3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    poses[1, :3, 3] = [0.1, 0.2, -0.05]
    d = np.array([0.05, -0.02, 0.1])  # the world motion of every point
    inv1 = np.linalg.inv(poses[1])
    fw0 = rigid_transform(inv1, rigid_transform(poses[0], pts[0]) + d) - pts[0]
    bw1 = rigid_transform(poses[0], rigid_transform(poses[1], pts[1]) - d) - pts[1]
    z = lambda n: np.zeros((n, 3), np.float32)
    w = np.linspace(0, 1, 50).astype(np.float32)
    seq = Sequence(
        points=pts,
        times=[0.0, 0.1],
        poses=poses,
        point_data={
            "guide_fw": [fw0.astype(np.float32), z(50)],
            "guide_fw_w": [w, np.zeros(50, np.float32)],
            "guide_bw": [z(50), bw1.astype(np.float32)],
            "guide_bw_w": [np.zeros(50, np.float32), w],
        },
    )
    units = Units(scale=35.0)
    g, info = appearance_guide(seq, units, use_poses=True)
    has = w > 0
    assert np.allclose(g.forward[0][has], d * 35.0, atol=1e-4) and np.allclose(g.backward[1][has], -d * 35.0, atol=1e-4)
    assert np.array_equal(g.wf[0], w.astype(np.float64)) and not g.wf[1].any() and not g.wb[0].any()
    assert np.all(g.forward[0][~has] == 0)
    g2, _ = appearance_guide(seq, units, use_poses=False)  # without poses: the stored guess itself
    assert np.allclose(g2.forward[0], np.where(has[:, None], fw0, 0) * 35.0, atol=1e-4)
    # merging: the first guide where its weight reaches the threshold, the second elsewhere
    from taichi_flow.fitting.guides.rigid import Guide

    other = Guide(
        forward=[np.ones((50, 3)), np.ones((50, 3))],
        backward=[np.ones((50, 3)), np.ones((50, 3))],
        wf=[np.ones(50), np.ones(50)],
        wb=[np.ones(50), np.zeros(50)],
        clusters=[{}],
    )
    m = merge_guides(g, other, 0.5)
    low = w < 0.5
    assert np.array_equal(m.forward[0][~low], g.forward[0][~low]) and np.all(m.forward[0][low] == 1)
    assert np.array_equal(m.wf[0], np.where(low, 1.0, w))
    assert np.array_equal(m.wb[1], g.wb[1]) and np.array_equal(m.backward[1], g.backward[1])  # the other has none
    assert len(m.clusters) == 1
    # with still: a confident exact zero of the later guide overrules the earlier guess
    zero = Guide(
        forward=[np.zeros((50, 3)), np.zeros((50, 3))],
        backward=[np.zeros((50, 3)), np.zeros((50, 3))],
        wf=[w.astype(np.float64), np.zeros(50)],
        wb=[np.zeros(50), np.zeros(50)],
        clusters=[],
    )
    s = merge_guides(other, zero, 0.5, still=True)
    assert np.all(s.forward[0][~low] == 0) and np.all(s.forward[0][low] == 1)
    assert np.array_equal(s.wf[0], np.where(low, 1.0, w))
    assert np.all(merge_guides(other, zero, 0.5).forward[0] == 1)  # without: the earlier guess stays


def test_pairs_over_a_thread_pool_give_the_serial_guesses(recording):
    """The frame pairs computed in a thread pool (workers=2, while the frames are read) give the
    guesses of one pair after the other (workers=1), frame by frame, in the right frames."""
    import capture

    serial = capture.open(recording).to_sequence(appearance=A.AppearanceOptions(workers=1))
    pooled = capture.open(recording).to_sequence(appearance=A.AppearanceOptions(workers=2))
    assert serial.meta["appearance"]["workers"] == 1 and pooled.meta["appearance"]["workers"] == 2
    assert pooled.meta["appearance"]["pairs"] == serial.meta["appearance"]["pairs"] == len(serial) - 1
    for k in A.POINT_DATA_KEYS:
        for a, b in zip(serial.point_data[k], pooled.point_data[k]):
            assert a.shape == b.shape
            assert np.allclose(a, b, atol=1e-4), k
    for a, b in zip(serial.point_data["guide_fw_w"][:-1], pooled.point_data["guide_fw_w"][:-1]):
        assert (a > 0).mean() > 0.5 and abs((a > 0).mean() - (b > 0).mean()) < 0.01


def _cloud_seq(pts0, pts1, guess):
    from capture.sequence import Sequence

    n0, n1 = len(pts0), len(pts1)
    z = lambda n: np.zeros((n, 3), np.float32)
    return Sequence(
        points=[pts0.astype(np.float32), pts1.astype(np.float32)],
        times=[0.0, 0.1],
        point_data={
            "guide_fw": [np.tile(np.float32(guess), (n0, 1)), z(n1)],
            "guide_fw_w": [np.ones(n0, np.float32), np.zeros(n1, np.float32)],
            "guide_bw": [z(n0), np.tile(-np.float32(guess), (n1, 1))],
            "guide_bw_w": [np.zeros(n0, np.float32), np.ones(n1, np.float32)],
        },
    )


def test_rigid_then_appearance_order_follows_the_rigid_clusters():
    """A rigid guide that breaks the scene into fragments lets the appearance guide go first; on
    a compact object the rigid guess stays first (fit_loop.FRAGMENTED)."""
    from taichi_flow.fitting.loop import FRAGMENTED, make_guide
    from taichi_flow.units import Units

    units = Units(scale=35.0)
    rng = np.random.default_rng(1)
    move = np.array([0.04, 0.0, 0.0])
    # a compact 10 cm slab sampled on a 5 mm grid, moved 4 cm: a few large clusters
    g1 = np.stack(np.meshgrid(np.arange(0, 0.1, 0.005), np.arange(0, 0.1, 0.005), [1.0, 1.005]), -1).reshape(-1, 3)
    # scattered specks: each its own little cluster (or noise)
    specks = rng.uniform([-0.5, -0.5, 1.0], [0.5, 0.5, 1.5], (60, 1, 3)) + rng.normal(0, 0.003, (60, 8, 3))
    specks = specks.reshape(-1, 3)
    wrong = [0.0, 0.3, 0.0]  # an appearance guess that disagrees with the motion
    for pts, fragmented in ((g1, False), (specks, True)):
        seq = _cloud_seq(pts, pts + move, wrong)
        frames = [units.to_model(p.astype(np.float64)) for p in seq.points]
        g, info = make_guide(frames, "tabletop", units.scale, kinds=["rigid", "appearance"], seq=seq, units=units)
        ppc = info["rigid"]["points_per_cluster"]
        assert (0 < ppc < FRAGMENTED) == fragmented, ppc
        took_appearance = np.isclose(g.forward[0][:, 1], 0.3 * 35.0).mean()
        if fragmented:
            assert info["appearance"].get("first") and took_appearance == 1.0
        else:
            assert "first" not in info["appearance"] and took_appearance < 0.1
            assert np.median(np.abs(g.forward[0][:, 0] - 0.04 * 35.0)) < 0.1  # the rigid registration's
