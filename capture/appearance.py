"""The appearance guide: per-point 3-D flow guesses from the colour images of an RGB-D recording.

A depth-only fit (the truncated Chamfer) pulls a point only towards next-frame points within its
truncation radius; a garment lifted 25 cm between two frames is pulled onto whatever is nearest.
The colour images carry what the depth lacks: where each surface point went in the image. So for
each fitted frame pair (t, t+1):

1. dense optical flow between the two grayscale images, both directions (OpenCV's DIS,
   ``cv2.DISOpticalFlow_create``, the ``medium`` preset by default: on a real garment pair its
   lifted flow is far closer than ``ultrafast``'s, docs/history.md §16); the flow t+1 -> t
   starts from the reverse of the flow t -> t+1 (``reversed_flow``);
2. each fitted point's source pixel x (``Sequence.pixels``, (row, col)) is moved by the flow,
   x' = x + f(x), and checked forward-backward in 2-D: r = |f(x) + b(x')| (b sampled bilinearly)
   must be under ``fb_px + fb_rel |f(x)|`` pixels (an occluded or disoccluded pixel's two flows
   disagree); x' must lie inside the image; and the image must match the other image warped
   back by the flow (mean absolute difference over 5 x 5 pixels under ``photo`` gray levels: an
   occluder that appears only in the other frame has a backward flow continued smoothly from
   its surroundings, which the forward-backward check accepts);
3. x' is lifted to 3-D through the other frame's depth: the valid depth (inside the recording's
   depth range) nearest x' within a (2 ``window`` + 1)^2 window must agree with the median m' of
   the valid depths of the window around it (within ``depth_tol + depth_tol_rel z``: a flying
   pixel on a depth edge does not), and so must the source pixel's own depth with its window's
   median m; X' = m' K^-1 (x', 1) in the other frame's camera coordinates, X = m K^-1 (x, 1) (the
   medians: the surface's motion without the two pixels' depth noise);
4. the guess is G = X' - X (the displacement of the fitted point p, in its own frame's camera
   coordinates: X is p with its depth denoised), dropped when |G| exceeds ``max_motion`` metres. Without camera poses that is exactly the flow a fit
   sees; with poses the fit converts it (``X'`` through frame t+1's pose, ``p`` through frame t's).

A guess whose image motion is under ``snap_px`` and whose depth change is within the sensor's
noise (``snap_depth + snap_depth_quad z^2``) is exactly zero: a static surface's guess would
otherwise carry the depth noise of both ends. Each guess has a confidence in [0, 1]: (1 - (r / r_max)^2) (1 - (m / photo)^2) times
(1 - (e / e_max)^2) for the depth agreement e at either end (and 0 where a check fails). The guesses ride in
``Sequence.point_data`` (``guide_fw``, ``guide_fw_w``: towards the next frame, zero for the last;
``guide_bw``, ``guide_bw_w``: towards the previous frame, zero for the first), computed by
``capture.preprocess.build_sequence`` (option ``appearance``) for the points it keeps, so that
capping, slicing and ``Sequence.save`` carry them.

Sparse feature matches (SIFT/ORB) are not used: SIFT with a ratio test finds a handful of
matches on textureless cloth, where the dense flow covers most of the garment.

NumPy and OpenCV only.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

import numpy as np

POINT_DATA_KEYS = ("guide_fw", "guide_fw_w", "guide_bw", "guide_bw_w")

_PRESETS = {"ultrafast": 0, "fast": 1, "medium": 2}  # cv2.DISOPTICAL_FLOW_PRESET_*


@dataclass(frozen=True)
class AppearanceOptions:
    """Pixels and metres."""

    preset: str = "medium"  # DIS preset: ultrafast, fast or medium
    fb_px: float = 1.5  # forward-backward residual allowed (pixels), plus fb_rel x |flow|
    fb_rel: float = 0.05
    window: int = 2  # half-width of the depth window at the far end (5 x 5)
    depth_tol: float = 0.02  # a depth agrees with its window's median within depth_tol + depth_tol_rel x z
    depth_tol_rel: float = 0.02
    max_motion: float = 1.0  # guesses longer than this (metres) are dropped
    photo: float = 25.0  # gray levels: mean absolute difference (5 x 5) of the image and the other one warped back
    snap_px: float = 0.5  # a guess is exactly zero when its image motion is under this (pixels) ...
    snap_depth: float = 0.01  # ... and its depth change under snap_depth + snap_depth_quad x z^2 (metres)
    snap_depth_quad: float = 0.005
    workers: int | None = (
        None  # frame pairs computed at once (threads): None = the cores (at most 4), 1 = one after the other
    )

    def __post_init__(self):
        if self.preset not in _PRESETS:
            raise ValueError(f"appearance preset must be one of {', '.join(_PRESETS)}, got {self.preset!r}")
        for name in ("fb_px", "depth_tol", "max_motion", "photo"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"appearance option {name} must be a finite number > 0, got {v!r}")
        for name in ("fb_rel", "depth_tol_rel", "snap_px", "snap_depth", "snap_depth_quad"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
                raise ValueError(f"appearance option {name} must be a finite number >= 0, got {v!r}")
        if isinstance(self.window, bool) or not isinstance(self.window, (int, np.integer)) or not 0 <= self.window <= 5:
            raise ValueError(f"appearance option window must be an integer in 0..5, got {self.window!r}")
        if self.workers is not None and (
            isinstance(self.workers, bool) or not isinstance(self.workers, (int, np.integer)) or self.workers < 1
        ):
            raise ValueError(f"appearance option workers must be None or an integer >= 1, got {self.workers!r}")


def to_gray(color: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB (or (H, W) already gray) -> (H, W) uint8."""
    import cv2

    c = np.asarray(color)
    if c.ndim == 2:
        return np.ascontiguousarray(c.astype(np.uint8))
    return cv2.cvtColor(np.ascontiguousarray(c.astype(np.uint8)), cv2.COLOR_RGB2GRAY)


