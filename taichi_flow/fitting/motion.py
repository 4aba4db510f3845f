"""How far a recording's points move between frames, estimated from the points alone.

The truncated Chamfer only sees motion under its truncation radius (docs/objective.md §2.4): a
point whose true match in the next frame is farther than that gets no pull towards it. So the
radius must cover the recording's motion, and that is a property of the data, not of the sensor.

The estimate: for up to ``max_pairs`` consecutive frame pairs, both ways, each point's distance
to its nearest neighbour in the other frame (scipy's cKDTree, on a seeded sample of at most
``max_points`` points per frame), and a high quantile of those distances over all pairs. A
nearest-neighbour distance never exceeds the point's true motion, so the figure is a lower
bound on the fast movers' motion; ``choose`` therefore asks for a radius a factor above it. The
sample must be dense (tens of thousands of points): on a sparse one the sampling spacing itself
reaches the quantile. A small object (a few points in a thousand) does not reach the quantile,
and a mover's distance saturates at the gap to the surface under it (a 2 cm ball on a table
reads at most about 2 cm), which is why presets may ask for a wide first stage whatever the
estimate (``min_wide``). No
alignment is applied first: a moving camera's motion is flow the fit must see too (a fit
without poses), so it belongs in the bound.

The estimate also measures the scene's size (``extent``: the diagonal of the box holding the
1st-99th percentile of each axis, median over the measured frames), which bounds the widest
radius (``choose``): points that appear or vanish between frames (disocclusion, a hand entering)
read as motion, and a radius wider than a fraction of the scene would pull everything onto
everything.

NumPy and scipy only (no Taichi): the CLI prints the choice before any fitting work.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class MotionEstimate:
    """Per-frame motion statistics in metres per frame interval."""

    bound: float  # the quantile ``quantile`` of nearest-neighbour distances: fast movers' motion (lower bound)
    median: float  # median nearest-neighbour distance: sampling spacing plus noise (the floor)
    quantile: float
    pairs: int  # frame pairs measured
    extent: float = math.nan  # scene size: diagonal of the 1st-99th percentile box, metres (median over frames)

    def as_dict(self) -> dict:
        return asdict(self)


def estimate(
    frames, *, quantile: float = 0.999, max_pairs: int = 6, max_points: int = 30000, seed: int = 0
) -> MotionEstimate:
    """Motion bound of a list of T >= 2 frames of points ((N_i, 3) metres, one common unit).

    Pairs are spread evenly over the recording (at most ``max_pairs``); each frame contributes
    a seeded sample of at most ``max_points`` points."""
    from scipy.spatial import cKDTree

    T = len(frames)
    if T < 2:
        raise ValueError(f"a motion estimate needs at least 2 frames, got {T}")
    starts = np.unique(np.linspace(0, T - 2, min(max_pairs, T - 1)).round().astype(int))

    def sample(i):
        p = np.asarray(frames[i], np.float64)
        p = p[np.isfinite(p).all(1)]
        if len(p) > max_points:
            p = p[np.random.default_rng([seed, i]).choice(len(p), max_points, replace=False)]
        return p

    def surface(p):
        """The points on surfaces: their 4th neighbour in their own frame no farther than 3x the
        median such distance (isolated returns, e.g. depth noise left by plane removal, appear
        and vanish between frames and would read as motion)."""
        if len(p) < 8:
            return p
        k4 = cKDTree(p).query(p, k=5)[0][:, 4]
        return p[k4 <= 3.0 * np.median(k4)]

    d, ext = [], []
    for i in starts:
        a, b = sample(i), sample(i + 1)
        for p in (a, b):
            if len(p):
                lo, hi = np.percentile(p, [1.0, 99.0], axis=0)
                ext.append(float(np.linalg.norm(hi - lo)))
        if len(a) == 0 or len(b) == 0:
            continue
        sa, sb = surface(a), surface(b)
        d.append(cKDTree(b).query(sa)[0])
        d.append(cKDTree(a).query(sb)[0])
    if not d:
        raise ValueError("a motion estimate needs frames with points")
    d = np.concatenate(d)
    return MotionEstimate(
        bound=float(np.quantile(d, quantile)),
        median=float(np.median(d)),
        quantile=quantile,
        pairs=len(starts),
        extent=float(np.median(ext)),
    )


@dataclass(frozen=True)
class MotionChoice:
    """What the motion estimate sets: truncation radii (metres) of the coarse-to-fine stages,
    widest first, the last being the preset's own radius; and the grid field's cells (model units)."""

    radii: tuple  # metres, widest first; one entry = no coarse stage
    cells: tuple | None  # grid cell sizes, model units; None = the preset's / field's own

    def as_dict(self) -> dict:
        return {"radii_m": list(self.radii), "cells": None if self.cells is None else list(self.cells)}


# The widest radius is at most this fraction of the scene's size (MotionEstimate.extent).
MAX_SCENE_FRACTION = 0.25


def choose(
    est: MotionEstimate,
    *,
    scale: float,
    tau: float,
    factor: float,
    max_radius: float,
    min_wide: float = 1.0,
    base_cells=None,
    coarse_cell: bool = False,
    max_scene_fraction: float = MAX_SCENE_FRACTION,
) -> MotionChoice:
    """Radii and cells for a recording with motion ``est`` fitted at ``scale`` (model units per
    metre) with final truncation ``tau`` (model units squared).

    The wide radius is ``factor`` x the bound, at least ``min_wide`` x the preset's radius
    sqrt(tau) / scale and at most ``max_radius`` metres and ``max_scene_fraction`` x the scene's
    size ``est.extent`` (when measured); when it is not wider than the preset's
    radius by 25 %, one stage; above 2.5 x, a middle stage at the geometric mean. With
    ``coarse_cell`` and a wide stage, the grid gets one coarser level in front of ``base_cells``,
    of twice the wide radius (model units)."""
    fine = math.sqrt(tau) / scale
    cap = max_radius
    if math.isfinite(est.extent) and max_scene_fraction is not None:
        cap = min(cap, max_scene_fraction * est.extent)
    wide = min(max(factor * est.bound, min_wide * fine), cap)
    base = None if base_cells is None else tuple(float(h) for h in base_cells)
    if not wide > 1.25 * fine:
        return MotionChoice(radii=(fine,), cells=base)
    radii = (wide, math.sqrt(wide * fine), fine) if wide > 2.5 * fine else (wide, fine)
    cells = base
    if coarse_cell and base is not None and 2.0 * wide * scale > base[0]:
        cells = (round(2.0 * wide * scale, 3),) + base
    return MotionChoice(radii=radii, cells=cells)
