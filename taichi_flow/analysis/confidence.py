"""How sure is each flow vector: per-point signals from the fitted field and one confidence in [0, 1].

For the flow of frame i's point p to frame j = i + d (d = +1 forward, -1 backward), with the
field queried through ``query.flow_at`` (so with the run's poses, in the common frame):

- ``cycle``: the cycle residual, |x'' - x| metres, x the point in the common frame, x' = x + f(x, i, d)
  the warped point and x'' = x' + f(x', j, -d) the field's way back from it;
- ``chamfer``: the Chamfer residual, the distance from x' to the nearest point of frame j, and
  ``count``, how many of frame j's points lie within the truncation radius of x' (the fit's last
  radius: the points its objective could pull x' onto; counted up to ``COUNT_CAP``);
- ``spread``: the local spread of the flow, the mean |f_n - f| over the k nearest neighbours n of
  p in its own frame (a point whose flow disagrees with its neighbours');
- ``gap`` (RGB-D, with frame j's depth image): the warped point's depth minus the depth observed at
  the pixel it projects to; ``free_space`` -1 in front of the surface (the camera sees through the
  place the point would be: impossible), 0 on it (within ``tol``), +1 behind it (occluded),
  2 unknown (outside the image, no return, or no depth image); ``tol`` = 2 tau;
- ``guide``: |f - g| metres, the disagreement with the colour (appearance) guide's guess g where
  it is confident (weight > 0.5; sequence.npz's ``guide_fw`` / ``guide_bw`` point data), NaN where
  there is none. The rigid guide's guesses are not kept in the run folder (history.json holds
  only its coverage and seconds), so it is no signal here;
- ``speed``: min(|f - median f|, |f|), the vector's motion apart from its frame's dominant one,
  and never more than its own motion (a still point of a frame that a moving object fills is
  not moving "apart");
- ``spacing``: the distance from p to its nearest neighbour in its own frame (the sampling's
  spacing there: a Chamfer residual of a few spacings is what sparse sampling gives anyway);
- ``aperture``: lambda2 / lambda1, the second over the largest eigenvalue of the covariance of
  frame j's points nearest x' (the ``APERTURE_K`` nearest of every second point: a reach of about
  twice that many): near 0 where they lie along a line (a pole, a thin strip, an edge), where a
  Chamfer objective cannot tell a slide along the line from the right motion; near 1 on a round
  patch or an open surface (NaN with fewer than 3 points).

The confidence is a logistic function of those signals, each distance divided by the preset's
relaxed threshold ``tau`` (1 cm tabletop, 10 cm LiDAR: ``presets.PRESETS[..].metrics``) so the
constants carry across scales:

    z = b0 + b_cycle  log(1 + cycle / tau) + b_chamfer log(1 + chamfer / tau)
           + b_count  log(1 + count)       + b_spread  log(1 + spread / tau)
           + b_front  log(1 + max(-gap - tol, 0) / tau) + b_behind [free_space == +1]
           + b_guide  log(1 + guide / tau)   (0 without a confident guess)
           + b_speed  log(1 + speed / tau)   (its motion apart from the frame's dominant one)
           + b_sampled log(1 + chamfer / spacing)  (the Chamfer residual in sampling spacings)
           + b_aperture log((1 + a0) / (a0 + aperture))  (0 on a round patch, log(1 / a0 + 1) on a line)
    confidence = 1 / (1 + exp(-z))

read as the probability that the vector's end-point error is below ``tau``. ``COEFFICIENTS`` are
fitted (``fit_coefficients``, a logistic regression) on the quality suite's tune scenes; where
they came from is ``PROVENANCE``. A track step's confidence is that of the step taken from the
track's position (``track_confidence``), accumulated along the track as a product from its query
frame (the chance that every step so far was right, taking steps as independent).

NumPy / SciPy only: the field is anything with ``evaluate`` as ``query.flow_at`` takes it.
"""

from __future__ import annotations

import numpy as np

from capture.geometry import inverse_transform, project_points, rigid_transform, rotate
from taichi_flow.analysis.query import check_poses, flow_at
from taichi_flow.units import Units

