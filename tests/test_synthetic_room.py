"""The renderer's "room" scene: a still room filmed by a hand-held camera, with thin structures.

Oracles independent of the renderer's flow: the depth PNGs read back with cv2 and back-projected
here through camera_intrinsic.json, the camera poses meta.json lists (a world point p has camera
coordinates R_wc (p - C) at each frame), so that a still point's flow is the camera's motion
applied here to the back-projected point; thin structures measured here from the label and
depth images (pixel runs along a row, converted to metres at their depth).
"""

import json
import os

import numpy as np
import pytest

import capture
from capture import synthetic
from gt_helpers import backproject, depth_m as _depth_m, gt_array as _gt, intrinsics_K as _K

T, W, H = 3, 320, 240
ROOM = dict(scene="room", frames=T, width=W, height=H, queries=32)


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    return synthetic.render(tmp_path_factory.mktemp("room") / "clean", seed=41, noise=0.0, **ROOM)


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    return synthetic.render(tmp_path_factory.mktemp("room") / "noisy", seed=41, **ROOM)


def _poses(path):
    P = json.load(open(os.path.join(path, "meta.json")))["synthetic"]["camera_poses"]
    return [(np.array(p["R_wc"], float), np.array(p["center_m"], float)) for p in P]


def _ids(path):
    names = json.load(open(os.path.join(path, "gt", "objects.json")))["names"]
    return {v: int(k) for k, v in names.items()}


def _camera_step(poses, i, x):
    """Camera coordinates x (N, 3) at frame i of still world points -> theirs at frame i + 1."""
    (R0, C0), (R1, C1) = poses[i], poses[i + 1]
    return (R1 @ (R0.T @ x.T + (C0 - C1)[:, None])).T


def test_gt_flow_is_the_camera_motion_of_the_back_projected_points(clean):
    poses = _poses(clean)
    assert len(poses) == T + 1  # one past the last frame: the last frame's flow
    K = _K(clean)
    R0, C0 = poses[0]
    assert np.allclose(R0 @ R0.T, np.eye(3)) and abs(np.linalg.det(R0) - 1) < 1e-9
    for i in range(T):
        x, r, c = backproject(_depth_m(clean, i), K)
        assert len(r) > 0.9 * W * H  # a room: nearly every pixel returns
        zz = x[:, 2]
        expect = _camera_step(poses, i, x) - x
        f = _gt(clean, "flow", i)[r, c]
        assert np.isfinite(f).all()
        # the depth PNG's 1 mm rounding moves x by <= 0.5 mm; the flow by a rotation's share of it
        assert np.abs(f - expect).max() < 1e-4
        mag = np.linalg.norm(f, axis=1)
        assert 0.005 < mag.mean() < 0.05 and mag.max() > 0.01  # about a centimetre a frame
        assert 1.5 < zz.min() and zz.max() < 4.5
        # a hand-held camera: a few cm and under 2 degrees a frame, and not a pure translation
        (Ra, Ca), (Rb, Cb) = poses[i], poses[i + 1]
        step = np.linalg.norm(Cb - Ca)
        turn = np.degrees(np.arccos(np.clip((np.trace(Rb @ Ra.T) - 1) / 2, -1, 1)))
        assert 0.005 < step < 0.04 and 0.1 < turn < 2.0


def test_tracks_follow_the_camera_motion(clean):
    poses = _poses(clean)
    G = np.load(os.path.join(clean, "gt", "tracks.npz"))
    pts = G["points"].astype(np.float64)
    for i in range(T - 1):
        assert np.abs(_camera_step(poses, i, pts[i]) - pts[i + 1]).max() < 1e-5
    assert G["visible"][0].all()


def _runs(mask_row):
    """(start, length) of each run of True in a 1-D bool array."""
    d = np.diff(np.concatenate([[0], mask_row.astype(np.int8), [0]]))
    s, e = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    return s, e - s


def _thin_runs(lab, z, ids, K):
    """Widths (m) of the label runs along each row for the objects ``ids``, each converted at its
    depth, where the run has a nearer depth than the pixels just beside it (a structure the depth
    shows, not only the labels)."""
    out = []
    m = np.isin(lab, ids) & (z > 0)
    for row in range(lab.shape[0]):
        for s, n in zip(*_runs(m[row])):
            if s < 2 or s + n + 2 > lab.shape[1]:
                continue
            zr = np.median(z[row, s : s + n])
            beside = z[row, [s - 2, s + n + 1]]
            if (beside > zr + 0.1).all():
                out.append(n * zr / K[0, 0])
    return np.array(out)


def test_thin_structures_are_in_the_depth(clean, noisy):
    ids = _ids(clean)
    assert {"floor", "back_wall", "side_walls", "cabinet", "crate", "desk", "chair", "poles"} <= set(ids)
    objects = json.load(open(os.path.join(clean, "gt", "objects.json")))
    assert set(objects["static"]) == set(ids)  # a still room: only the camera moves
    K = _K(clean)
    lab, z = _gt(clean, "label", 0), _depth_m(clean, 0)
    for names, lo, hi in ((("poles",), 0.015, 0.07), (("desk", "chair"), 0.015, 0.05)):
        w = _thin_runs(lab, z, [ids[n] for n in names], K)
        assert len(w) > 100, names  # rows of poles and legs standing in front of the room
        assert lo < np.median(w) < hi, (names, np.median(w))
    # the three poles in one row of the image's upper half: 2-6 cm thick, at 1.5-3.4 m
    row = H // 3
    s, n = _runs(lab[row] == ids["poles"])
    assert len(s) == 3
    zr = np.array([np.median(z[row, a : a + b]) for a, b in zip(s, n)])
    assert (zr > 1.5).all() and (zr < 3.4).all()
    assert (0.01 < n * zr / K[0, 0]).all() and (n * zr / K[0, 0] < 0.08).all()
    # through the Kinect-class sensor model the thin structures keep most of their depth
    lab_n, z_n = _gt(noisy, "label", 0), _depth_m(noisy, 0)
    for name in ("poles", "desk", "chair"):
        seen = (lab_n == ids[name]) & (z_n > 0)
        assert seen.sum() > 0.5 * (lab == ids[name]).sum(), name
    w = _thin_runs(lab_n, z_n, [ids["poles"]], K)
    assert len(w) > 50 and np.median(w) < 0.08
    code = _gt(noisy, "sensor", 0)
    assert (code == 1).any()  # flying pixels, at the thin structures' edges among others


def test_reads_back_with_capture_open(noisy):
    rec = capture.open(noisy)
    assert len(rec) == T
    f = rec[1]
    assert f.depth.shape == (H, W) and f.color is not None
    meta = json.load(open(os.path.join(noisy, "meta.json")))["synthetic"]
    assert meta["scene"] == "room" and meta["sensor"] == "kinect"
