"""Presets: one table of the defaults that depend on the kind of recording.

Used alike by ``FitConfig`` (the Python API), the CLI and the metrics, so that
``taichi_flow.fit(seq, FitConfig(preset=...))`` and ``taichi-flow fit --preset ...`` fit the
same way. Lengths are metres unless they say model units (metres x scale).

- ``tabletop``: depth cameras over a table. Scale 35 (the authors' choice: their LiDAR constants
  then carry over; the truncation radius sqrt(2) model units is 4 cm), at most 6,000 points per
  frame (a seeded sample, as the PyTorch reference samples).
- ``lidar``: Argoverse-2-like sweeps. Scale 1 (truncation 1.41 m), every point, the grid
  field's cells 2, 1, 0.5 m (chosen on the shared Argoverse 2 pair; see BENCHMARKS.md).
"""
from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Preset:
    name: str
    scale: float  # model units per metre
    max_points: int | None  # default cap on fitted points per frame; None = every point
    grid_cells: tuple | None  # grid field cell sizes (model units) at the preset's scale; None = the field's own
    metrics: dict = field(default_factory=dict)  # thresholds (see metrics.score_flow)


PRESETS = {
    "tabletop": Preset("tabletop", scale=35.0, max_points=6000, grid_cells=None, metrics={
        # thresholds in metres; dynamic_speed in m/s; bucket_width in m/frame
        "strict": 0.005, "relaxed": 0.01, "dynamic_speed": 0.03, "bucket_width": 0.004, "num_buckets": 25}),
    "lidar": Preset("lidar", scale=1.0, max_points=None, grid_cells=(2.0, 1.0, 0.5), metrics={
        "strict": 0.05, "relaxed": 0.10, "dynamic_speed": 0.5, "bucket_width": 0.04, "num_buckets": 50}),
}


def get(name: str) -> Preset:
    """The preset called ``name``; a ValueError naming the choices otherwise."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)}")
    return PRESETS[name]