FEATURES = ("cycle", "chamfer", "count", "spread", "front", "behind", "guide", "speed", "sampled", "aperture")
# b0 then one coefficient per FEATURES entry; see PROVENANCE
COEFFICIENTS = (5.9, -2.286, -0.3621, 0.09201, -1.469, -0.1852, -0.3147, -0.1541, -3.969, -0.5903, -0.4972)
PROVENANCE = (
    "benchmarks/confidence.py --fit on the quality suite's six tune scenes (tabletop-s0, fast-small-s1, "
    "garment-s2, garment-real-2f-s21, garment-5f-s24, body-depth-5f-s31; tabletop preset, grid field, "
    "fits of at most 120-150 s; 124,777 vectors, 29.0 % of them above 1 cm), 2026-12-24"
)
NEIGHBOURS = 8  # k of the local spread
COUNT_CAP = 64  # the count within the truncation radius saturates here (a bounded cost on dense LiDAR sweeps)
APERTURE_K = 64  # the aperture's neighbours: this many nearest of every second point of frame j
APERTURE_FLOOR = 0.02  # a0 of the aperture term: a line-like neighbourhood saturates at ln(1 / a0 + 1)
_APERTURE_CHUNK = 8192  # points at a time (a bounded (chunk, k, 3) buffer on dense LiDAR sweeps)
CONFIDENT = 0.5  # a vector is "confident" above this (the summary's fraction)
_DEFAULT_TAU = {"tabletop": 0.01, "lidar": 0.10}


def relaxed_threshold(preset: str | None) -> float:
    """The preset's relaxed EPE threshold in metres (the distance scale of the confidence)."""
    from taichi_flow.fitting import presets

    p = presets.PRESETS.get(str(preset)) if preset is not None else None
    if p is None:
        return _DEFAULT_TAU["tabletop"]
    return float(p.metrics["relaxed"])


def truncation_radius(config: dict, units: Units) -> float:
    """The fit's last truncation radius in metres, from config.json's ``fit`` block (its ``radii``,
    else sqrt(objective.tau) model units)."""
    fit = (config or {}).get("fit") or {}
    radii = fit.get("radii")
    if isinstance(radii, list) and radii:
        return float(radii[-1])
    tau = float(((fit.get("objective") or {}).get("tau")) or 2.0)
    return float(np.sqrt(tau) / units.scale)


