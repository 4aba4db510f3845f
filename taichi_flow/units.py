"""Model units and the time feature.

The field works in model units = (metres - offset) * scale. The authors scaled tabletop data x35
so that their LiDAR constants carry over (truncation 2.0 on squared distance = 4 cm at scale 35,
speed cap 6.0 per frame). Each preset's scale is in ``presets.py``.
Time feature (docs/objective.md §1): t = idx / (N - 1) - 0.5 over the whole sequence, 0 for N = 1.
When the front end skipped empty frames, the sequence's frames are not evenly spaced on the
recording's frame axis: ``frame_positions`` (recording frame minus the first one, per sequence
frame) then place them, so that a skipped frame is a real time gap for the field:
t = p(idx) / p[-1] - 0.5, with p interpolated linearly between frames for fractional indices.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np


@dataclass
class Units:
    scale: float = 35.0  # model units per metre
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))  # metres, subtracted first
    # sequence frame i's place on the recording's frame axis (recording frame - the first one);
    # None when the frames are consecutive (0, 1, ..., T-1), as for every recording without skips
    frame_positions: tuple | None = None

    def __post_init__(self) -> None:
        self.scale = float(self.scale)
        self.offset = np.asarray(self.offset, dtype=np.float64).reshape(3)
        if not (self.scale > 0 and np.isfinite(self.scale)):
            raise ValueError(f"scale must be a positive number, got {self.scale}")
        self.frame_positions = check_positions(self.frame_positions)

    def to_model(self, p_m: np.ndarray) -> np.ndarray:
        """(N, 3) metres -> (N, 3) model units (float64)."""
        return (np.asarray(p_m, np.float64) - self.offset) * self.scale

    def to_metres(self, p_model: np.ndarray) -> np.ndarray:
        return np.asarray(p_model, np.float64) / self.scale + self.offset

    def flow_to_metres(self, f_model: np.ndarray) -> np.ndarray:
        return np.asarray(f_model, np.float64) / self.scale

    def as_dict(self) -> dict:
        d = {"scale": self.scale, "offset": self.offset.tolist()}
        if self.frame_positions is not None:
            d["frame_positions"] = list(self.frame_positions)
        return d

    def time(self, idx: float, num_frames: int) -> float:
        """The field's time input for (fractional) sequence frame ``idx`` (see ``time_feature``)."""
        return time_feature(idx, num_frames, self.frame_positions)


def check_positions(positions: Sequence[int] | None) -> tuple | None:
    """``frame_positions`` as a tuple of ints 0 = p[0] < p[1] < ...; None when consecutive or None."""
    if positions is None:
        return None
    p = [int(v) for v in positions]
    if not p or p[0] != 0 or any(b <= a for a, b in zip(p, p[1:])):
        raise ValueError(f"frame_positions must be increasing integers from 0, got {list(positions)[:8]}")
    return None if p == list(range(len(p))) else tuple(p)


def positions_of(recording_frames: Sequence[int]) -> tuple | None:
    """Sequence frame -> recording frame indices (``Sequence.recording_frames``) -> ``frame_positions``."""
    fr = [int(v) for v in recording_frames]
    return check_positions([v - fr[0] for v in fr])


def time_feature(idx: float, num_frames: int, positions: Sequence[int] | None = None) -> float:
    """The field's time input for (possibly fractional) frame index ``idx`` of an N-frame sequence.

    positions: ``Units.frame_positions`` (None = evenly spaced frames: idx / (N - 1) - 0.5)."""
    if num_frames <= 1:
        return 0.0
    if positions is None:
        return float(idx) / (num_frames - 1) - 0.5
    if len(positions) != num_frames:
        raise ValueError(f"frame_positions has {len(positions)} entries for {num_frames} frames")
    p = float(np.interp(float(idx), np.arange(num_frames, dtype=np.float64), np.asarray(positions, np.float64)))
    return p / positions[-1] - 0.5


def frame_of_time(t: float, num_frames: int, positions: Sequence[int] | None = None) -> float:
    """The inverse of ``time_feature``: the fractional sequence frame at time input t, clamped to
    the sequence (the grid field's frame slots are sequence frames)."""
    if num_frames <= 1:
        return 0.0
    if positions is None:
        s = (float(t) + 0.5) * (num_frames - 1)
    else:
        s = float(
            np.interp(
                (float(t) + 0.5) * positions[-1],
                np.asarray(positions, np.float64),
                np.arange(num_frames, dtype=np.float64),
            )
        )
    return min(max(s, 0.0), float(num_frames - 1))
