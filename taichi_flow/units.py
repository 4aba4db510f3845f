"""Model units and the time feature.

The field works in model units = (metres - offset) * scale. The authors scaled tabletop data x35
so that their LiDAR constants carry over (truncation 2.0 on squared distance = 4 cm at scale 35,
speed cap 6.0 per frame). Each preset's scale is in ``presets.py``.
Time feature (docs/objective.md §1): t = idx / (N - 1) - 0.5 over the whole sequence, 0 for N = 1.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

@dataclass
class Units:
    scale: float = 35.0  # model units per metre
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))  # metres, subtracted first

    def __post_init__(self):
        self.scale = float(self.scale)
        self.offset = np.asarray(self.offset, dtype=np.float64).reshape(3)
        if not (self.scale > 0 and np.isfinite(self.scale)):
            raise ValueError(f"scale must be a positive number, got {self.scale}")

    def to_model(self, p_m: np.ndarray) -> np.ndarray:
        """(N, 3) metres -> (N, 3) model units (float64)."""
        return (np.asarray(p_m, np.float64) - self.offset) * self.scale

    def to_metres(self, p_model: np.ndarray) -> np.ndarray:
        return np.asarray(p_model, np.float64) / self.scale + self.offset

    def flow_to_metres(self, f_model: np.ndarray) -> np.ndarray:
        return np.asarray(f_model, np.float64) / self.scale

    def as_dict(self) -> dict:
        return {"scale": self.scale, "offset": self.offset.tolist()}


def time_feature(idx: float, num_frames: int) -> float:
    """The field's time input for (possibly fractional) frame index ``idx`` of an N-frame sequence."""
    return 0.0 if num_frames <= 1 else float(idx) / (num_frames - 1) - 0.5