# ---- signals ------------------------------------------------------------------------------
def pair_signals(
    field,
    units: Units,
    num_frames: int,
    frame: int,
    points_m,
    next_points_m,
    *,
    radius: float,
    direction: int = +1,
    flow=None,
    poses=None,
    depth=None,
    K=None,
    tol: float = 0.02,
    k: int = NEIGHBOURS,
    guide=None,
    aperture_from=None,
) -> dict:
    """The signals of the module docstring for ``points_m`` (N, 3) metres in frame ``frame``'s
    coordinates against frame ``frame + direction``'s points ``next_points_m`` (M, 3) (its own
    coordinates). flow: the points' flow to that frame when already computed (N, 3). depth, K:
    frame ``frame + direction``'s depth image (H, W) metres and intrinsics for the free-space
    test (points in camera axes). guide: optional (guess (N, 3) metres, weight (N,)), the colour
    guide's towards that frame. aperture_from: optional (points (M, 3) metres in frame ``frame``'s
    coordinates, their aperture (M,)): each point takes the nearest one's instead of its own (a
    bounded cost for the many pixels of a full-resolution image). Returns {"flow", "cycle", "chamfer", "count", "spread", "spacing", "gap",
    "free_space", "guide", "aperture"}, one (N,) entry each ("flow" (N, 3))."""
    from scipy.spatial import cKDTree

    T = int(num_frames)
    P = check_poses(poses, T)
    i, j = int(frame), int(frame) + int(direction)
    if not (0 <= j < T):
        raise ValueError(f"frame {frame} has no frame {j} to go to (frames 0..{T - 1})")
    p = np.asarray(points_m, np.float64)
    N = len(p)
    out = {
        "flow": np.zeros((0, 3), np.float32),
        **{key: np.zeros(0) for key in ("cycle", "chamfer", "spread", "spacing", "gap", "guide", "aperture")},
        "count": np.zeros(0, np.int64),
        "free_space": np.zeros(0, np.int8),
    }
    if N == 0:
        return out
    Pi, Pj = (None, None) if P is None else (P[i], P[j])
    f = flow_at(field, units, T, i, p, direction=direction, poses=P) if flow is None else np.asarray(flow)
    x = rigid_transform(Pi, p)
    x1 = x + rotate(Pi, f.astype(np.float64))
    p1 = inverse_transform(Pj, x1)  # the warped point in frame j's coordinates
    b = flow_at(field, units, T, j, p1, direction=-direction, poses=P)
    cycle = np.linalg.norm(x1 + rotate(Pj, b.astype(np.float64)) - x, axis=1)
    nxt = np.asarray(next_points_m, np.float64)
    if len(nxt):
        xn = rigid_transform(Pj, nxt)
        tree = cKDTree(xn)
        chamfer, _ = tree.query(x1)
        d_k, _ = tree.query(x1, k=min(COUNT_CAP, len(nxt)), distance_upper_bound=float(radius))
        count = np.isfinite(np.asarray(d_k).reshape(N, -1)).sum(1).astype(np.int64)
    else:
        xn = np.zeros((0, 3))
        chamfer, count = np.full(N, np.inf), np.zeros(N, np.int64)
    kk = min(int(k), N - 1)
    if kk >= 1:
        d_self, idx = cKDTree(p).query(p, kk + 1)
        spacing = np.asarray(d_self)[:, 1]
        fn = f[idx[:, 1:]].astype(np.float64)  # (N, k, 3) the neighbours' flow
        spread = np.linalg.norm(fn - f[:, None, :], axis=2).mean(1)
    else:
        spread = np.zeros(N)
        spacing = np.full(N, np.nan)
    gap, fs = free_space(p1, depth, K, tol=tol)
    dg = np.full(N, np.nan)
    if guide is not None:
        g, w = np.asarray(guide[0], np.float64), np.asarray(guide[1], np.float64)
        sure = w > 0.5
        dg[sure] = np.linalg.norm(f[sure] - g[sure], axis=1)
    out.update(
        flow=f.astype(np.float32),
        cycle=cycle,
        chamfer=chamfer,
        count=count,
        spread=spread,
        spacing=spacing,
        gap=gap,
        free_space=fs,
        guide=dg,
        aperture=aperture(x1, xn) if aperture_from is None else _nearest_value(p, *aperture_from),
    )
    return out


def _nearest_value(x, points, values) -> np.ndarray:
    """values (M,) at the nearest of ``points`` (M, 3) to each row of x; NaN without points."""
    from scipy.spatial import cKDTree

    v = np.asarray(values, np.float64)
    if len(v) == 0:
        return np.full(len(x), np.nan)
    _, idx = cKDTree(np.asarray(points, np.float64)).query(np.asarray(x, np.float64))
    return v[idx]


def aperture(x, cloud, k: int = APERTURE_K) -> np.ndarray:
    """(N,) lambda2 / lambda1 of the covariance of the ``k`` points of ``cloud[::2]`` nearest each
    row of ``x`` (both (., 3) in one frame): 0 where they lie along a line, 1 where they spread
    alike in two directions or more; NaN with fewer than 3 points."""
    from scipy.spatial import cKDTree

    x = np.asarray(x, np.float64)
    c = np.asarray(cloud, np.float64)[::2]
    out = np.full(len(x), np.nan)
    if len(c) < 3 or len(x) == 0:
        return out
    kk = min(int(k), len(c))
    tree = cKDTree(c)
    for s in range(0, len(x), _APERTURE_CHUNK):
        _, idx = tree.query(x[s : s + _APERTURE_CHUNK], k=kk)
        nb = c[idx]
        nb = nb - nb.mean(1, keepdims=True)
        ev = np.linalg.eigvalsh(np.einsum("nki,nkj->nij", nb, nb))  # ascending
        with np.errstate(invalid="ignore", divide="ignore"):
            out[s : s + len(nb)] = np.where(ev[:, 2] > 0, ev[:, 1] / ev[:, 2], 1.0)
    return out