def dense_flow(
    gray0: np.ndarray, gray1: np.ndarray, preset: str = "medium", init: np.ndarray | None = None
) -> np.ndarray:
    """(H, W, 2) float32 optical flow (dx = columns, dy = rows) from gray0 to gray1 (DIS), from
    the initial flow ``init`` (H, W, 2) when given."""
    import cv2

    dis = cv2.DISOpticalFlow_create(_PRESETS[preset])
    if init is None:
        return dis.calc(gray0, gray1, None)
    return dis.calc(gray0, gray1, np.ascontiguousarray(init, np.float32))


def reversed_flow(flow: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """An estimate of the reverse flow (H, W, 2) from ``flow`` (source -> destination) and the
    source depth (H, W, metres, 0 = none): each source pixel's -f splatted at its nearest
    destination pixel (the nearer surface wins where two land on one pixel), the holes filled by
    normalised box blurs of growing size (5 ... 135 px). DIS's own reverse flow loses a large
    motion that its forward flow finds (a garment lifted 100 px: photometric error 33 vs 12
    levels on the real pair); started from this estimate it keeps it."""
    import cv2

    H, W = flow.shape[:2]
    f = np.asarray(flow, np.float32).reshape(-1, 2)
    rr, cc = np.divmod(np.arange(H * W, dtype=np.int32), np.int32(W))
    tr = np.rint(rr + f[:, 1]).astype(np.int32)
    tc = np.rint(cc + f[:, 0]).astype(np.int32)
    ok = np.flatnonzero((tr >= 0) & (tr < H) & (tc >= 0) & (tc < W))
    z = np.asarray(depth, np.float64).reshape(-1)[ok]
    zk = np.where(z > 0, np.rint(np.minimum(z, 1e5) * 1e4), 2**31 - 1).astype(np.int32)  # 0.1 mm; none: behind all
    order = ok[np.argsort(-zk)]  # far first: the nearer writes last (ties: one fixed order)
    flat = tr[order] * W + tc[order]
    out = np.zeros((H * W, 2), np.float32)
    have = np.zeros(H * W, np.float32)
    out[flat] = -f[order]
    have[flat] = 1.0
    out, have = out.reshape(H, W, 2), have.reshape(H, W)
    for k in (5, 15, 45, 135):
        if have.all():
            break
        num = cv2.blur(out * have[..., None], (k, k))
        den = cv2.blur(have, (k, k))
        fill = (have == 0) & (den > 1e-6)
        out[fill] = num[fill] / den[fill][:, None]
        have[fill] = 1.0
    return out


def _bilinear(img: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """img (H, W, C) sampled at float (rows, cols) inside the image -> (N, C)."""
    H, W = img.shape[:2]
    r0 = np.clip(np.floor(rows).astype(np.int64), 0, H - 1)
    c0 = np.clip(np.floor(cols).astype(np.int64), 0, W - 1)
    r1, c1 = np.minimum(r0 + 1, H - 1), np.minimum(c0 + 1, W - 1)
    fr = (rows - r0)[:, None]
    fc = (cols - c0)[:, None]
    return (1 - fr) * ((1 - fc) * img[r0, c0] + fc * img[r0, c1]) + fr * ((1 - fc) * img[r1, c0] + fc * img[r1, c1])


def _windows(depth: np.ndarray, rows: np.ndarray, cols: np.ndarray, w: int):
    """Depth values (N, (2w+1)^2) around integer pixels (NaN where invalid or outside), and the
    window offsets (K, 2) (row, col)."""
    H, W = depth.shape
    off = np.array([(dr, dc) for dr in range(-w, w + 1) for dc in range(-w, w + 1)], np.int64)
    rr = rows[:, None] + off[None, :, 0]
    cc = cols[:, None] + off[None, :, 1]
    inside = (rr >= 0) & (rr < H) & (cc >= 0) & (cc < W)
    vals = depth[np.clip(rr, 0, H - 1), np.clip(cc, 0, W - 1)].astype(np.float64)
    vals[~inside | ~(vals > 0)] = np.nan
    return vals, off


def _nanmedian(vals: np.ndarray) -> np.ndarray:
    """Row medians of (N, K) ignoring NaN (NaN for a row with none), as np.nanmedian, by one sort."""
    s = np.sort(vals, axis=1)  # NaN last
    k = np.isfinite(vals).sum(1)
    lo, hi = np.maximum((k - 1) // 2, 0), np.maximum(k // 2, 0)
    rows = np.arange(len(vals))
    med = 0.5 * (s[rows, lo] + s[rows, hi])
    med[k == 0] = np.nan
    return med


def _agreement(z: np.ndarray, med: np.ndarray, opts: AppearanceOptions) -> np.ndarray:
    """Depth agreement factor in [0, 1] (0: disagrees, a flying pixel or a depth edge)."""
    tol = opts.depth_tol + opts.depth_tol_rel * np.abs(med)
    e = np.abs(z - med) / tol
    out = np.clip(1.0 - e * e, 0.0, 1.0)
    out[~np.isfinite(out)] = 0.0
    return out


def photometric(gray_src: np.ndarray, gray_dst: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """(H, W) float32: the mean absolute difference over 5 x 5 pixels between the source image
    and the destination image warped back by ``flow`` (gray levels)."""
    import cv2

    H, W = gray_src.shape
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    warped = cv2.remap(
        gray_dst.astype(np.float32),
        xx + flow[..., 0],
        yy + flow[..., 1],
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return cv2.blur(np.abs(warped - gray_src.astype(np.float32)), (5, 5))


def lift(
    flow: np.ndarray,
    back: np.ndarray,
    depth_src: np.ndarray,
    depth_dst: np.ndarray,
    K: np.ndarray,
    pixels: np.ndarray,
    points: np.ndarray,
    opts: AppearanceOptions | None = None,
    photo=None,
):
    """Guesses for one direction of one frame pair.

    flow (H, W, 2): source -> destination image flow (dx, dy); back (H, W, 2): destination ->
    source; depth_src / depth_dst (H, W) metres, 0 where invalid (outside the depth range
    included); K (3, 3); pixels (N, 2) int (row, col) of the source points; points (N, 3) metres
    (source camera); photo (H, W) or None: ``photometric``'s difference. Returns guess (N, 3) float32 metres (X' - p, zero where there is none),
    confidence (N,) float32 in [0, 1], and a dict of counts (``fb_ok``, ``depth_ok``, ``bound_ok``).
    """
    opts = opts or AppearanceOptions()
    H, W = depth_dst.shape
    n = len(pixels)
    guess = np.zeros((n, 3), np.float32)
    conf = np.zeros(n, np.float32)
    if n == 0:
        return guess, conf, {"points": 0, "fb_ok": 0, "depth_ok": 0, "bound_ok": 0}
    r, c = pixels[:, 0].astype(np.int64), pixels[:, 1].astype(np.int64)
    f = flow[r, c].astype(np.float64)  # (dx, dy)
    tr, tc = r + f[:, 1], c + f[:, 0]
    inside = (tr >= 0) & (tr <= H - 1) & (tc >= 0) & (tc <= W - 1)
    b = np.zeros_like(f)
    b[inside] = _bilinear(back, tr[inside], tc[inside])
    res = np.linalg.norm(f + b, axis=1)
    rmax = opts.fb_px + opts.fb_rel * np.linalg.norm(f, axis=1)
    c_fb = np.where(inside, np.clip(1.0 - (res / rmax) ** 2, 0.0, 1.0), 0.0)
    if photo is not None:  # an occluder appearing in the other frame: its colour differs
        c_fb = c_fb * np.clip(1.0 - (photo[r, c] / opts.photo) ** 2, 0.0, 1.0)
    fb_ok = c_fb > 0

    # the far end: the valid depth nearest x' in the window, and its agreement with the window
    w = int(opts.window)
    ri = np.clip(np.rint(tr), 0, H - 1).astype(np.int64)
    ci = np.clip(np.rint(tc), 0, W - 1).astype(np.int64)
    vals, off = _windows(depth_dst, ri, ci, w)
    d2 = (ri[:, None] + off[None, :, 0] - tr[:, None]) ** 2 + (ci[:, None] + off[None, :, 1] - tc[:, None]) ** 2
    d2 = np.where(np.isfinite(vals), d2, np.inf)
    k = np.argmin(d2, axis=1)
    has = np.isfinite(d2[np.arange(n), k])
    z = np.where(has, vals[np.arange(n), k], np.nan)
    med_dst = _nanmedian(vals)
    svals, _ = _windows(depth_src, r, c, w)  # the source end: the point's own depth against its window's
    med_src = _nanmedian(svals)
    c_dst = np.where(has, _agreement(z, med_dst, opts), 0.0)
    c_src = _agreement(points[:, 2].astype(np.float64), med_src, opts)
    depth_ok = fb_ok & (c_dst > 0) & (c_src > 0)

    # both ends lifted at their window's median depth (which the pixel's own depth agrees with):
    # the surface's motion, without the depth noise of the two single pixels
    Kinv = np.linalg.inv(np.asarray(K, np.float64))
    zz = np.where(has & np.isfinite(med_dst), med_dst, 0.0)
    X = (Kinv @ np.stack([tc, tr, np.ones(n)])).T * zz[:, None]  # pixel (u = col, v = row)
    zs = np.where(np.isfinite(med_src), med_src, 0.0)
    X0 = (Kinv @ np.stack([c.astype(np.float64), r.astype(np.float64), np.ones(n)])).T * zs[:, None]
    g = X - X0
    # static: no image motion and a depth change within the sensor's noise is no motion at all
    # (a static surface's guess otherwise carries the depth noise of both ends: 1.8 cm at 3 m)
    still = (np.linalg.norm(f, axis=1) < opts.snap_px) & (
        np.abs(zz - zs) < opts.snap_depth + opts.snap_depth_quad * zs**2
    )
    g[still] = 0.0
    bound_ok = depth_ok & (np.linalg.norm(g, axis=1) <= opts.max_motion) & np.isfinite(g).all(1)
    cf = np.where(bound_ok, c_fb * c_dst * c_src, 0.0)
    guess[bound_ok] = g[bound_ok].astype(np.float32)
    conf[:] = cf.astype(np.float32)
    return (
        guess,
        conf,
        {"points": int(n), "fb_ok": int(fb_ok.sum()), "depth_ok": int(depth_ok.sum()), "bound_ok": int(bound_ok.sum())},
    )


def pair_guesses(
    gray0, gray1, depth0, depth1, K, pixels0, points0, pixels1, points1, opts: AppearanceOptions | None = None
):
    """Both directions of one frame pair: (fw (N0, 3), fw_w (N0,), bw (N1, 3), bw_w (N1,), info)
    with ``info`` {"flow_seconds", "lift_seconds", "fw": counts, "bw": counts}."""
    opts = opts or AppearanceOptions()
    t0 = time.perf_counter()
    f01 = dense_flow(gray0, gray1, opts.preset)
    f10 = dense_flow(gray1, gray0, opts.preset, init=reversed_flow(f01, depth0))
    t1 = time.perf_counter()
    fw, fw_w, cf = lift(f01, f10, depth0, depth1, K, pixels0, points0, opts, photometric(gray0, gray1, f01))
    bw, bw_w, cb = lift(f10, f01, depth1, depth0, K, pixels1, points1, opts, photometric(gray1, gray0, f10))
    return fw, fw_w, bw, bw_w, {"flow_seconds": t1 - t0, "lift_seconds": time.perf_counter() - t1, "fw": cf, "bw": cb}


class Builder:
    """Guesses for a stream of kept frames (``build_sequence``): ``add`` each kept frame's gray
    image, masked depth (0 outside the depth range), pixels and points in order; ``point_data``
    at the end. With ``workers`` > 1 (the default on a machine with several cores) the frame
    pairs run in a thread pool (OpenCV's optical flow and most of NumPy release the GIL) while
    the next frames are read, the last pair in the calling thread (a two-frame recording's
    only pair: no thread); the guesses are the same as one pair after the other. At most
    2 x workers + 1 pairs wait at a time, each holding its two frames' images."""

    def __init__(self, K, opts: AppearanceOptions | None = None):
        self.K = np.asarray(K, np.float64)
        self.opts = opts or AppearanceOptions()
        self.workers = self.opts.workers or max(1, min(4, os.cpu_count() or 1))
        self.prev = None
        self.fw, self.fw_w, self.bw, self.bw_w = [], [], [], []
        self.seconds = 0.0  # what the guide held the reading up (wall): computing, or waiting for the pool
        self.pair_seconds = 0.0  # the pairs' own compute time, summed
        self._infos = []  # (index of the pair's first frame, pair_guesses' info)
        self._pool = None
        self._pending = []  # (frame index of the pair's first frame, future)
        self._held = None  # (index, arguments) of the newest pair, submitted when a next frame comes

    def _pair(self, *a):
        t0 = time.perf_counter()
        out = pair_guesses(*a, self.opts)
        return out, time.perf_counter() - t0

    def _store(self, i, result):
        (fw, fw_w, bw, bw_w, info), sec = result
        self.fw[i], self.fw_w[i], self.bw[i + 1], self.bw_w[i + 1] = fw, fw_w, bw, bw_w
        self.pair_seconds += sec
        self._infos.append((i, info))

    def _drain(self, keep: int):
        while len(self._pending) > keep:
            i, fut = self._pending.pop(0)
            self._store(i, fut.result())

    def add(self, gray, depth, pixels, points):
        n = len(points)
        self.fw.append(np.zeros((n, 3), np.float32))
        self.fw_w.append(np.zeros(n, np.float32))
        self.bw.append(np.zeros((n, 3), np.float32))
        self.bw_w.append(np.zeros(n, np.float32))
        if self.prev is not None:
            g0, d0, px0, p0 = self.prev
            i = len(self.fw) - 2
            t0 = time.perf_counter()
            args = (g0, gray, d0, depth, self.K, px0, p0, pixels, points)
            if self.workers == 1:
                self._store(i, self._pair(*args))
            else:  # the pair waits for the next frame: the last one (a two-frame recording's only one) runs here
                if self._held is not None:
                    if self._pool is None:
                        from concurrent.futures import ThreadPoolExecutor

                        self._pool = ThreadPoolExecutor(self.workers, thread_name_prefix="appearance")
                    self._pending.append((self._held[0], self._pool.submit(self._pair, *self._held[1])))
                    self._drain(2 * self.workers)
                self._held = (i, args)
            self.seconds += time.perf_counter() - t0
        self.prev = (gray, depth, pixels, points)

    def finish(self):
        """Computes the newest pair here and waits for those still running in the pool
        (``point_data`` and ``summary`` call it)."""
        if self._pending or self._pool is not None or self._held is not None:
            t0 = time.perf_counter()
            try:
                if self._held is not None:
                    held, self._held = self._held, None
                    self._store(held[0], self._pair(*held[1]))
                self._drain(0)
            finally:
                if self._pool is not None:
                    self._pool.shutdown(wait=True, cancel_futures=True)
                    self._pool = None
                self._pending = []
            self.seconds += time.perf_counter() - t0

    @property
    def pairs(self) -> list:
        """pair_guesses' info of each finished pair, in frame order."""
        return [info for _, info in sorted(self._infos, key=lambda p: p[0])]

    def point_data(self) -> dict:
        self.finish()
        return {"guide_fw": self.fw, "guide_fw_w": self.fw_w, "guide_bw": self.bw, "guide_bw_w": self.bw_w}

    def summary(self) -> dict:
        """JSON-able: seconds (what the guide held the reading up), pair_seconds (the pairs' own
        compute, summed), pairs, workers, and the fraction of points with a guess each way."""
        self.finish()
        nf = sum(len(w) for w in self.fw_w[:-1])
        nb = sum(len(w) for w in self.bw_w[1:])
        return {
            "seconds": self.seconds,
            "pair_seconds": self.pair_seconds,
            "pairs": len(self.pairs),
            "workers": self.workers,
            "preset": self.opts.preset,
            "coverage_fw": float(sum((w > 0).sum() for w in self.fw_w[:-1]) / max(nf, 1)),
            "coverage_bw": float(sum((w > 0).sum() for w in self.bw_w[1:]) / max(nb, 1)),
        }
