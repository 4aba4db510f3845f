"""Cheap NumPy point sets of deforming surfaces with known per-point motion (metres), for the
non-rigid guide's tests and benchmarks/nonrigid_check.py:

- ``sheet``: a 60 x 45 cm sheet (a garment-like cloth) that is lifted, curled about a line
  across it and twisted, seen from above (points facing away from the camera dropped);
- ``limb``: a chain of three capsules (upper arm, forearm, hand; radius 4-5 cm) swinging at
  shoulder and elbow, linear-blend skinned around the joints, seen from a camera 2.3-3.9 m away
  (only the half facing the camera).

Every frame samples new points of the rest surface (no point is in two frames), adds
depth-direction noise and a few flying points, and cuts holes (discs of the rest surface,
different in each frame; ``flying[t]`` marks the flying points). ``flow[t]`` is each point's true motion to frame t+1 (zeros for the
last frame); ``rest[t]`` its rest coordinates (tracks: ``position(kind, params, rest, t)``).
"""

from __future__ import annotations

import numpy as np


def _rot(axis, ang):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K


# ---- the sheet ----------------------------------------------------------------------------

SHEET = (0.6, 0.45)


def _sheet_params(T, rng, motion):
    """Per frame: lift (m), curl (1/m), twist (rad/m), yaw (rad), scaled so that the mean motion per
    frame is about ``motion`` metres."""
    ph = rng.uniform(0, 2 * np.pi, 4)
    out = []
    for t in range(T):
        s = t * motion / 0.07
        out.append(
            dict(
                lift=0.10 * s + 0.02 * np.sin(ph[0] + t),
                curl=2.2 * s / (1 + 0.3 * s) * (0.8 + 0.2 * np.cos(ph[1])),
                twist=0.6 * s * np.sin(ph[2]) / (1 + 0.3 * s),
                yaw=0.15 * s * np.cos(ph[3]),
                shift=np.array([0.05 * s * np.sin(ph[3]), 0.04 * s, 0.0]),
            )
        )
    return out


def _sheet_pos(q, u):
    """Positions of rest coordinates u (n, 2) under parameters q, with normals."""
    x, y = u[:, 0], u[:, 1]
    x0 = 0.25
    k = q["curl"]
    p = np.stack([x, y, np.zeros_like(x)], 1)
    nrm = np.tile([0.0, 0.0, 1.0], (len(x), 1))
    m = x > x0
    if k > 1e-9:
        a = k * (x[m] - x0)
        p[m, 0] = x0 + np.sin(a) / k
        p[m, 2] = (1 - np.cos(a)) / k
        nrm[m] = np.stack([-np.sin(a), np.zeros_like(a), np.cos(a)], 1)
    # twist about the sheet's x axis, growing along x; a lift growing along x (the hand's corner)
    ang = q["twist"] * x
    c, s = np.cos(ang), np.sin(ang)
    yc = p[:, 1] - SHEET[1] / 2
    p[:, 1], p[:, 2] = SHEET[1] / 2 + c * yc - s * p[:, 2], s * yc + c * p[:, 2]
    ny, nz = c * nrm[:, 1] - s * nrm[:, 2], s * nrm[:, 1] + c * nrm[:, 2]
    nrm[:, 1], nrm[:, 2] = ny, nz
    p[:, 2] += q["lift"] * (x / SHEET[0]) ** 2
    R = _rot([0, 0, 1], q["yaw"])
    p = (p - [0.3, 0.22, 0]) @ R.T + [0.3, 0.22, 0] + q["shift"]
    return p, nrm @ R.T


# ---- the limb -----------------------------------------------------------------------------

BONES = (0.32, 0.28, 0.12)  # upper arm, forearm, hand lengths (m)
RADII = (0.05, 0.04, 0.035)


def _limb_params(T, rng, motion):
    """Per frame: shoulder swing a0, elbow bend a1 (kept within 0.1-2.3 rad, a human elbow's
    range), wrist a2, spin about the upper arm, and the shoulder's position (the body moving),
    scaled so that the mean motion per frame is about ``motion`` metres."""
    ph = rng.uniform(0, 2 * np.pi, 4)
    k = motion / 0.13
    sg = np.sign(np.cos(ph[0])) or 1.0
    out = []
    for t in range(T):
        a1 = 0.4 + 0.3 * k * t
        a1 = 2.3 - abs((a1 - 0.1) % 4.4 - 2.2)  # bends and straightens again within its range
        out.append(
            dict(
                a0=sg * 0.3 * k * t + 0.08 * np.sin(ph[1] + t),
                a1=a1,
                a2=0.25 * np.sin(ph[2] + 0.8 * t),
                spin=0.1 * k * t,
                base=np.array([0.05 * k * t * np.cos(ph[3]), 0.03 * k * t * np.sin(ph[3]), 3.0 + 0.04 * k * t]),
            )
        )
    return out