def free_space(points_cam, depth, K, *, tol: float = 0.02):
    """(gap (N,) metres, state (N,) int8) of camera points against a depth image: gap = the
    point's z minus the observed depth at its nearest pixel (NaN where unknown); state -1 in
    front (gap < -tol), 0 on, +1 behind (gap > tol), 2 unknown."""
    N = len(points_cam)
    gap = np.full(N, np.nan)
    state = np.full(N, 2, np.int8)
    if depth is None or K is None or N == 0:
        return gap, state
    d = np.asarray(depth, np.float64)
    H, W = d.shape
    with np.errstate(invalid="ignore"):
        rc = np.floor(project_points(points_cam, K) + 0.5)
        inside = np.all(np.isfinite(rc), 1) & (rc[:, 0] >= 0) & (rc[:, 0] < H) & (rc[:, 1] >= 0) & (rc[:, 1] < W)
    sel = np.nonzero(inside)[0]
    obs = d[rc[sel, 0].astype(np.int64), rc[sel, 1].astype(np.int64)]
    ok = np.isfinite(obs) & (obs > 0)
    sel, obs = sel[ok], obs[ok]
    g = np.asarray(points_cam, np.float64)[sel, 2] - obs
    gap[sel] = g
    state[sel] = np.where(g < -tol, -1, np.where(g > tol, 1, 0))
    return gap, state


# ---- the confidence -----------------------------------------------------------------------
def features(signals: dict, tau: float, tol: float = None) -> np.ndarray:
    """(N, len(FEATURES)) the logistic's inputs (module docstring) from ``pair_signals``' dict."""
    tau = float(tau)
    tol = 2.0 * tau if tol is None else float(tol)
    gap = np.asarray(signals["gap"], np.float64)
    front = np.where(np.isfinite(gap), np.maximum(-gap - tol, 0.0), 0.0)
    cols = [
        np.log1p(np.minimum(signals["cycle"], 1e6) / tau),
        np.log1p(np.minimum(signals["chamfer"], 1e6) / tau),
        np.log1p(signals["count"]),
        np.log1p(signals["spread"] / tau),
        np.log1p(front / tau),
        (np.asarray(signals["free_space"]) == 1).astype(np.float64),
        np.log1p(np.nan_to_num(np.asarray(signals["guide"], np.float64), nan=0.0) / tau),
        np.log1p(_relative_speed(signals["flow"]) / tau),
        _sampled(signals, tau),
        _aperture_term(signals),
    ]
    return np.stack([np.asarray(c, np.float64) for c in cols], 1)


def _relative_speed(flow) -> np.ndarray:
    """min(|f - median f|, |f|) per vector: its motion apart from the frame's dominant one (a
    panning camera moves every point alike), at most its own (where a moving object fills the
    frame, the median is its motion, and a still point does not move apart from it)."""
    f = np.asarray(flow, np.float64)
    if len(f) == 0:
        return np.zeros(0)
    return np.minimum(np.linalg.norm(f - np.median(f, axis=0), axis=1), np.linalg.norm(f, axis=1))


def _sampled(signals: dict, tau: float) -> np.ndarray:
    """log(1 + chamfer / spacing): the Chamfer residual in the point's own sampling spacings
    (``spacing`` at least 1 % of tau; 0 where there is no spacing: a lone point, older dicts)."""
    ch = np.minimum(np.asarray(signals["chamfer"], np.float64), 1e6)
    sp = signals.get("spacing")
    if sp is None:
        return np.zeros(len(ch))
    sp = np.asarray(sp, np.float64)
    with np.errstate(invalid="ignore"):
        out = np.log1p(ch / np.maximum(sp, 0.01 * tau))
    return np.where(np.isfinite(sp), out, 0.0)


def _aperture_term(signals: dict) -> np.ndarray:
    """ln((1 + a0) / (a0 + aperture)): 0 on a round patch, up to ln(1 / a0 + 1) on a line (0 where
    the aperture is unknown: fewer than 3 points, older dicts)."""
    n = len(signals["chamfer"])
    a = signals.get("aperture")
    if a is None:
        return np.zeros(n)
    a = np.clip(np.asarray(a, np.float64), 0.0, 1.0)
    out = np.log((1.0 + APERTURE_FLOOR) / (APERTURE_FLOOR + a))
    return np.where(np.isfinite(out), out, 0.0)


