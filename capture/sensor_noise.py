"""A structured-light (Kinect-class) depth sensor model applied to a clean rendered depth image.

``capture.synthetic`` renders exact depth; ``apply`` turns it into what a Kinect-class sensor
returns, with a per-pixel record of what happened to each pixel (``CODES``) so that the ground
truth can be defined for every measured pixel. All randomness comes from the ``rng`` passed in.

The model, in the order it is applied:

1. **Lateral quantisation.** A structured-light sensor matches a window of the projected
   pattern, so depth edges land on a ragged, locally shifted pixel grid. Each pixel shows the
   surface seen by a neighbour at most one pixel away, chosen by a smooth random offset field
   (``lateral_px``, the field's spread in pixels).
2. **Flying pixels.** At a depth edge (a 4-neighbour jump over ``edge_jump_m``) a pixel, with
   probability ``flying``, returns a depth blended between the foreground and the background:
   ``a z_self + (1 - a) z_other`` with a uniform in [0.15, 0.85]. It lies on neither surface.
3. **Axial noise.** ``sigma(z) = axial_mm * (z / 1 m)^2`` millimetres (Khoshelham and Elberink's
   fit for the Kinect v1 is ~1.4 mm z^2; the default 2.3 is set from the shared real garment
   pair's wall and shirt, docs/history.md §16). A fraction ``correlated`` of the variance is
   spatially correlated over ``corr_px`` pixels (at 640 pixels wide, scaled with the width): a
   real sensor's noise comes in blobs, as the real pair's does; the rest is white.
4. **Disparity quantisation.** With ``disparity_step`` > 0 pixels, depth is rounded on the
   disparity grid ``d = f b / z`` (a raw Kinect v1: 1/8 pixel, baseline 7.5 cm: ~1 cm steps at
   2 m). Off by default: the shared real frames show 1 mm levels (the driver interpolates).
5. **Missing returns** (depth 0), each pixel's first cause recorded: no surface, outside
   ``range_m`` or in the registration border ``border_px`` (left, right, top, bottom at 640
   pixels wide, scaled with the width: the real pair's depth, registered to its colour, has no
   return there); random discs covering ``holes`` of the image; the projector's shadow with
   probability ``shadow`` (the mask is the caller's, which can ray-cast from the projector,
   ``baseline_m`` to the camera's right); edge pixels with probability ``edge_drop``; grazing
   incidence (``|cos| < grazing_cos``: dropped with probability rising linearly to 1 at 0); dark
   or shiny patches (a mask given by the caller, fixed on the surfaces).

What the ground truth means for a measured pixel (``source`` in ``apply``'s result): the
surface point that the pixel's measurement comes from, i.e. the clean hit of the pixel itself or,
after the lateral shift, of its neighbour; a flying pixel takes the surface point (its own or
the neighbour's across the edge) whose clean depth is nearer its blended depth. Its flow and
label are that surface point's: the flow of the true surface, never a flow of the noise.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

__all__ = ["SensorModel", "CODES", "apply", "axial_sigma", "value_noise", "fbm"]

# What happened at a pixel (the uint8 written to gt/sensor_%06d.npy).
CODES = {
    0: "measured",  # the true surface, with noise (and possibly a lateral shift)
    1: "flying",  # blended between foreground and background depth at an edge
    2: "shadow",  # no return: the projector's shadow
    3: "edge",  # no return: dropped at a depth edge
    4: "grazing",  # no return: grazing incidence
    5: "dark",  # no return: a dark or shiny patch of the surface
    6: "blob",  # no return: a random disc (IR interference, missing patches)
    7: "none",  # no return: no surface, or outside the sensor's range
}


@dataclass(frozen=True)
class SensorModel:
    axial_mm: float = 2.3
    correlated: float = 0.9
    corr_px: float = 4.5
    lateral_px: float = 0.6
    flying: float = 0.04
    edge_jump_m: float = 0.04
    edge_drop: float = 0.25
    grazing_cos: float = 0.25
    disparity_step: float = 0.0
    baseline_m: float = 0.075
    shadow: float = 1.0
    holes: float = 0.0
    range_m: tuple = field(default=(0.4, 4.5))
    border_px: tuple = field(default=(12, 3, 4, 4))

    def __post_init__(self):
        object.__setattr__(self, "range_m", tuple(float(x) for x in self.range_m))
        object.__setattr__(self, "border_px", tuple(int(x) for x in self.border_px))

    def to_dict(self):
        d = asdict(self)
        d["range_m"] = list(self.range_m)
        d["border_px"] = list(self.border_px)
        return d


def axial_sigma(z, model: SensorModel):
    """Axial noise standard deviation (metres) at depth z (metres)."""
    return model.axial_mm * 1e-3 * np.asarray(z, float) ** 2


def _smooth_field(shape, sigma_px, rng):
    """A zero-mean, unit-variance Gaussian random field correlated over sigma_px pixels."""
    import cv2

    g = rng.standard_normal(shape).astype(np.float32)
    if sigma_px <= 0:
        return g.astype(np.float64)
    k = int(2 * round(3 * sigma_px) + 1)
    s = cv2.GaussianBlur(g, (k, k), sigma_px, borderType=cv2.BORDER_REFLECT).astype(np.float64)
    return s / max(float(s.std()), 1e-12)


def _edge_partner(z, jump):
    """(H, W) bool edge mask and the flat index of each pixel's neighbour across its largest
    4-neighbour depth jump (> jump metres; misses count as far). -1 where none."""
    H, W = z.shape
    zz = np.where(np.isfinite(z), z, 1e3)
    idx = np.arange(H * W).reshape(H, W)
    best = np.zeros((H, W))
    partner = np.full((H, W), -1, np.int64)
    for dy, dx in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        nb = np.full((H, W), np.nan)
        ni = np.full((H, W), -1, np.int64)
        ys = slice(max(dy, 0), H + min(dy, 0))
        yd = slice(max(-dy, 0), H + min(-dy, 0))
        xs = slice(max(dx, 0), W + min(dx, 0))
        xd = slice(max(-dx, 0), W + min(-dx, 0))
        nb[yd, xd] = zz[ys, xs]
        ni[yd, xd] = idx[ys, xs]
        d = np.abs(nb - zz)
        better = np.isfinite(d) & (d > jump) & (d > best)
        best[better] = d[better]
        partner[better] = ni[better]
    edge = (partner >= 0) & np.isfinite(z)
    return edge, partner


def hole_discs(height, width, fraction, rng):
    """(H, W) bool: random discs (radius 2-8 % of the width) covering about ``fraction`` of the
    image (the first disc that reaches it ends the draw)."""
    mask = np.zeros((height, width), bool)
    rr, cc = np.mgrid[0:height, 0:width]
    for _ in range(1000):
        if mask.mean() >= fraction:
            break
        r = rng.uniform(0.02, 0.08) * width
        y, x = rng.uniform(0, height), rng.uniform(0, width)
        mask |= (rr - y) ** 2 + (cc - x) ** 2 <= r * r
    return mask


def apply(z, cos_inc, fx, rng, model: SensorModel, *, shadow=None, dark=None):
    """Apply the sensor model to a clean depth image.

    z (H, W) metres, NaN where the ray hits nothing; cos_inc (H, W) |cos| of the incidence angle;
    fx the focal length in pixels (for the disparity grid); shadow, dark (H, W) bool or None
    (pixels in the projector's shadow; pixels on dark or shiny patches).

    -> dict: ``depth`` (H, W) metres, 0 where no return; ``source`` (H, W) int64 flat index of
    the clean pixel whose surface point the measurement shows (-1 no return); ``code`` (H, W)
    uint8 (``CODES``).
    """
    z = np.asarray(z, float)
    H, W = z.shape
    n = H * W
    # 1. lateral quantisation: each pixel shows a neighbour's surface (offsets in {-1, 0, 1})
    src = np.arange(n).reshape(H, W)
    if model.lateral_px > 0:
        oy = np.clip(np.rint(model.lateral_px * _smooth_field((H, W), 1.5, rng)), -1, 1).astype(np.int64)
        ox = np.clip(np.rint(model.lateral_px * _smooth_field((H, W), 1.5, rng)), -1, 1).astype(np.int64)
        rr, cc = np.mgrid[0:H, 0:W]
        src = np.clip(rr + oy, 0, H - 1) * W + np.clip(cc + ox, 0, W - 1)
    src = src.ravel()
    z1 = z.ravel()[src].reshape(H, W)
    cos1 = np.asarray(cos_inc, float).ravel()[src].reshape(H, W)
    code = np.zeros((H, W), np.uint8)
    # 2. flying pixels at depth edges
    edge, partner = _edge_partner(z1, model.edge_jump_m)
    zf = z1.ravel().copy()
    pf = partner.ravel()
    fly = edge.ravel() & (pf >= 0)
    fly[fly] = np.isfinite(zf[np.maximum(pf[fly], 0)])
    fly &= rng.random(n) < model.flying
    if fly.any():
        a = rng.uniform(0.15, 0.85, int(fly.sum()))
        z_self, z_other = zf[fly], zf[pf[fly]]
        blend = a * z_self + (1 - a) * z_other
        zf[fly] = blend
        nearer_other = np.abs(blend - z_other) < np.abs(blend - z_self)
        s = src[fly]
        s[nearer_other] = src[pf[fly][nearer_other]]
        src[fly] = s
        code.ravel()[fly] = 1
    # 3. axial noise, partly spatially correlated
    c = min(max(model.correlated, 0.0), 1.0)
    eps = np.sqrt(1 - c) * rng.standard_normal(n)
    if c > 0:
        eps += np.sqrt(c) * _smooth_field((H, W), model.corr_px * W / 640, rng).ravel()
    zn = zf + axial_sigma(np.where(np.isfinite(zf), zf, 0.0), model) * eps
    # 4. disparity quantisation
    if model.disparity_step > 0:
        fb = fx * model.baseline_m
        with np.errstate(divide="ignore", invalid="ignore"):
            d = np.rint(fb / zn / model.disparity_step) * model.disparity_step
            zn = np.where(d > 0, fb / d, np.nan)
    # 5. missing returns
    drop = np.zeros(n, np.uint8)

    def mark(mask, k):
        m = mask & (drop == 0)
        drop[m] = k

    finite = np.isfinite(zf)
    out_of_range = ~finite | ~np.isfinite(zn) | (zn < model.range_m[0]) | (zn > model.range_m[1])
    bl, br, bt, bb = (int(round(b * W / 640)) for b in model.border_px)
    border = np.zeros((H, W), bool)
    border[:, :bl] = border[:, W - br :] = border[:bt] = border[H - bb :] = True
    mark(out_of_range | border.ravel(), 7)
    if model.holes > 0:
        mark(hole_discs(H, W, model.holes, rng).ravel(), 6)
    if shadow is not None and model.shadow > 0:
        mark(np.asarray(shadow, bool).ravel()[src] & (rng.random(n) < model.shadow), 2)
    mark(edge.ravel() & ~fly & (rng.random(n) < model.edge_drop), 3)
    if model.grazing_cos > 0:
        p = np.clip((model.grazing_cos - cos1.ravel()) / model.grazing_cos, 0, 1)
        mark(finite & (rng.random(n) < p), 4)
    if dark is not None:
        mark(np.asarray(dark, bool).ravel()[src], 5)
    lost = drop > 0
    code.ravel()[lost] = drop[lost]
    depth = np.where(lost, 0.0, zn)
    src = np.where(lost, -1, src)
    return {"depth": depth.reshape(H, W), "source": src.reshape(H, W), "code": code}


# ----------------------------------------------------------------------------- textures


def value_noise(P, seed=0):
    """Smooth value noise in [0, 1] at points P (N, 3) in lattice units (one cell = 1)."""
    P = np.asarray(P, float)
    i = np.floor(P).astype(np.int64)
    f = P - i
    w = f * f * (3 - 2 * f)
    out = np.zeros(len(P))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                h = (
                    ((i[:, 0] + dx) * 73856093)
                    ^ ((i[:, 1] + dy) * 19349663)
                    ^ ((i[:, 2] + dz) * 83492791)
                    ^ (seed * 2654435761)
                )
                h = (h ^ (h >> 13)) * 1274126177
                h = h ^ (h >> 16)
                v = (h & 0xFFFF) / 65535.0
                wx = w[:, 0] if dx else 1 - w[:, 0]
                wy = w[:, 1] if dy else 1 - w[:, 1]
                wz = w[:, 2] if dz else 1 - w[:, 2]
                out += wx * wy * wz * v
    return out


def fbm(P, octaves=4, seed=0):
    """Fractal sum of ``octaves`` value noises (each twice as fine, half as strong), in [0, 1]."""
    P = np.asarray(P, float)
    tot, norm = np.zeros(len(P)), 0.0
    for k in range(octaves):
        a = 0.5**k
        tot += a * value_noise(P * (2**k), seed + 17 * k)
        norm += a
    return tot / norm