def _bone_frames(q):
    """Origins (3, 3) and rotations (3, 3, 3) of the three bones (the chain lies along +x, swings
    about z in the image plane and spins about the upper arm's axis)."""
    Rs, Os = [], []
    R = _rot([1, 0, 0], q["spin"]) @ _rot([0, 0, 1], q["a0"])
    O = q["base"] + np.array([-0.35, 0.0, 0.0])
    for b, ang in enumerate((None, q["a1"], q["a2"])):
        if b > 0:
            O = O + R @ np.array([BONES[b - 1], 0, 0])
            R = R @ _rot([0, 0, 1], ang)
        Rs.append(R)
        Os.append(O)
    return np.array(Os), np.array(Rs)


def _limb_rest(n, rng):
    """Rest coordinates (bone, along, around) of n points on the capsule chain's side surface."""
    area = np.array([BONES[i] * RADII[i] for i in range(3)])
    b = rng.choice(3, n, p=area / area.sum())
    along = rng.random(n) * np.take(BONES, b)
    around = rng.random(n) * 2 * np.pi
    return np.stack([b, along, around], 1)


def _limb_pos(q, u):
    Os, Rs = _bone_frames(q)
    b = u[:, 0].astype(int)
    along, around = u[:, 1], u[:, 2]
    r = np.take(RADII, b)
    local = np.stack([along, r * np.cos(around), r * np.sin(around)], 1)
    nloc = np.stack([np.zeros_like(along), np.cos(around), np.sin(around)], 1)
    p = np.einsum("nab,nb->na", Rs[b], local) + Os[b]
    n = np.einsum("nab,nb->na", Rs[b], nloc)
    # blend with the parent bone near a joint (linear blend skinning over 4 cm)
    blend = np.clip(0.5 - along / 0.08, 0, 0.5) * (b > 0)
    m = blend > 0
    if m.any():
        pb = b[m] - 1
        loc_par = local[m] + np.stack([np.take(BONES, pb), np.zeros(m.sum()), np.zeros(m.sum())], 1)
        pp = np.einsum("nab,nb->na", Rs[pb], loc_par) + Os[pb]
        p[m] = (1 - blend[m, None]) * p[m] + blend[m, None] * pp
    return p, n


# ---- the recordings ------------------------------------------------------------------------


def make(
    kind: str,
    T: int = 2,
    n: int = 6000,
    seed: int = 0,
    motion: float = 0.15,
    noise: float = 0.003,
    holes: int = 3,
    flying: float = 0.01,
):
    """T frames of ``kind`` ('sheet' or 'limb'): dict(frames, flow, rest, params, kind), metres."""
    rng = np.random.default_rng(seed)
    params = (_sheet_params if kind == "sheet" else _limb_params)(T, rng, motion)
    pos = _sheet_pos if kind == "sheet" else _limb_pos
    frames, flows, rests, flyings = [], [], [], []
    for t in range(T):
        if kind == "sheet":
            u = rng.random((3 * n, 2)) * SHEET
            cam = np.array([0.3, 0.2, 1.8])
        else:
            u = _limb_rest(3 * n, rng)
            cam = np.array([0.0, 0.0, 0.0])
        p, nr = pos(params[t], u)
        view = cam - p
        if kind == "sheet":  # a thin sheet: both sides seen, grazing views lost
            keep = np.abs((nr * view).sum(1)) > 0.05 * np.linalg.norm(view, axis=1)
        else:  # the half of the limb facing the camera
            keep = (nr * view).sum(1) > 0.05 * np.linalg.norm(view, axis=1)
        for _ in range(holes):  # a disc of the rest surface missing (in rest coordinates)
            c = u[rng.integers(len(u))]
            if kind == "sheet":
                keep &= np.linalg.norm(u - c, axis=1) > 0.05
            else:
                keep &= ~((u[:, 0] == c[0]) & (np.abs(u[:, 1] - c[1]) < 0.04))
        idx = np.flatnonzero(keep)
        idx = idx[rng.permutation(len(idx))[:n]]
        u, p = u[idx], p[idx]
        d = (p - cam) / np.linalg.norm(p - cam, axis=1, keepdims=True)
        z = np.linalg.norm(p - cam, axis=1)
        p = p + d * rng.normal(0, 1, (len(p), 1)) * noise * (z[:, None] / 2.0) ** 2
        nf = int(flying * len(p))
        fi = rng.choice(len(p), nf, replace=False)
        p[fi] += d[fi] * rng.uniform(0.02, 0.15, (nf, 1))  # flying pixels: pushed back along the ray
        if t + 1 < T:
            flow = pos(params[t + 1], u)[0] - pos(params[t], u)[0]
        else:
            flow = np.zeros_like(p)
        fly = np.zeros(len(p), bool)
        fly[fi] = True
        frames.append(p)
        flows.append(flow)
        rests.append(u)
        flyings.append(fly)
    return dict(frames=frames, flow=flows, rest=rests, flying=flyings, params=params, kind=kind)


def position(scene, u, t):
    """True positions at frame t of rest coordinates u."""
    return (_sheet_pos if scene["kind"] == "sheet" else _limb_pos)(scene["params"][t], u)[0]