def logistic(X: np.ndarray, coefficients=COEFFICIENTS) -> np.ndarray:
    """1 / (1 + exp(-(b0 + X b))) per row, float32 in [0, 1]."""
    b = np.asarray(coefficients, np.float64)
    z = b[0] + np.asarray(X, np.float64) @ b[1:]
    return (0.5 * (1.0 + np.tanh(0.5 * z))).astype(np.float32)  # the logistic, without overflow


def confidence(signals: dict, tau: float, coefficients=COEFFICIENTS, tol: float = None) -> np.ndarray:
    """(N,) float32 in [0, 1] from ``pair_signals``' dict (module docstring)."""
    return logistic(features(signals, tau, tol), coefficients)


def fit_coefficients(X: np.ndarray, wrong: np.ndarray, *, l2: float = 1e-3, weights=None) -> np.ndarray:
    """Logistic regression of "right" (not ``wrong``) on X (N, F): (F + 1,) coefficients, b0
    first, minimising the weighted mean log loss (+ l2 |b|^2 on the slopes), the two classes
    weighted equally (each row also by ``weights`` (N,) when given; SciPy L-BFGS)."""
    from scipy.optimize import minimize

    X = np.asarray(X, np.float64)
    y = 1.0 - np.asarray(wrong, np.float64)
    u = np.ones(len(y)) if weights is None else np.asarray(weights, np.float64)
    n1 = max(float(np.sum(u * y)), 1e-12)
    n0 = max(float(np.sum(u * (1 - y))), 1e-12)
    w = u * np.where(y > 0, 0.5 / n1, 0.5 / n0)
    A = np.hstack([np.ones((len(X), 1)), X])

    def loss(b):
        z = A @ b
        # log(1 + exp(-z)) for y = 1, log(1 + exp(z)) for y = 0
        ll = np.logaddexp(0.0, np.where(y > 0, -z, z))
        s = 0.5 * (1.0 + np.tanh(0.5 * z))
        g = A.T @ (w * (s - y))
        return float(np.sum(w * ll) + l2 * np.sum(b[1:] ** 2)), g + 2 * l2 * np.r_[0.0, b[1:]]

    res = minimize(loss, np.zeros(A.shape[1]), jac=True, method="L-BFGS-B")
    return res.x


# ---- whole sequences ----------------------------------------------------------------------
def settings(config: dict, units: Units) -> dict:
    """{"tau", "radius"} of a run folder's config.json: its preset's relaxed threshold and its
    last truncation radius (metres)."""
    return {
        "tau": relaxed_threshold(((config or {}).get("fit") or {}).get("preset")),
        "radius": truncation_radius(config, units),
    }


def frame_confidence(
    field,
    units: Units,
    sequence,
    frame: int,
    *,
    tau: float,
    radius: float,
    poses=None,
    flow=None,
    depth=None,
    coefficients=COEFFICIENTS,
    with_signals: bool = False,
):
    """The confidence (N_i,) float32 of the forward flow of ``sequence.points[frame]`` (flow.npz's
    ``flow_%06d`` rows; ``flow`` when already computed). depth: frame + 1's depth image for the
    free-space test (used when the Sequence has intrinsics). poses: None = ``sequence.poses``,
    False = none. With ``with_signals``: (confidence, the signals' dict)."""
    i = int(frame)
    P = sequence.poses if poses is None else (None if poses is False else poses)
    K = sequence.intrinsics
    pd = getattr(sequence, "point_data", None) or {}
    guided = "guide_fw" in pd and "guide_fw_w" in pd
    s = pair_signals(
        field,
        units,
        len(sequence),
        i,
        sequence.points[i],
        sequence.points[i + 1],
        radius=radius,
        flow=flow,
        poses=P,
        depth=depth if K is not None else None,
        K=K,
        tol=2.0 * tau,
        guide=(pd["guide_fw"][i], pd["guide_fw_w"][i]) if guided else None,
    )
    c = confidence(s, tau, coefficients)
    return (c, s) if with_signals else c


