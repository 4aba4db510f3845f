"""Synthetic RGB-D recordings with exact scene-flow and track ground truth: a tabletop (the
default) and three room scenes seen through a Kinect-class sensor (``SCENES``, below ``_SCENE``).

A static pinhole depth camera looks down (about 50 degrees) at a table from about 0.85 m. On the
table: two static objects (a mug, a book) and the selectable movers of ``OBJECTS``:

* ``box``   rigid: slides back and forth and spins        (<= ~1.3 cm/frame at 15 fps)
* ``ball``  rigid: translates round a circle, fast        (2.5 cm/frame at 15 fps)
* ``cloth`` deformable grid mesh, lifted at one corner    (<= ~0.7 cm/frame at 15 fps)
* ``rod``   deformable tube whose centre line bends       (<= ~0.8 cm/frame at 15 fps)

Motions are defined in seconds, so per-frame motion scales with 1/fps. Each frame is rendered
with Open3D's ``RaycastingScene`` (CPU). The ground truth is exact: every pixel's ray hit is a
barycentric combination of its triangle's vertices, and the SAME combination of the vertices at
the next frame is where that surface point goes. Flow is written for every frame, the last
included (motion is defined one frame past the end).

Written layout (docs/formats.md: Open3D layout plus ``gt/``)::

    OUT/color/%06d.png          uint8 RGB (stored BGR by cv2)
    OUT/depth/%06d.png          uint16 millimetres, 0 = no return
    OUT/camera_intrinsic.json   Open3D PinholeCameraIntrinsic (intrinsic_matrix column-major)
    OUT/meta.json               {"fps", "depth_scale": 1000, "synthetic": {options, camera}}
    OUT/timestamps.txt          one time in seconds per frame
    OUT/gt/flow_%06d.npy        (H, W, 3) float32 metres, camera frame, NaN where no return
    OUT/gt/label_%06d.npy       (H, W) int16 object id, -1 no return, 0 table
    OUT/gt/tracks.npz           points (T, Q, 3) float32 m, visible (T, Q) bool,
                                label (Q,) int16, query_frame (Q,) int32
    OUT/gt/objects.json         {"names": {id: name}, "fps", "static": [...], "deformable": [...]}
    OUT/gt/sensor_%06d.npy      (H, W) uint8 sensor_noise.CODES, only with sensor="kinect"

The room scenes ("garment", "body", "room") are rendered by default through capture/sensor_noise.py's
model (depth-dependent correlated noise, lateral shifts, flying pixels, projector shadows,
dropout) and their textures are noise fixed in material coordinates, so that the colour moves
with the surface; the body scene writes no colour/.

Camera frame is OpenCV's (x right, y down, z forward); the world frame used for modelling has
the table top at z = 0, z up.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile

import numpy as np

from capture.errors import OptionError

__all__ = ["OBJECTS", "SCENES", "SENSORS", "render", "camera"]

OBJECTS = ("box", "ball", "cloth", "rod")
# Stress movers, never in the default selection (benchmarks/quality_suite.py renders them):
STRESS_OBJECTS = ("pebble", "sheet")

# Object ids are fixed by name so that labels mean the same thing whatever is selected.
_IDS = {
    "table": 0,
    "mug": 1,
    "book": 2,
    "box": 3,
    "ball": 4,
    "cloth": 5,
    "rod": 6,
    "pebble": 7,
    "sheet": 8,
    # the room scenes (SCENES): a wall, a floor, furniture, a garment held by hands, a body
    "wall": 9,
    "floor": 10,
    "bench": 11,
    "stand": 12,
    "garment": 13,
    "hands": 14,
    "body": 15,
    # the "room" scene: a still room filmed by a hand-held camera
    "back_wall": 16,
    "side_walls": 17,
    "cabinet": 18,
    "crate": 19,
    "desk": 20,
    "chair": 21,
    "poles": 22,
}
_STATIC = ("table", "mug", "book")
_DEFORMABLE = ("cloth", "rod", "sheet")

# Scenes: "tabletop" (the default, above) and two rooms seen by a level camera, both rendered by
# default through the Kinect-class sensor model of capture/sensor_noise.py (sensor="kinect"):
# * "garment": a shirt-like cloth held at its shoulders by two hands (with forearms, one of them
#   crossing in front of the cloth: an occluder with its own label and flow) lifted ~25 cm in
#   1 s while it swings and folds (two frames 1 s apart: ~23 cm of motion, up to ~36 cm), 1.1-1.6 m from the
#   camera (the shared real pair's shirt is at 1.5-1.8 m); a textured wall at 3.3 m, a carpet,
#   a dark bench and a wooden stand.
# * "body": a capsule body (torso, head, upper and lower arms and legs) walking away diagonally
#   while turning, ~13 cm/frame at 10 fps, 2.3-3.9 m from the camera, depth only (no colour/).
# * "room": a still room filmed by a hand-held camera (``_handheld``: 1-2.5 cm and 0.2-0.6 degrees
#   a frame at 10 fps, walking sideways while it looks at a point 2.2-3.2 m ahead: ~1 cm of flow
#   on average), 1.5-3.4 m from it: a floor, a back wall and two side walls, a cabinet and a
#   dark crate (boxes), a desk on four 4 cm legs, a chair on 2.5 cm legs with a slatted back and
#   three poles 6, 3 and 2 cm thick; textured colour. Every object is static in the world; the ground truth flow is the
#   camera's motion (each surface point's camera coordinates at the next frame minus these).
SCENES = ("tabletop", "garment", "body", "room")
_SCENE = {
    "tabletop": dict(
        static=_STATIC,
        movers=OBJECTS + STRESS_OBJECTS,
        default_movers=OBJECTS,
        ground="table",
        deformable=_DEFORMABLE,
        rig="tabletop",
        color=True,
        sensor="legacy",
        frames=30,
        fps=15.0,
        width=640,
        height=480,
    ),
    "garment": dict(
        static=("wall", "floor", "bench", "stand"),
        movers=("garment", "hands"),
        default_movers=("garment", "hands"),
        ground="wall",
        deformable=("garment",),
        rig="garment",
        color=True,
        sensor="kinect",
        frames=2,
        fps=1.0,
        width=640,
        height=480,
    ),
    "body": dict(
        static=("floor",),
        movers=("body",),
        default_movers=("body",),
        ground="floor",
        deformable=("body",),
        rig="body",
        color=False,
        sensor="kinect",
        frames=5,
        fps=10.0,
        width=600,
        height=500,
    ),
    "room": dict(
        static=("floor", "back_wall", "side_walls", "cabinet", "crate", "desk", "chair", "poles"),
        movers=(),
        default_movers=(),
        ground="floor",
        deformable=(),
        rig="room",
        color=True,
        sensor="kinect",
        frames=5,
        fps=10.0,
        width=640,
        height=480,
    ),
}
SENSORS = ("legacy", "kinect")

# Camera placement (world metres) and field of view (fx = fy = 0.8203 * width, as 525 / 640).
_CAM_TARGET = np.array([0.0, 0.12, 0.0])
_CAM_DISTANCE = 0.85
_CAM_ELEVATION_DEG = 50.0
_FOCAL_PER_WIDTH = 525.0 / 640.0

# Depth noise sigma(z) = A + B (z - 0.4)^2 metres (Kinect-like), scaled by `noise`.
_NOISE_A, _NOISE_B = 0.0012, 0.0019
_EDGE_JUMP_M = 0.015  # a depth jump this large to a 4-neighbour makes an edge pixel
_EDGE_DROP_P = 0.35  # chance an edge pixel returns nothing (at noise = 1)
_GRAZING_COS = 0.12  # |cos incidence| below this counts as grazing
_GRAZING_DROP_P = 0.6
_COLOR_NOISE = 2.0  # uint8 levels of colour noise (at noise = 1)
_COLOR_NOISE_SENSOR = 3.0  # the same with sensor="kinect"
_TRACK_VISIBLE_TOL_M = 0.005  # a track is visible when its ray hits it within this distance

_LIGHT = np.array([0.3, -0.4, 1.0]) / np.linalg.norm([0.3, -0.4, 1.0])
_AMBIENT = 0.35


# ----------------------------------------------------------------------------- meshes
# Each builder returns (vertices (V, 3) float64 metres, triangles (F, 3) int64). Crease edges
# get duplicated vertices so that averaged vertex normals stay correct for smooth shading.


def _grid(nu, nv):
    """Triangles of a (nu+1) x (nv+1) vertex grid, row-major: (2 nu nv, 3) int64."""
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    a = (i * (nv + 1) + j).ravel()
    b, c, d = a + (nv + 1), a + 1, a + nv + 2
    return np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])


def _box_mesh(size, n=2):
    """Axis-aligned box centred at 0, each face its own n x n grid. size (3,) metres."""
    half = np.asarray(size, float) / 2
    verts, tris = [], []
    s = np.linspace(-1, 1, n + 1)
    uu, vv = np.meshgrid(s, s, indexing="ij")
    for axis in range(3):
        for sign in (-1, 1):
            p = np.zeros((n + 1, n + 1, 3))
            a1, a2 = [k for k in range(3) if k != axis]
            p[..., axis] = sign
            p[..., a1], p[..., a2] = uu, vv
            t = _grid(n, n)
            if sign * (1 if (a2 - a1) % 3 == 1 else -1) < 0:  # outward winding
                t = t[:, ::-1]
            tris.append(t + sum(len(v) for v in verts))
            verts.append(p.reshape(-1, 3) * half)
    return np.concatenate(verts), np.concatenate(tris)


def _sphere_mesh(radius, n_lat=16, n_lon=32):
    """UV sphere centred at 0 (poles duplicated per longitude; harmless for ray casting)."""
    th = np.linspace(0, math.pi, n_lat + 1)
    ph = np.linspace(0, 2 * math.pi, n_lon + 1)
    t, p = np.meshgrid(th, ph, indexing="ij")
    v = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    return v * radius, _grid(n_lat, n_lon)


def _disc(center, radius, n, up):
    """Triangle fan disc at `center` (3,) with normal +z (up) or -z."""
    a = np.linspace(0, 2 * math.pi, n, endpoint=False)
    ring = np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros(n)], 1) + center
    v = np.concatenate([np.asarray(center, float)[None], ring])
    k = np.arange(n)
    t = np.stack([np.zeros(n, int), 1 + k, 1 + (k + 1) % n], 1)
    return v, (t if up else t[:, ::-1])


def _cylinder_mesh(radius, height, n=32):
    """Closed cylinder standing on z = 0, axis z."""
    a = np.linspace(0, 2 * math.pi, n + 1)
    z = np.array([0.0, height])
    zz, aa = np.meshgrid(z, a, indexing="ij")
    side = np.stack([radius * np.cos(aa), radius * np.sin(aa), zz], -1).reshape(-1, 3)
    ts = _grid(1, n)
    vt, tt = _disc([0, 0, height], radius, n, up=True)
    vb, tb = _disc([0, 0, 0], radius, n, up=False)
    v = np.concatenate([side, vt, vb])
    t = np.concatenate([ts, tt + len(side), tb + len(side) + len(vt)])
    return v, t


def _tube_topology(n_along, n_around):
    """Triangles of a tube: rings of n_around (+1 seam) vertices, then two end-cap centres."""
    side = _grid(n_along - 1, n_around)
    n_ring = n_around + 1
    c0 = n_along * n_ring
    c1 = c0 + 1
    k = np.arange(n_around)
    cap0 = np.stack([np.full(n_around, c0), k + 1, k], 1)
    last = (n_along - 1) * n_ring
    cap1 = np.stack([np.full(n_around, c1), last + k, last + k + 1], 1)
    return np.concatenate([side, cap0, cap1])


def _vertex_normals(v, t):
    """Area-weighted unit vertex normals. v (V, 3), t (F, 3) -> (V, 3)."""
    fn = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, t[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _rotate(R, p):
    """R (3, 3) applied to points p (N, 3) -> (N, 3). einsum, not BLAS: a (N,3)x(3,3) product
    through a threaded BLAS is slow and erratic on a busy 2-core machine."""
    return np.einsum("ij,nj->ni", R, p)


def _rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------- objects


class _Object:
    """One mesh with fixed topology whose vertices are a function of time.

    rest (V, 3) metres: material coordinates (texture moves with the surface).
    triangles (F, 3) int64. albedo (3,) in [0, 1]. `at(t)` -> (V, 3) world metres at t seconds.
    """

    def __init__(self, name, rest, triangles, albedo, motion, texture="checker", check=0.025, ir_drop=0.0):
        self.name, self.id = name, _IDS[name]
        self.rest = np.asarray(rest, float)
        self.triangles = np.asarray(triangles, np.int64)
        self.albedo = np.asarray(albedo, float)
        self.motion, self.texture, self.check = motion, texture, check
        # fraction of the surface in dark or shiny patches that return no depth (sensor="kinect")
        self.ir_drop = float(ir_drop)

    def at(self, t):
        return self.motion(self.rest, t)


def _rigid(R_of_t, c_of_t):
    return lambda rest, t: _rotate(R_of_t(t), rest) + c_of_t(t)


def _static(center, yaw=0.0):
    R = _rot_z(yaw)
    return lambda rest, t: _rotate(R, rest) + center


def _make_table():
    v, t = _box_mesh((1.6, 1.3, 0.04), n=1)
    return _Object("table", v, t, (0.62, 0.48, 0.34), _static(np.array([0.0, 0.05, -0.02])), texture="wood")


def _make_mug():
    v, t = _cylinder_mesh(0.04, 0.10)
    return _Object("mug", v, t, (0.85, 0.85, 0.80), _static(np.array([0.02, 0.55, 0.0])), check=0.02)


def _make_book():
    v, t = _box_mesh((0.16, 0.22, 0.03))
    return _Object("book", v, t, (0.20, 0.35, 0.70), _static(np.array([-0.46, 0.58, 0.015]), yaw=0.35), check=0.04)


def _make_box():
    # Slides along x (amplitude 0.1 m, period 4 s: <= 1.05 cm/frame at 15 fps) and spins about
    # z at 0.6 rad/s (corners +0.3 cm/frame).
    v, t = _box_mesh((0.10, 0.07, 0.06))
    w = 2 * math.pi / 4.0
    return _Object(
        "box",
        v,
        t,
        (0.85, 0.25, 0.20),
        _rigid(lambda s: _rot_z(0.3 + 0.6 * s), lambda s: np.array([0.2 + 0.1 * math.sin(w * s), 0.0, 0.03])),
    )


def _make_ball():
    # Translates (no spin: a sphere's spin is invisible to depth) round a circle of radius
    # 0.15 m at 0.375 m/s = 2.5 cm/frame at 15 fps.
    v, t = _sphere_mesh(0.035)
    w = 0.375 / 0.15
    return _Object(
        "ball",
        v,
        t,
        (0.95, 0.80, 0.15),
        _rigid(
            lambda s: np.eye(3),
            lambda s: np.array([-0.2 + 0.15 * math.cos(w * s), 0.25 + 0.15 * math.sin(w * s), 0.035]),
        ),
        check=0.015,
    )


def _make_cloth():
    # 0.28 m square, 1 cm grid, 4 mm above the table; the (+x, -y) corner rises to 0.12 m and
    # back with a 4 s period (<= 0.66 cm/frame at 15 fps), lifting a smooth fold with it.
    n, size, center = 28, 0.28, np.array([0.22, 0.35, 0.004])
    s = np.linspace(-size / 2, size / 2, n + 1)
    x, y = np.meshgrid(s, s, indexing="ij")
    rest = np.stack([x, y, np.zeros_like(x)], -1).reshape(-1, 3)
    corner = np.array([size / 2, -size / 2, 0.0])
    d = np.linalg.norm(rest - corner, axis=1)
    # raised-cosine falloff over 0.32 m: flat at the corner (a rounded tent, not a spike)
    weight = 0.5 * (1 + np.cos(math.pi * np.clip(d / 0.32, 0, 1)))
    inward = -corner[:2] / np.linalg.norm(corner[:2])  # from the corner to the centre
    w = 2 * math.pi / 4.0

    def motion(rest_, t):
        h = 0.12 * (0.5 - 0.5 * math.cos(w * t + math.pi / 3))
        out = rest_ + center
        out[:, 2] += h * weight
        # the lifted part slides inward, as a cloth that does not stretch much would
        out[:, :2] += (0.3 * h * weight)[:, None] * inward
        return out

    return _Object("cloth", rest, _grid(n, n), (0.30, 0.65, 0.35), motion, check=0.03)


def _make_rod():
    # Tube of radius 1.2 cm, length 0.3 m on the table; its centre line is a planar arc with
    # curvature k(t) = (2 / L) sin(2 pi t / 4 s), midpoint fixed (ends <= ~0.8 cm/frame).
    n_along, n_around, r, length = 61, 16, 0.012, 0.30
    center = np.array([-0.2, -0.15, r])
    s = np.linspace(-length / 2, length / 2, n_along)
    phi = np.linspace(0, 2 * math.pi, n_around + 1)
    ss, pp = np.meshgrid(s, phi, indexing="ij")
    rest_side = np.stack([ss, r * np.cos(pp), r * np.sin(pp)], -1).reshape(-1, 3)
    rest = np.concatenate([rest_side, [[s[0], 0, 0], [s[-1], 0, 0]]])
    s_v = rest[:, 0]
    w = 2 * math.pi / 4.0
    k_max = 2.0 / length

    def motion(rest_, t):
        k = k_max * math.sin(w * t)
        theta = k * s_v
        if abs(k) < 1e-6:
            cx, cy = s_v, 0.5 * k * s_v**2
        else:
            cx, cy = np.sin(theta) / k, (1 - np.cos(theta)) / k
        # the ring offset (a, b) = (y, z) of the rest pose lies along the normal (-sin, cos, 0)
        # and up (0, 0, 1) of the bent centre line: no twist.
        a, b = rest_[:, 1], rest_[:, 2]
        out = np.stack([cx - a * np.sin(theta), cy + a * np.cos(theta), b], 1)
        return out + center

    return _Object("rod", rest, _tube_topology(n_along, n_around), (0.55, 0.30, 0.75), motion, check=0.02)


def _make_pebble():
    # A small fast object: a 2 cm sphere (radius 1 cm) translating round a circle of radius
    # 0.12 m at 0.5 m/s = 3.3 cm/frame at 15 fps (more than the 4 cm / 2 truncation margin).
    v, t = _sphere_mesh(0.010, n_lat=10, n_lon=20)
    w = 0.5 / 0.12
    return _Object(
        "pebble",
        v,
        t,
        (0.90, 0.15, 0.60),
        _rigid(
            lambda s: np.eye(3),
            lambda s: np.array([0.05 + 0.12 * math.cos(w * s), -0.05 + 0.12 * math.sin(w * s), 0.010]),
        ),
        check=0.008,
    )


def _make_sheet():
    # A garment-like sheet (0.30 m square, 1.5 cm grid) flung up by one edge: the (+x) edge rises
    # to 0.30 m and back with a 0.6 s period while folding over (peak >= 10 cm/frame at 15 fps).
    n, size, center = 20, 0.30, np.array([-0.05, 0.05, 0.006])
    s = np.linspace(-size / 2, size / 2, n + 1)
    x, y = np.meshgrid(s, s, indexing="ij")
    rest = np.stack([x, y, np.zeros_like(x)], -1).reshape(-1, 3)
    u = (rest[:, 0] + size / 2) / size  # 0 at the fixed edge, 1 at the lifted one
    weight = u**2
    w = 2 * math.pi / 0.6

    def motion(rest_, t):
        h = 0.30 * (0.5 - 0.5 * math.cos(w * t))
        out = rest_ + center
        out[:, 2] += h * weight
        out[:, 0] -= 0.5 * h * weight  # folds back over itself rather than stretching
        return out

    return _Object("sheet", rest, _grid(n, n), (0.25, 0.45, 0.80), motion, check=0.04)


# ----------------------------------------------------------------------------- room scenes


def _capsule_mesh(radius, length, n_half=6, n_lon=20):
    """Capsule whose axis runs from (0, 0, 0) to (0, 0, length) (hemispherical caps)."""
    th = np.concatenate([np.linspace(0, math.pi / 2, n_half + 1), np.linspace(math.pi / 2, math.pi, n_half + 1)])
    ph = np.linspace(0, 2 * math.pi, n_lon + 1)
    t, p = np.meshgrid(th, ph, indexing="ij")
    v = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1) * radius
    v[: n_half + 1, :, 2] += length
    return v.reshape(-1, 3), _grid(len(th) - 1, n_lon)


def _rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _align_z(d):
    """The smallest rotation taking +z to the unit vector d."""
    d = np.asarray(d, float) / np.linalg.norm(d)
    v = np.cross([0.0, 0.0, 1.0], d)
    c = float(d[2])
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else _rot_x(math.pi)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def _articulated(name, parts, pose, albedo, texture, **kw):
    """One object made of rigid parts: parts [(name, verts (V, 3) local, tris)], pose(t) ->
    {part name: (R (3, 3), c (3,))}. Its rest coordinates are the parts' local coordinates offset
    apart (so that each part's texture is its own)."""
    rest, tris, sl, off = [], [], {}, 0
    for k, (pn, v, t) in enumerate(parts):
        rest.append(v + np.array([0.0, 0.0, 10.0 * k]))
        tris.append(t + off)
        sl[pn] = (slice(off, off + len(v)), np.array([0.0, 0.0, 10.0 * k]))
        off += len(v)

    def motion(rest_, t):
        out = np.empty_like(rest_)
        for pn, (R, c) in pose(t).items():
            s, o = sl[pn]
            out[s] = _rotate(R, rest_[s] - o) + c
        return out

    return _Object(name, np.concatenate(rest), np.concatenate(tris), albedo, motion, texture=texture, **kw)


def _make_wall():
    v, t = _box_mesh((5.0, 0.05, 3.4), n=1)
    return _Object("wall", v, t, (0.86, 0.85, 0.80), _static(np.array([0.0, 3.325, 1.6])), texture="plaster")


def _make_floor():
    v, t = _box_mesh((5.0, 3.6, 0.02), n=1)
    return _Object("floor", v, t, (0.30, 0.34, 0.52), _static(np.array([0.0, 1.5, -0.01])), texture="carpet")


def _make_bench():
    v, t = _box_mesh((0.9, 0.6, 0.45), n=2)
    return _Object(
        "bench", v, t, (0.13, 0.13, 0.14), _static(np.array([-1.25, 2.75, 0.225])), texture="leather", ir_drop=0.3
    )


def _make_stand():
    v, t = _box_mesh((0.6, 0.6, 0.75), n=2)
    return _Object("stand", v, t, (0.80, 0.64, 0.44), _static(np.array([1.2, 2.4, 0.375])), texture="woodgrain")


def _lift(t):
    """The garment scene's lift in [0, 0.75]: 0 at t = 0, 0.75 at t = 1 s, back to 0 at 2 s.

    0.75 gives the garment a mean motion of ~23 cm (up to ~36 cm) between the two frames 1 s
    apart, as the held-out real garment pair: a motion DIS optical flow (medium) still follows
    there, as on the real pair; at 1.0 it does not (docs/history.md §16)."""
    return 0.75 * (0.5 - 0.5 * math.cos(math.pi * t))


def _hands_at(t):
    s = _lift(t)
    left = np.array([-0.25, 1.45, 1.22]) + s * np.array([-0.06, -0.12, 0.27])
    right = np.array([0.25, 1.45, 1.22]) + s * np.array([-0.15, -0.06, 0.24])
    return left, right, s


def _make_garment():
    # A T-shaped shirt, 0.8 m across the sleeves, 0.7 m long, 1 cm grid, held at its shoulders
    # (u = -0.25, +0.25 on the top edge). Material coordinates (u, -v, 0): the print moves with it.
    du = 0.01
    us = np.round(np.arange(-0.40, 0.40 + du / 2, du), 6)
    vs = np.round(np.arange(0.0, 0.70 + du / 2, du), 6)
    uu, vv = np.meshgrid(us, vs, indexing="ij")
    rest = np.stack([uu, -vv, np.zeros_like(uu)], -1).reshape(-1, 3)
    tri = _grid(len(us) - 1, len(vs) - 1)
    U, V = rest[:, 0], -rest[:, 1]
    inside = (np.abs(U) <= 0.25 + 1e-9) | (V <= 0.22 + 1e-9)
    tri = tri[inside[tri].all(1)]

    def motion(rest_, t):
        hl, hr, s = _hands_at(t)
        u, v = rest_[:, 0], -rest_[:, 1]
        a = (u + 0.25) / 0.5
        top = hl[None] + a[:, None] * (hr - hl)[None]
        e = np.maximum(np.abs(u) - 0.25, 0.0)
        top[:, 2] -= 0.6 * e  # the sleeves droop
        d_h = float(np.linalg.norm(hr - hl))
        sag = 0.03 + 0.6 * max(0.5 - d_h, 0.0)  # the hands come closer: it sags
        bump = np.clip(1 - (u / 0.25) ** 2, 0, None)
        top[:, 2] -= sag * bump
        top[:, 1] -= 0.5 * sag * bump
        # hanging down from the top edge, the lower part swinging toward the camera (length
        # along v is kept: the centre line's angle grows linearly with v)
        k = max(0.6 * s / 0.7, 1e-6)
        dy = -(1 - np.cos(k * v)) / k
        dz = -np.sin(k * v) / k
        w = (v / 0.7) ** 2
        cx = 0.5 * (hl[0] + hr[0])
        x = top[:, 0] * (1 - w) + (cx + 0.95 * u) * w
        fold = (0.015 + 0.035 * s) * np.sin(2 * math.pi * u / 0.18 + 3.0 * s) * (0.3 + v / 0.7)
        return np.stack([x, top[:, 1] + dy + fold, top[:, 2] + dz], 1)

    return _Object("garment", rest, tri, (0.36, 0.38, 0.46), motion, texture="fabric")


def _make_hands():
    # Two hands gripping the shoulders from the front, each with a forearm; the right forearm runs
    # down and inward in front of the cloth (it occludes part of it).
    hv, ht = _sphere_mesh(0.045, 10, 20)
    av, at = _capsule_mesh(0.035, 0.30)
    parts = [("hand_l", hv, ht), ("hand_r", hv, ht), ("arm_l", av, at), ("arm_r", av, at)]
    front = np.array([0.0, -0.05, 0.0])

    def pose(t):
        hl, hr, s = _hands_at(t)
        dl = (1 - s) * np.array([-0.35, -0.25, -1.0]) + s * np.array([-0.6, 0.10, -0.8])
        dr = (1 - s) * np.array([-0.45, -0.45, -1.0]) + s * np.array([-0.7, -0.25, -0.75])
        return {
            "hand_l": (np.eye(3), hl + front),
            "hand_r": (np.eye(3), hr + front),
            "arm_l": (_align_z(dl), hl + front),
            "arm_r": (_align_z(dr), hr + front),
        }

    return _articulated("hands", parts, pose, (0.85, 0.64, 0.52), "skin")


_BODY_SPEED = 1.1  # m/s, walking away and to the right
_BODY_DIR = np.array([0.6, 0.8, 0.0])


def _make_body():
    # Capsules: torso, head, upper/lower arms and legs; a walk cycle at 0.9 Hz while the body
    # turns at 0.5 rad/s. Body axes: x right, y forward, z up.
    torso = _capsule_mesh(0.14, 0.42, 6, 24)
    head = _sphere_mesh(0.11, 12, 24)
    upper, lower = _capsule_mesh(0.045, 0.28), _capsule_mesh(0.04, 0.26)
    thigh, shin = _capsule_mesh(0.07, 0.42), _capsule_mesh(0.055, 0.42)
    parts = [("torso",) + torso, ("head",) + head]
    for side in ("l", "r"):
        parts += [
            (f"upper_{side}",) + upper,
            (f"lower_{side}",) + lower,
            (f"thigh_{side}",) + thigh,
            (f"shin_{side}",) + shin,
        ]
    p0 = np.array([-0.45, 2.75, 0.0])
    psi0 = math.atan2(-_BODY_DIR[0], _BODY_DIR[1])

    def pose(t):
        ph = 2 * math.pi * 0.9 * t
        Rb = _rot_z(psi0 + 0.5 * t)
        pelvis = p0 + _BODY_SPEED * t * _BODY_DIR + np.array([0.0, 0.0, 0.95 + 0.02 * math.cos(2 * ph)])
        out = {"torso": (Rb, pelvis), "head": (Rb, pelvis + _rotate(Rb, np.array([[0, 0, 0.68]]))[0])}
        for side, sg in (("l", -1.0), ("r", 1.0)):
            swing = -sg * math.sin(ph)  # arms and legs in antiphase
            sh = pelvis + _rotate(Rb, np.array([[0.21 * sg, 0.0, 0.40]]))[0]
            Ru = Rb @ _rot_y(0.12 * sg) @ _rot_x(math.pi + 0.55 * swing)
            el = sh + _rotate(Ru, np.array([[0.0, 0.0, 0.28]]))[0]
            Rl = Rb @ _rot_y(0.12 * sg) @ _rot_x(math.pi + 0.55 * swing + 0.35 + 0.25 * swing)
            hip = pelvis + _rotate(Rb, np.array([[0.10 * sg, 0.0, -0.02]]))[0]
            Rt = Rb @ _rot_x(math.pi - 0.45 * swing)
            kn = hip + _rotate(Rt, np.array([[0.0, 0.0, 0.42]]))[0]
            knee = 0.05 + 0.7 * max(0.0, math.sin(ph + (0.0 if sg < 0 else math.pi) - 0.6)) ** 2
            Rs = Rb @ _rot_x(math.pi - 0.45 * swing - knee)
            out.update(
                {
                    f"upper_{side}": (Ru, sh),
                    f"lower_{side}": (Rl, el),
                    f"thigh_{side}": (Rt, hip),
                    f"shin_{side}": (Rs, kn),
                }
            )
        return out

    return _articulated("body", parts, pose, (0.7, 0.6, 0.5), "skin")


def _make_floor_patch():
    # the body scene's floor: 2.3-3.9 m in front of the camera
    v, t = _box_mesh((3.2, 1.6, 0.02), n=1)
    return _Object("floor", v, t, (0.5, 0.5, 0.5), _static(np.array([0.0, 3.1, -0.01])), texture="carpet")


def _union(parts):
    """One mesh from boxes and cylinders placed in the world: parts [(kind, size, centre)] with
    kind "box" (size (3,) metres, centred at centre) or "cyl" ((radius, height), standing on
    centre)."""
    vs, ts, off = [], [], 0
    for kind, size, c in parts:
        v, t = _box_mesh(size, n=1) if kind == "box" else _cylinder_mesh(*size, n=24)
        vs.append(v + np.asarray(c, float))
        ts.append(t + off)
        off += len(v)
    return np.concatenate(vs), np.concatenate(ts)


# The room scene (rig "room": a camera 1.2 m up, looking along world +y, pitched 15 degrees down).
def _make_room_floor():
    v, t = _box_mesh((3.2, 3.6, 0.02), n=1)
    return _Object("floor", v, t, (0.58, 0.44, 0.32), _static(np.array([0.0, 1.35, -0.01])), texture="woodgrain")


def _make_back_wall():
    v, t = _box_mesh((3.2, 0.05, 2.8), n=1)
    return _Object("back_wall", v, t, (0.86, 0.84, 0.78), _static(np.array([0.0, 3.125, 1.4])), texture="plaster")


def _make_side_walls():
    v, t = _union([("box", (0.05, 3.6, 2.8), (s * 1.575, 1.35, 1.4)) for s in (-1, 1)])
    return _Object("side_walls", v, t, (0.74, 0.80, 0.86), _static(np.zeros(3)), texture="plaster")


def _make_cabinet():
    v, t = _box_mesh((0.6, 0.4, 1.1), n=2)
    return _Object("cabinet", v, t, (0.70, 0.55, 0.38), _static(np.array([-1.0, 2.85, 0.55])), texture="woodgrain")


def _make_crate():
    v, t = _box_mesh((0.45, 0.4, 0.4), n=2)
    return _Object(
        "crate", v, t, (0.16, 0.15, 0.15), _static(np.array([0.95, 2.0, 0.2])), texture="leather", ir_drop=0.2
    )


def _make_desk():
    # a 1.0 x 0.55 m top 74 cm up on four legs 4 cm square
    parts = [("box", (1.0, 0.55, 0.03), (0.0, 0.0, 0.735))]
    parts += [("box", (0.04, 0.04, 0.72), (sx * 0.46, sy * 0.235, 0.36)) for sx in (-1, 1) for sy in (-1, 1)]
    v, t = _union(parts)
    return _Object("desk", v, t, (0.62, 0.50, 0.36), _static(np.array([0.3, 2.6, 0.0])), texture="woodgrain")


def _make_chair():
    # a seat 45 cm up on four legs 2.5 cm square, two back posts, a top rail and two 2 cm slats
    parts = [("box", (0.42, 0.42, 0.03), (0.0, 0.0, 0.45))]
    parts += [("box", (0.025, 0.025, 0.435), (sx * 0.19, sy * 0.19, 0.2175)) for sx in (-1, 1) for sy in (-1, 1)]
    parts += [("box", (0.025, 0.025, 0.45), (sx * 0.19, 0.19, 0.69)) for sx in (-1, 1)]
    parts += [("box", (0.36, 0.02, 0.07), (0.0, 0.19, 0.88))]
    parts += [("box", (0.02, 0.02, 0.38), (sx * 0.06, 0.19, 0.655)) for sx in (-1, 1)]
    v, t = _union(parts)
    return _Object("chair", v, t, (0.72, 0.24, 0.16), _static(np.array([-0.35, 2.0, 0.0])), texture="leather")


def _make_poles():
    # floor-to-ceiling poles 6 and 3 cm thick, a lamp's 2 cm pole
    v, t = _union(
        [
            ("cyl", (0.03, 2.8), (-0.75, 2.3, 0.0)),
            ("cyl", (0.015, 2.8), (1.1, 2.75, 0.0)),
            ("cyl", (0.01, 1.7), (0.75, 1.7, 0.0)),
        ]
    )
    return _Object("poles", v, t, (0.82, 0.82, 0.84), _static(np.zeros(3)), texture="plaster")


def _look_at(C, target):
    """R_wc (OpenCV axes) of a camera at C looking at target, level (world z up)."""
    fwd = (target - C) / np.linalg.norm(target - C)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    return np.stack([right, np.cross(fwd, right), fwd])


def _handheld(seed, R0, C0):
    """The room scene's hand-held camera -> pose(t) = (R_wc (3, 3), C (3,) world metres) at t
    seconds, pose(0) = (R0, C0), its path drawn from ``seed``: as a person filming a room, it
    walks sideways at 0.12-0.22 m/s (with some drift along the view and up or down) while it
    keeps looking at a point 1.8-2.6 m ahead that itself drifts at up to 0.15 m/s, and rolls up
    to 2 degrees/s; plus shake (3 mm and 0.2 degrees at 1-3 Hz)."""
    rng = np.random.default_rng([int(seed), 0x48414E44])
    v = np.array([rng.choice([-1, 1]) * rng.uniform(0.12, 0.22), rng.uniform(-0.03, 0.03), rng.uniform(-0.08, 0.08)])
    target0 = C0 + rng.uniform(1.8, 2.6) * R0[2]
    w = np.array([rng.uniform(-0.15, 0.15), rng.uniform(-0.05, 0.05), 0.0])
    roll = math.radians(rng.uniform(-2, 2))
    f_t, ph_t = rng.uniform(1.5, 3.0, 3), rng.uniform(0, 2 * math.pi, 3)
    f_r, ph_r = rng.uniform(1.0, 2.5, 2), rng.uniform(0, 2 * math.pi, 2)

    def wobble(t, f, ph):
        return np.sin(2 * math.pi * f * t + ph) - np.sin(ph)

    def pose(t):
        C = C0 + _rotate(R0.T, (v * t + 0.003 * wobble(t, f_t, ph_t))[None])[0]
        target = target0 + _rotate(R0.T, (w * t)[None])[0]
        a = math.radians(0.2) * wobble(t, f_r, ph_r)  # shake about the camera's x and z
        return _rot_z(roll * t + a[1]) @ _rot_x(a[0]) @ _look_at(C, target), C

    return pose


def _world_motion(scene, pan, seed, cam):
    """The camera's motion, seen as the world moving before the rig's still camera -> (motion,
    pose): motion(t) = (R (3, 3), c (3,)), a world point p at t seconds (from frame 0) drawn at
    R p + c; pose(t) the moving camera's (R_wc, C), None without one. The pan (the tabletop's):
    c = (pan t, 0, 0); the room's hand-held camera (``_handheld``): the moving camera's
    coordinates R_wc(t) (p - C(t)) are the still one's R_wc0 (R p + c - C0)."""
    if scene != "room":
        return (lambda t: (np.eye(3), np.array([pan * t, 0.0, 0.0]))), None
    _, R0, C0 = cam
    pose = _handheld(seed, R0, C0)

    def motion(t):
        R_wc, C = pose(t)
        R = R0.T @ R_wc
        return R, C0 - _rotate(R, C[None])[0]

    return motion, pose


_MAKERS = {
    "table": _make_table,
    "mug": _make_mug,
    "book": _make_book,
    "box": _make_box,
    "ball": _make_ball,
    "cloth": _make_cloth,
    "rod": _make_rod,
    "pebble": _make_pebble,
    "sheet": _make_sheet,
    "wall": _make_wall,
    "floor": _make_floor,
    "bench": _make_bench,
    "stand": _make_stand,
    "garment": _make_garment,
    "hands": _make_hands,
    "body": _make_body,
    "back_wall": _make_back_wall,
    "side_walls": _make_side_walls,
    "cabinet": _make_cabinet,
    "crate": _make_crate,
    "desk": _make_desk,
    "chair": _make_chair,
    "poles": _make_poles,
}

# makers that differ by scene (the body scene's floor is a patch 2.3-3.9 m from the camera)
_SCENE_MAKERS = {("body", "floor"): _make_floor_patch, ("room", "floor"): _make_room_floor}


def _texture(obj, X):
    """Per-pixel texture factor from material coordinates X (N, 3) metres: (N,) in [0.6, 1] for
    the tabletop's textures; (N, 3) per channel for the room scenes' (fabric, plaster, carpet,
    leather, skin), noise textures fixed on the surface so that they move with it."""
    from capture.sensor_noise import fbm

    tex = obj.texture
    if tex == "woodgrain":
        grain = 0.8 + 0.2 * np.sin(X[:, 0] * 70.0 + 4.0 * np.sin(X[:, 1] * 9.0))
        return (grain * (0.85 + 0.3 * fbm(X / 0.05, 3, seed=obj.id)))[:, None] * np.ones(3)
    if tex == "fabric":
        # a printed cotton: a coloured mottled print at 1-8 cm, a fine weave at 4 mm
        big = fbm(X / 0.08, 4, seed=obj.id)
        hue = fbm(X / 0.12 + 7.0, 3, seed=obj.id + 1)
        weave = 0.93 + 0.07 * np.sin(X[:, 0] * 2 * math.pi / 0.004) * np.sin(X[:, 1] * 2 * math.pi / 0.004)
        lum = np.clip(0.75 + 2.2 * (big - 0.5), 0.25, 1.4) * weave
        tint = np.stack([1.0 + 1.2 * (hue - 0.5), np.ones_like(hue), 1.0 - 1.2 * (hue - 0.5)], 1)
        return lum[:, None] * tint
    if tex in ("plaster", "carpet", "leather", "skin"):
        scale, amp, octaves = {
            "plaster": (0.10, 0.5, 5),
            "carpet": (0.03, 1.2, 4),
            "leather": (0.04, 0.8, 3),
            "skin": (0.03, 0.4, 3),
        }[tex]
        n = fbm(X / scale, octaves, seed=obj.id)
        return np.clip(0.9 + amp * (n - 0.5), 0.3, 1.3)[:, None] * np.ones(3)
    if tex == "wood":
        return 0.8 + 0.2 * np.sin(X[:, 0] * 70.0 + 4.0 * np.sin(X[:, 1] * 9.0))
    c = np.floor(X / obj.check).astype(np.int64).sum(1) & 1
    return 0.7 + 0.3 * c


# ----------------------------------------------------------------------------- camera

# The room scenes' level cameras: (centre (3,) world metres, pitch down in degrees); they look
# along world +y.
_RIGS = {
    "garment": (np.array([0.0, 0.0, 1.2]), 4.0),
    "body": (np.array([0.0, 0.0, 0.95]), 0.0),
    "room": (np.array([0.0, 0.0, 1.2]), 15.0),
}


def camera(width, height, rig="tabletop"):
    """The renderer's camera -> (K (3, 3) float64, R_wc (3, 3), C (3,) world metres).

    A world point p has camera coordinates R_wc @ (p - C) (OpenCV axes). rig: "tabletop" (looking
    down at the table) or a room scene's level camera ("garment", "body", "room": the hand-held
    camera's pose at frame 0).
    """
    f = _FOCAL_PER_WIDTH * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    if rig != "tabletop":
        C, pitch = _RIGS[rig]
        p = math.radians(pitch)
        fwd = np.array([0.0, math.cos(p), -math.sin(p)])
        right = np.array([1.0, 0.0, 0.0])
        return K, np.stack([right, np.cross(fwd, right), fwd]), C.copy()
    el = math.radians(_CAM_ELEVATION_DEG)
    C = _CAM_TARGET + _CAM_DISTANCE * np.array([0.0, -math.cos(el), math.sin(el)])
    fwd = (_CAM_TARGET - C) / np.linalg.norm(_CAM_TARGET - C)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    return K, np.stack([right, down, fwd]), C


# ----------------------------------------------------------------------------- rendering


class _Scene:
    """Ray casting of the objects' meshes at one time; maps Open3D geometry ids to objects."""

    def __init__(self, objects, verts):
        import open3d as o3d

        self._o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene()
        self.by_gid, self.gid_of = {}, []
        for obj, v in zip(objects, verts):
            gid = self.scene.add_triangles(v.astype(np.float32), obj.triangles.astype(np.uint32))
            self.by_gid[gid] = obj
            self.gid_of.append(gid)

    def cast(self, rays):
        """rays (N, 6) float32 -> (t_hit (N,), gid (N,) int64 (-1 miss), prim (N,), uv (N, 2))."""
        r = self.scene.cast_rays(self._o3d.core.Tensor(np.ascontiguousarray(rays, np.float32)))
        t = r["t_hit"].numpy()
        gid = r["geometry_ids"].numpy().astype(np.int64)
        hit = np.isfinite(t)
        gid[~hit] = -1
        prim = np.where(hit, r["primitive_ids"].numpy().astype(np.int64), -1)
        return t, gid, prim, r["primitive_uvs"].numpy().astype(np.float64)


def _barycentric_points(verts, triangles, prim, uv):
    """Hit points: (1-u-v) v0 + u v1 + v v2 of triangles[prim]. verts (V, k) -> (N, k)."""
    idx = triangles[prim]
    u, v = uv[:, 0:1], uv[:, 1:2]
    return (1 - u - v) * verts[idx[:, 0]] + u * verts[idx[:, 1]] + v * verts[idx[:, 2]]


def _pixel_rays(K, R_wc, C, width, height):
    """World-space rays through every pixel centre, direction scaled so t_hit is camera z.

    -> (H*W, 6) float32, row-major over (row, col).
    """
    rows, cols = np.mgrid[0:height, 0:width]
    d_cam = np.stack([(cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1], np.ones_like(cols, float)], -1).reshape(
        -1, 3
    )
    d_w = _rotate(R_wc.T, d_cam)
    return np.concatenate([np.broadcast_to(C, d_w.shape), d_w], 1).astype(np.float32)


def _edge_mask(z):
    """(H, W) bool: pixels with a 4-neighbour depth jump > _EDGE_JUMP_M (misses count as far)."""
    zz = np.where(np.isfinite(z), z, 1e3)
    jump = np.zeros(z.shape, bool)
    dv = np.abs(np.diff(zz, axis=0)) > _EDGE_JUMP_M
    dh = np.abs(np.diff(zz, axis=1)) > _EDGE_JUMP_M
    jump[1:] |= dv
    jump[:-1] |= dv
    jump[:, 1:] |= dh
    jump[:, :-1] |= dh
    return jump & np.isfinite(z)


def _render_frame(objs, verts, verts_next, cam, rays, d_unit, width, height, noise, rng, sensor=None):
    """Render one frame -> dict of color (H,W,3) uint8 RGB, depth_mm (H,W) uint16,
    flow (H,W,3) float32 m, label (H,W) int16, and the raw hits (gid, prim, uv, gid->object).

    rays (H*W, 6) float32 world rays; d_unit (H*W, 3) their unit directions. sensor: None (the
    tabletop's own noise and missing pixels) or a sensor_noise.SensorModel (then also ``code``,
    (H, W) uint8 sensor_noise.CODES).
    """
    K, R_wc, C = cam
    scene = _Scene(objs, verts)
    _, gid, prim, uv = scene.cast(rays)
    n_pix = width * height
    hit = gid >= 0
    # work on the hit pixels only, grouped by object (contiguous slices)
    hits = np.flatnonzero(hit)
    hits = hits[np.argsort(gid[hits], kind="stable")]
    n_hit = len(hits)
    p_c, f_c = np.empty((n_hit, 3)), np.empty((n_hit, 3))
    shade_c, cos_c = np.empty((n_hit, 3)), np.empty(n_hit)
    lab_c = np.empty(n_hit, np.int16)
    dark_c = np.zeros(n_hit, bool)
    bounds = np.searchsorted(gid[hits], scene.gid_of + [scene.gid_of[-1] + 1])
    for k, obj in enumerate(objs):
        sl = slice(bounds[k], bounds[k + 1])
        if sl.start == sl.stop:
            continue
        pix = hits[sl]
        pr, w, tri = prim[pix], uv[pix], obj.triangles
        v0 = verts[k]
        p0 = _barycentric_points(v0, tri, pr, w)
        p1 = _barycentric_points(verts_next[k], tri, pr, w)
        p_c[sl] = _rotate(R_wc, p0 - C)
        f_c[sl] = _rotate(R_wc, p1 - p0)
        lab_c[sl] = obj.id
        # shading: smooth normal turned to the camera, lambertian + ambient, material texture
        d = d_unit[pix]
        n = _barycentric_points(_vertex_normals(v0, tri), tri, pr, w)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        n[np.einsum("ij,ij->i", n, d) > 0] *= -1
        a, b, c = (v0[tri[pr, j]] for j in range(3))
        fn = np.cross(b - a, c - a)
        fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
        cos_c[sl] = np.abs(np.einsum("ij,ij->i", fn, d))
        X = _barycentric_points(obj.rest, tri, pr, w)
        lam = _AMBIENT + (1 - _AMBIENT) * np.clip(np.einsum("ij,j->i", n, _LIGHT), 0, None)
        tex = _texture(obj, X)
        if tex.ndim == 1:
            shade_c[sl] = obj.albedo * (tex * lam)[:, None]
        else:
            shade_c[sl] = obj.albedo * tex * lam[:, None]
        if sensor is not None and obj.ir_drop > 0:
            dark_c[sl] = _dark_patches(X, obj)
    p_cam = np.full((n_pix, 3), np.nan)
    flow = np.full((n_pix, 3), np.nan)
    label = np.full(n_pix, -1, np.int16)
    shade = np.zeros((n_pix, 3))
    cos_inc = np.ones(n_pix)
    p_cam[hits], flow[hits], label[hits], shade[hits], cos_inc[hits] = (p_c, f_c, lab_c, shade_c, cos_c)

    z = p_cam[:, 2].reshape(height, width)
    if sensor is not None:
        dark = np.zeros(n_pix, bool)
        dark[hits] = dark_c
        return _sensor_frame(
            scene,
            p_cam,
            flow,
            label,
            shade,
            cos_inc,
            dark,
            hit,
            cam,
            width,
            height,
            noise,
            rng,
            sensor,
            (gid, prim, uv, scene.by_gid),
        )
    # Missing returns, as a depth camera has them: some edge pixels and grazing-angle pixels.
    drop = np.zeros(n_pix, bool)
    if noise > 0:
        q = min(noise, 1.0)
        drop |= _edge_mask(z).ravel() & (rng.random(n_pix) < _EDGE_DROP_P * q)
        drop |= hit & (cos_inc < _GRAZING_COS) & (rng.random(n_pix) < _GRAZING_DROP_P * q)
    valid = hit & ~drop
    zf = z.ravel()
    sigma = _NOISE_A + _NOISE_B * (zf - 0.4) ** 2
    zn = zf + noise * sigma * rng.standard_normal(n_pix)
    depth_mm = np.zeros(n_pix, np.uint16)
    depth_mm[valid] = np.clip(np.rint(zn[valid] * 1000.0), 1, 65535).astype(np.uint16)
    flow[~valid] = np.nan
    label[~valid] = -1
    color = np.clip(shade * 255.0 + noise * _COLOR_NOISE * rng.standard_normal((n_pix, 3)), 0, 255)
    color[~hit] = 0
    return {
        "color": np.rint(color).astype(np.uint8).reshape(height, width, 3),
        "depth_mm": depth_mm.reshape(height, width),
        "flow": flow.astype(np.float32).reshape(height, width, 3),
        "label": label.reshape(height, width),
        "hit": (gid, prim, uv, scene.by_gid),
    }


_DARK_CACHE = {}


def _dark_patches(X, obj):
    """(N,) bool: the points of `obj`'s surface (material coordinates X) in its dark or shiny
    patches, blobs of ~8 cm covering about obj.ir_drop of the surface."""
    from capture.sensor_noise import fbm

    key = (obj.id, obj.ir_drop)
    if key not in _DARK_CACHE:  # the level that ir_drop of the noise's values exceed
        probe = np.random.default_rng(12345).uniform(-5, 5, (20000, 3))
        _DARK_CACHE[key] = float(np.quantile(fbm(probe, 3, seed=obj.id + 101), 1 - obj.ir_drop))
    return fbm(X / 0.08, 3, seed=obj.id + 101) > _DARK_CACHE[key]


def _sensor_frame(scene, p_cam, flow, label, shade, cos_inc, dark, hit, cam, width, height, noise, rng, model, raw):
    """The Kinect-class sensor model (capture/sensor_noise.py) on a clean frame; ``noise``
    scales the axial noise and the artefacts' probabilities (0: exact depth, no artefacts)."""
    from capture import sensor_noise

    K, R_wc, C = cam
    n_pix = width * height
    q = min(noise, 1.0)
    m = sensor_noise.SensorModel(
        **{
            **model.to_dict(),
            "axial_mm": model.axial_mm * noise,
            "flying": model.flying * q,
            "edge_drop": model.edge_drop * q,
            "grazing_cos": model.grazing_cos * (q > 0),
            "lateral_px": model.lateral_px * q,
            "border_px": model.border_px if q > 0 else (0, 0, 0, 0),
        }
    )
    # the projector's shadow: the projector sits baseline_m to the camera's right; a surface point
    # it cannot see (another surface in between) gets no pattern, so no depth
    shadow = np.zeros(n_pix, bool)
    if q > 0 and model.baseline_m > 0:
        P = C + _rotate(R_wc.T, p_cam[hit])
        proj = C + model.baseline_m * R_wc[0]
        d = P - proj
        t, _, _, _ = scene.cast(np.concatenate([np.broadcast_to(proj, d.shape), d], 1).astype(np.float32))
        dist = np.linalg.norm(d, axis=1)
        shadow[np.flatnonzero(hit)] = np.isfinite(t) & (t * dist < dist - 0.01)
    z = p_cam[:, 2].reshape(height, width)
    res = sensor_noise.apply(
        z,
        cos_inc.reshape(height, width),
        K[0, 0],
        rng,
        m,
        shadow=shadow.reshape(height, width) if q > 0 else None,
        dark=dark.reshape(height, width) if q > 0 else None,
    )
    src = res["source"].ravel()
    ok = src >= 0
    depth_mm = np.zeros(n_pix, np.uint16)
    depth_mm[ok] = np.clip(np.rint(res["depth"].ravel()[ok] * 1000.0), 1, 65535).astype(np.uint16)
    flow_m = np.full((n_pix, 3), np.nan)
    flow_m[ok] = flow[src[ok]]
    lab = np.full(n_pix, -1, np.int16)
    lab[ok] = label[src[ok]]
    color = np.clip(shade * 255.0 + noise * _COLOR_NOISE_SENSOR * rng.standard_normal((n_pix, 3)), 0, 255)
    color[~hit] = 0
    return {
        "color": np.rint(color).astype(np.uint8).reshape(height, width, 3),
        "depth_mm": depth_mm.reshape(height, width),
        "flow": flow_m.astype(np.float32).reshape(height, width, 3),
        "label": lab.reshape(height, width),
        "code": res["code"],
        "hit": raw,
    }


# ----------------------------------------------------------------------------- tracks


def _sample_queries(objs, gid_to_obj, gid, prim, uv, valid, n_queries, rng, static=_STATIC, ground="table"):
    """Query points on visible surfaces at frame 0 -> (object index (Q,), prim (Q,), uv (Q,2)).

    Movers and deformables share 80 % of the queries equally; the ground object (the table) 10 %,
    the other static objects 5 % each; a shortfall (too few visible pixels) goes to the ground.
    """
    idx_of = {id(o): k for k, o in enumerate(objs)}
    movers = [o for o in objs if o.name not in static]
    quota = {}
    for o in objs:
        if o.name == ground:
            quota[o.name] = 0.10 if movers else 0.80
        elif o.name in static:
            quota[o.name] = 0.05 if movers else 0.10
        else:
            quota[o.name] = 0.80 / len(movers)
    counts = {n: int(round(q * n_queries)) for n, q in quota.items()}
    counts[ground] += n_queries - sum(counts.values())
    pix_of = {}
    for g, o in gid_to_obj.items():
        pix_of[o.name] = np.flatnonzero((gid == g) & valid)
    order = [o for o in objs if o.name != ground] + [o for o in objs if o.name == ground]
    picked_obj, picked_pix = [], []
    spare = 0
    for o in order:
        want = counts[o.name] + (spare if o.name == ground else 0)
        pool = pix_of.get(o.name, np.zeros(0, np.int64))
        take = min(want, len(pool))
        spare += want - take if o.name != ground else 0
        sel = rng.choice(pool, size=take, replace=False) if take else pool[:0]
        picked_pix.append(np.sort(sel))
        picked_obj.append(np.full(take, idx_of[id(o)]))
    pix = np.concatenate(picked_pix).astype(np.int64)
    return np.concatenate(picked_obj).astype(np.int64), prim[pix], uv[pix]


def _track_positions(objs, verts, q_obj, q_prim, q_uv):
    """World positions (Q, 3) of the queries for one frame's vertices."""
    out = np.zeros((len(q_obj), 3))
    for k, obj in enumerate(objs):
        m = q_obj == k
        if m.any():
            out[m] = _barycentric_points(verts[k], obj.triangles, q_prim[m], q_uv[m])
    return out


def _track_visible(objs, verts, p_world, q_obj, cam, width, height):
    """(Q,) bool: inside the image, and the ray through the exact projection hits the same
    object within _TRACK_VISIBLE_TOL_M of the point."""
    K, R_wc, C = cam
    pc = _rotate(R_wc, p_world - C)
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * pc[:, 0] / z + K[0, 2]
        v = K[1, 1] * pc[:, 1] / z + K[1, 2]
    inside = (z > 1e-6) & (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)
    scene = _Scene(objs, verts)
    d = p_world - C
    rays = np.concatenate([np.broadcast_to(C, d.shape), d], 1)
    t, gid, _, _ = scene.cast(rays.astype(np.float32))
    ids = np.array([scene.by_gid[g].id if g >= 0 else -1 for g in gid])
    obj_ids = np.array([objs[k].id for k in q_obj])
    hit_pt = C + np.where(np.isfinite(t), t, 0.0)[:, None] * d
    close = np.linalg.norm(hit_pt - p_world, axis=1) < _TRACK_VISIBLE_TOL_M
    return inside & (ids == obj_ids) & close & np.isfinite(t)


# ----------------------------------------------------------------------------- API


def _check_options(frames, fps, width, height, noise, objects, queries, allowed=OBJECTS + STRESS_OBJECTS):
    def is_int(x):
        return isinstance(x, (int, np.integer)) and not isinstance(x, bool)

    if not is_int(frames) or frames < 2:
        raise OptionError(f"synthetic.render: frames must be an integer >= 2, got {frames!r}")
    if not isinstance(fps, (int, float, np.number)) or not math.isfinite(fps) or fps <= 0:
        raise OptionError(f"synthetic.render: fps must be a positive number, got {fps!r}")
    for name, val in (("width", width), ("height", height)):
        if not is_int(val) or val < 8:
            raise OptionError(f"synthetic.render: {name} must be an integer >= 8 pixels, got {val!r}")
    if not isinstance(noise, (int, float, np.number)) or not math.isfinite(noise) or noise < 0:
        raise OptionError(f"synthetic.render: noise must be a finite number >= 0, got {noise!r}")
    if not is_int(queries) or queries < 1:
        raise OptionError(f"synthetic.render: queries must be an integer >= 1, got {queries!r}")
    if isinstance(objects, str):
        objects = tuple(s.strip() for s in objects.split(",") if s.strip())
    objects = tuple(objects)
    for o in objects:
        if o not in allowed:
            raise OptionError(f"synthetic.render: unknown object {o!r}; choose from {allowed}")
    if len(set(objects)) != len(objects):
        raise OptionError(f"synthetic.render: objects listed twice in {objects}")
    return objects


def _prepare_out(out, overwrite):
    out = os.path.abspath(os.fspath(out))
    if os.path.exists(out):
        non_empty = not os.path.isdir(out) or bool(os.listdir(out))
        if non_empty and not overwrite:
            raise FileExistsError(
                f"synthetic.render: {out} exists and is not empty (pass overwrite=True to replace it)"
            )
    parent = os.path.dirname(out)
    os.makedirs(parent, exist_ok=True)
    return out, parent


def _imwrite(path, img):
    import cv2

    if not cv2.imwrite(path, img):
        raise OSError(f"synthetic.render: could not write {path}")


def _write_json(path, obj):
    with open(path, "w") as f:
        json.dump(obj, f, indent=2)


def _hole_mask(height, width, fraction, rng):
    """(H, W) bool: random discs covering about ``fraction`` of the image, as a depth camera loses
    whole patches (dark or shiny surfaces, IR interference): sensor_noise.hole_discs."""
    from capture.sensor_noise import hole_discs

    return hole_discs(height, width, fraction, rng)


def render(
    out,
    *,
    frames=None,
    fps=None,
    width=None,
    height=None,
    seed=0,
    noise=1.0,
    objects=None,
    overwrite=False,
    progress=False,
    queries=256,
    holes=0.0,
    pan=0.0,
    start=0.0,
    scene="tabletop",
    sensor=None,
    sensor_options=None,
    color=None,
) -> str:
    """Render a synthetic RGB-D recording with exact GT into folder `out`.

    frames: number of frames T (>= 2); fps: frames per second (motions are in m/s, so per-frame
    motion is speed / fps); width, height: image size in pixels; seed: noise, missing pixels and
    track sampling; noise: scale of depth noise, missing pixels and colour noise (0 = clean);
    objects: movers from ``OBJECTS`` or ``STRESS_OBJECTS`` (the table, mug and book are always
    there); holes: fraction of each frame's pixels lost in random discs (0 = none); pan: the
    camera's speed in m/s along the world -x axis (the whole scene moves +x in its view, and
    the ground truth flow is in the camera frame, so "static" objects then move); start: the
    scene time of frame 0 in seconds (the motions are functions of time: a later start shows a
    mover mid-motion, e.g. the sheet already lifted off the table); queries: Q
    track query points sampled at frame 0. The recording is written to a temporary folder
    beside `out` and renamed into place; an existing non-empty `out` raises FileExistsError
    unless overwrite=True. Returns the absolute path of `out`.

    scene: one of ``SCENES`` ("tabletop", "garment", "body", "room"; see _SCENE): its statics and
    movers (objects then selects among the scene's movers), its camera, whether it has colour,
    and its defaults for frames, fps, width, height (None: the scene's; the tabletop's are
    30, 15, 640, 480) and sensor. sensor: "legacy" (the tabletop's own depth noise and missing
    pixels, the default there) or "kinect" (capture/sensor_noise.py: depth-dependent correlated
    noise, lateral shifts, flying pixels at edges, the projector's shadow, edge / grazing /
    dark-patch dropout and `holes` discs; it also writes gt/sensor_%06d.npy, uint8
    sensor_noise.CODES); sensor_options: SensorModel fields overriding the model's defaults
    (e.g. {"disparity_step": 0.125}). With sensor="kinect" noise scales the axial noise and
    the artefacts' probabilities (0: exact depth). Ground truth with sensor="kinect": each
    measured pixel carries the flow and label of the true surface point it measures (for a
    flying pixel: the surface whose clean depth is nearer its blended depth); missing returns
    have NaN flow and label -1. The "room" scene's camera moves (seed draws its path, pan is not
    used there): meta.json's ``synthetic.camera_poses`` holds its pose at each frame and one past
    the last ({"R_wc", "center_m"}: camera coordinates R_wc (p - center_m) of a world point p).
    color: None (the scene's own: every scene but the body has colour), False (depth only: no
    color/ folder, as a depth-only sensor records; meta.json's ``synthetic.color`` says false) or
    True.
    """
    if scene not in _SCENE:
        raise OptionError(f"synthetic.render: unknown scene {scene!r}; choose from {SCENES}")
    sc = _SCENE[scene]
    frames = sc["frames"] if frames is None else frames
    fps = sc["fps"] if fps is None else fps
    width = sc["width"] if width is None else width
    height = sc["height"] if height is None else height
    objects = sc["default_movers"] if objects is None else objects
    sensor = sc["sensor"] if sensor is None else sensor
    if color is not None and not isinstance(color, (bool, np.bool_)):
        raise OptionError(f"synthetic.render: color must be True, False or None, got {color!r}")
    has_color = bool(sc["color"] if color is None else color)
    if sensor not in SENSORS:
        raise OptionError(f"synthetic.render: unknown sensor {sensor!r}; choose from {SENSORS}")
    objects = _check_options(frames, fps, width, height, noise, objects, queries, sc["movers"])
    if width * height > 4096 * 4096:  # refused before any allocation (100000 x 100000: 149 GiB a frame)
        raise OptionError(
            f"synthetic.render: {width}x{height} is {width * height / 1e6:.0f} megapixels a frame; "
            "at most 16.8 (4096x4096)"
        )
    for name, val in (("holes", holes), ("pan", pan), ("start", start)):
        if not isinstance(val, (int, float, np.number)) or not math.isfinite(val):
            raise OptionError(f"synthetic.render: {name} must be a finite number, got {val!r}")
    if not 0 <= holes < 1:
        raise OptionError(f"synthetic.render: holes must be a fraction in [0, 1), got {holes!r}")
    model = None
    if sensor == "kinect":
        from capture.sensor_noise import SensorModel

        opts = dict(sensor_options or {})
        fields = set(SensorModel.__dataclass_fields__) - {"holes"}  # holes is render's own option
        unknown = set(opts) - fields
        if unknown:
            raise OptionError(
                f"synthetic.render: unknown sensor option(s) {sorted(unknown)}; choose from {sorted(fields)}"
            )
        for k, v in opts.items():
            n_seq = {"range_m": 2, "border_px": 4}.get(k)
            vals = v if n_seq else [v]
            if n_seq and (not isinstance(v, (list, tuple)) or len(v) != n_seq):
                raise OptionError(
                    f"synthetic.render: sensor option {k} must be a sequence of {n_seq} numbers, got {v!r}"
                )
            if not all(
                isinstance(x, (int, float, np.number)) and not isinstance(x, bool) and math.isfinite(x) and x >= 0
                for x in vals
            ):
                raise OptionError(f"synthetic.render: sensor option {k} must be a finite number >= 0, got {v!r}")
        model = SensorModel(**{**opts, "holes": float(holes)})
    elif sensor_options:
        raise OptionError("synthetic.render: sensor_options need sensor='kinect'")
    out, parent = _prepare_out(out, overwrite)
    import cv2

    names = list(sc["static"]) + [o for o in sc["movers"] if o in objects]
    objs = [_SCENE_MAKERS.get((scene, n), _MAKERS[n])() for n in names]
    cam = camera(width, height, sc["rig"])
    K = cam[0]
    rays = _pixel_rays(*cam, width, height)
    d_unit = rays[:, 3:].astype(np.float64)
    d_unit /= np.linalg.norm(d_unit, axis=1, keepdims=True)
    rng = np.random.default_rng(seed)

    tmp = tempfile.mkdtemp(prefix="." + os.path.basename(out) + ".tmp-", dir=parent)
    try:
        for sub in ("color", "depth", "gt"):
            if sub != "color" or has_color:
                os.makedirs(os.path.join(tmp, sub))
        it = range(frames)
        if progress:
            from tqdm import tqdm

            it = tqdm(it, desc="render", unit="frame")
        motion, pose = _world_motion(scene, pan, seed, cam)  # the camera's, seen as the scene moving

        def placed(t):
            R, c = motion(t)
            return [_rotate(R, o.at(start + t)) + c for o in objs]

        verts_next = [o.at(start) for o in objs]
        track_pts = np.zeros((frames, queries, 3), np.float32)
        track_vis = np.zeros((frames, queries), bool)
        q = None
        for i in it:
            verts = verts_next
            verts_next = placed((i + 1) / fps)
            fr = _render_frame(objs, verts, verts_next, cam, rays, d_unit, width, height, noise, rng, sensor=model)
            if holes > 0 and model is None:  # the sensor model draws its own discs
                lost = _hole_mask(height, width, holes, rng)
                fr["depth_mm"][lost] = 0
                fr["flow"][lost] = np.nan
                fr["label"][lost] = -1
            if q is None:
                gid, prim, uv, gid_to_obj = fr["hit"]
                q = _sample_queries(
                    objs,
                    gid_to_obj,
                    gid,
                    prim,
                    uv,
                    fr["depth_mm"].ravel() > 0,
                    queries,
                    rng,
                    sc["static"],
                    sc["ground"],
                )
                if len(q[0]) < queries:
                    raise OptionError(
                        f"synthetic.render: only {len(q[0])} visible pixels "
                        f"for {queries} track queries; use a larger image"
                    )
            pw = _track_positions(objs, verts, *q)
            track_pts[i] = _rotate(cam[1], pw - cam[2])
            track_vis[i] = _track_visible(objs, verts, pw, q[0], cam, width, height)
            stem = f"{i:06d}"
            if has_color:
                _imwrite(os.path.join(tmp, "color", stem + ".png"), cv2.cvtColor(fr["color"], cv2.COLOR_RGB2BGR))
            if model is not None:
                np.save(os.path.join(tmp, "gt", f"sensor_{stem}.npy"), fr["code"])
            _imwrite(os.path.join(tmp, "depth", stem + ".png"), fr["depth_mm"])
            np.save(os.path.join(tmp, "gt", f"flow_{stem}.npy"), fr["flow"])
            np.save(os.path.join(tmp, "gt", f"label_{stem}.npy"), fr["label"])

        q_label = np.array([objs[k].id for k in q[0]], np.int16)
        np.savez(
            os.path.join(tmp, "gt", "tracks.npz"),
            points=track_pts,
            visible=track_vis,
            label=q_label,
            query_frame=np.zeros(queries, np.int32),
        )
        _write_json(
            os.path.join(tmp, "gt", "objects.json"),
            {
                "names": {str(o.id): o.name for o in objs},
                "fps": float(fps),
                "static": [o.name for o in objs if o.name in sc["static"]],
                "deformable": [o.name for o in objs if o.name in sc["deformable"]],
            },
        )
        _write_json(
            os.path.join(tmp, "camera_intrinsic.json"),
            {
                "width": int(width),
                "height": int(height),
                "intrinsic_matrix": [float(x) for x in K.T.ravel()],  # column-major
            },
        )
        _write_json(
            os.path.join(tmp, "meta.json"),
            {
                "fps": float(fps),
                "depth_scale": 1000,
                "synthetic": {
                    "frames": int(frames),
                    "fps": float(fps),
                    "width": int(width),
                    "height": int(height),
                    "seed": int(seed),
                    "noise": float(noise),
                    "objects": list(objects),
                    "queries": int(queries),
                    "holes": float(holes),
                    "pan_m_per_s": float(pan),
                    "start_s": float(start),
                    "camera_R_wc": cam[1].tolist(),
                    "camera_center_m": cam[2].tolist(),
                },
            },
        )
        if scene != "tabletop" or model is not None or not has_color:  # the tabletop's meta.json stays as it was
            meta_path = os.path.join(tmp, "meta.json")
            meta = json.load(open(meta_path))
            meta["synthetic"].update(
                scene=scene,
                sensor=sensor,
                color=has_color,
                sensor_model=model.to_dict() if model is not None else None,
            )
            if pose is not None:  # the hand-held camera: frames + 1 poses (the last frame's flow)
                meta["synthetic"]["camera_poses"] = [
                    {"R_wc": R.tolist(), "center_m": C.tolist()} for R, C in (pose(i / fps) for i in range(frames + 1))
                ]
            _write_json(meta_path, meta)
        with open(os.path.join(tmp, "timestamps.txt"), "w") as f:
            f.writelines(f"{i / fps!r}\n" for i in range(frames))

        if os.path.lexists(out):
            if os.path.isdir(out) and not os.path.islink(out):
                shutil.rmtree(out)
            else:
                os.remove(out)
        from capture.files import default_mode

        default_mode(tmp, directory=True)
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