def sequence_confidence(
    field,
    units: Units,
    sequence,
    *,
    tau: float,
    radius: float,
    poses=None,
    flows=None,
    depths=None,
    coefficients=COEFFICIENTS,
    with_signals: bool = False,
):
    """``frame_confidence`` for every frame i < T - 1: a list (with ``with_signals`` also the
    list of signal dicts). flows: optional list of the forward flows; depths: optional callable
    or list, frame i -> (H, W) metres."""
    confs, sigs = [], []
    for i in range(len(sequence) - 1):
        depth = None
        if depths is not None:
            depth = depths(i + 1) if callable(depths) else depths[i + 1]
        c, s = frame_confidence(
            field,
            units,
            sequence,
            i,
            tau=tau,
            radius=radius,
            poses=poses,
            flow=None if flows is None else flows[i],
            depth=depth,
            coefficients=coefficients,
            with_signals=True,
        )
        confs.append(c)
        sigs.append(s)
    return (confs, sigs) if with_signals else confs


def with_confidence(items, field, units: Units, sequence, *, tau: float, radius: float, poses=None, depths=None):
    """flow.npz's (key, array) items (``query.iter_sequence_flow``) with ``confidence_%06d``
    (N_i,) float32 after each forward ``flow_%06d``: the same frame-at-a-time stream."""
    for k, v in items:
        yield k, v
        if k.startswith("flow_") and k[len("flow_") :].isdigit():
            i = int(k[len("flow_") :])
            depth = None
            if depths is not None and sequence.intrinsics is not None:
                depth = depths(i + 1) if callable(depths) else depths[i + 1]
            c = frame_confidence(field, units, sequence, i, tau=tau, radius=radius, poses=poses, flow=v, depth=depth)
            yield f"confidence_{i:06d}", c


def track_confidence(
    field,
    units: Units,
    sequence,
    tracks,
    query_frame,
    *,
    tau: float,
    radius: float,
    poses=None,
    coefficients=COEFFICIENTS,
) -> np.ndarray:
    """(T, Q) float32: each track's confidence at each frame, 1 at its query frame and the
    product of its step confidences from there (forward steps to later frames, backward steps to
    earlier ones). tracks: (T, Q, 3) metres in each frame's coordinates (tracks.npz ``points``);
    query_frame (Q,). A step's confidence is ``pair_signals``' from the track's position, against
    the next frame's fitted points (no free-space term: the visibility test covers it)."""
    tr = np.asarray(tracks, np.float64)
    T, Q, _ = tr.shape
    P = sequence.poses if poses is None else (None if poses is False else poses)
    q = np.asarray(query_frame, np.int64)
    step_fwd = np.ones((T, Q), np.float32)  # confidence of the step s -> s + 1 at row s
    step_bwd = np.ones((T, Q), np.float32)  # of the step s -> s - 1 at row s
    for s in range(T):
        for d, store, act in ((+1, step_fwd, q <= s), (-1, step_bwd, q >= s)):
            if not (0 <= s + d < T) or not act.any():
                continue
            ok = act & np.all(np.isfinite(tr[s]), 1)
            if not ok.any():
                continue
            sig = pair_signals(
                field, units, T, s, tr[s, ok], sequence.points[s + d], radius=radius, direction=d, poses=P
            )
            store[s, ok] = confidence(sig, tau, coefficients)
    out = np.ones((T, Q), np.float32)
    for s in range(1, T):  # forward: rows after the query frame
        later = q < s
        out[s, later] = out[s - 1, later] * step_fwd[s - 1, later]
    for s in range(T - 2, -1, -1):  # backward: rows before it
        earlier = q > s
        out[s, earlier] = out[s + 1, earlier] * step_bwd[s + 1, earlier]
    return out


# ---- scoring ------------------------------------------------------------------------------
def auroc(score: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve of ``score`` for the ``positive`` class (the Mann-Whitney U:
    the chance that a random positive scores above a random negative, ties counting half). NaN
    when one class is empty."""
    from scipy.stats import rankdata

    s = np.asarray(score, np.float64).ravel()
    pos = np.asarray(positive, bool).ravel()
    n1, n0 = int(pos.sum()), int((~pos).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    r = rankdata(s)
    return float((r[pos].sum() - n1 * (n1 + 1) / 2.0) / (n1 * n0))


def sparsification(error: np.ndarray, confidence_: np.ndarray, fractions=(0.5, 0.8, 1.0)) -> dict:
    """Mean error of the most confident fraction of vectors, and of the oracle's (the smallest
    errors), per fraction: {"fractions", "kept", "oracle"}."""
    e = np.asarray(error, np.float64).ravel()
    c = np.asarray(confidence_, np.float64).ravel()
    by_conf = e[np.argsort(-c, kind="stable")]
    by_err = np.sort(e)
    kept, oracle = [], []
    for fr in fractions:
        n = max(1, int(round(fr * len(e))))
        kept.append(float(by_conf[:n].mean()))
        oracle.append(float(by_err[:n].mean()))
    return {"fractions": list(fractions), "kept": kept, "oracle": oracle}


def track_occlusion(tracks, depths, K, *, tol: float = 0.02) -> np.ndarray:
    """(T, Q) bool: the track point lies behind the surface its frame's depth image sees (its
    depth more than ``tol`` metres beyond the observed one: hidden, not gone). tracks: (T, Q, 3)
    metres in each frame's camera coordinates; depths: T x (H, W) metres or a callable i -> one."""
    tr = np.asarray(tracks, np.float64)
    out = np.zeros(tr.shape[:2], bool)
    for i in range(len(tr)):
        depth = depths(i) if callable(depths) else depths[i]
        ok = np.all(np.isfinite(tr[i]), 1)
        _, state = free_space(tr[i, ok], depth, K, tol=tol)
        out[i, np.nonzero(ok)[0]] = state == 1
    return out


def confidence_image(
    field,
    units: Units,
    sequence,
    frame: int,
    depth_m,
    K,
    *,
    tau: float,
    radius: float,
    flow_image=None,
    next_depth=None,
    poses=None,
    depth_range=None,
    coefficients=COEFFICIENTS,
) -> np.ndarray:
    """The confidence of the forward flow at EVERY valid pixel of frame ``frame``'s depth image
    (flow.npz's ``flow_image_%06d``, passed as ``flow_image`` when computed already): (H, W)
    float32, NaN elsewhere. As ``frame_confidence`` for the pixel's back-projected point against
    frame + 1's fitted points and ``next_depth``, without the colour guide's term (its guesses
    are at the fitted points only) and with the aperture of the nearest fitted point (computed
    at those)."""
    from capture.geometry import backproject_depth, check_depth_K, valid_depth_mask

    depth, Km = check_depth_K(depth_m, K)
    ok = valid_depth_mask(depth, depth_range=depth_range)
    img = np.full(depth.shape, np.nan, np.float32)
    if not ok.any():
        return img
    pts, pix = backproject_depth(depth, Km, mask=ok)
    f = None if flow_image is None else np.asarray(flow_image)[pix[:, 0], pix[:, 1]]
    P = sequence.poses if poses is None else (None if poses is False else poses)
    T, i = len(sequence), int(frame)
    fitted = np.asarray(sequence.points[i], np.float64)
    Pc = check_poses(P, T)
    Pi, Pj = (None, None) if Pc is None else (Pc[i], Pc[i + 1])
    warped = rigid_transform(Pi, fitted) + rotate(Pi, flow_at(field, units, T, i, fitted, poses=Pc).astype(np.float64))
    fitted_aperture = aperture(warped, rigid_transform(Pj, np.asarray(sequence.points[i + 1], np.float64)))
    s = pair_signals(
        field,
        units,
        T,
        i,
        pts,
        sequence.points[i + 1],
        radius=radius,
        flow=f,
        poses=P,
        depth=next_depth,
        K=Km,
        tol=2.0 * tau,
        aperture_from=(fitted, fitted_aperture),
    )
    img[pix[:, 0], pix[:, 1]] = confidence(s, tau, coefficients)
    return img
