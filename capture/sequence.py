"""``Sequence``: the per-frame point clouds that a field is fitted to.

Units: points in float32 metres, times in seconds. ``points[i]`` is (N_i, 3) in the frame the
input was given in (for RGB-D: that frame's camera, OpenCV axes x right, y down, z forward).
``poses[i]`` (4, 4), when known, maps frame i's coordinates into one common frame (for RGB-D:
camera-to-world); the fit works in that common frame and reports flow back in each frame's own.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from capture.files import atomic_savez
from capture.geometry import rigid_transform


class SequenceError(ValueError):
    """A Sequence was given arrays of the wrong shape, dtype or with non-finite values."""


@dataclass
class Sequence:
    points: list  # T x (N_i, 3) float32 metres
    times: np.ndarray  # (T,) float64 seconds, strictly increasing
    colors: list | None = None  # T x (N_i, 3) uint8 RGB
    pixels: list | None = None  # T x (N_i, 2) int32 (row, col) source pixel
    intrinsics: np.ndarray | None = None  # (3, 3) float64 pinhole K
    image_size: tuple | None = None  # (H, W)
    poses: np.ndarray | None = None  # (T, 4, 4) float64 frame -> common frame
    source: str | None = None
    point_data: dict = field(default_factory=dict)  # name -> T x (N_i, ...) per-point arrays
    meta: dict = field(default_factory=dict)  # JSON-able extras (fps, depth_scale, preset hints)

    def __post_init__(self) -> None:
        self.points = [np.asarray(p) for p in self.points]
        self.times = np.asarray(self.times, dtype=np.float64)
        T = len(self.points)
        if T == 0:
            raise SequenceError("a Sequence needs at least one frame")
        if self.times.shape != (T,):
            raise SequenceError(f"times has shape {self.times.shape}, expected ({T},)")
        if not np.all(np.isfinite(self.times)):
            raise SequenceError("times contain NaN or infinite values")
        if T > 1 and not np.all(np.diff(self.times) > 0):
            raise SequenceError("times must be strictly increasing")
        for i, p in enumerate(self.points):
            if p.ndim != 2 or p.shape[1] != 3:
                raise SequenceError(f"points[{i}] has shape {p.shape}, expected (N, 3)")
            if p.dtype != np.float32:
                raise SequenceError(f"points[{i}] has dtype {p.dtype}, expected float32 metres")
            if not np.all(np.isfinite(p)):
                raise SequenceError(f"points[{i}] contains NaN or infinite coordinates")
        n = [len(p) for p in self.points]
        self.colors = self._per_point("colors", self.colors, n, (3,), np.uint8)
        self.pixels = self._per_point("pixels", self.pixels, n, (2,), np.int32)
        for k, v in list(self.point_data.items()):
            v = [np.asarray(a) for a in v]
            if len(v) != T or any(len(a) != m for a, m in zip(v, n)):
                raise SequenceError(f"point_data[{k!r}] does not have one entry per point of each frame")
            self.point_data[k] = v
        if self.intrinsics is not None:
            self.intrinsics = np.asarray(self.intrinsics, dtype=np.float64)
            if self.intrinsics.shape != (3, 3) or not np.all(np.isfinite(self.intrinsics)):
                raise SequenceError(f"intrinsics must be a finite (3, 3) matrix, got {self.intrinsics.shape}")
        if self.image_size is not None:
            self.image_size = tuple(int(v) for v in self.image_size)
            if len(self.image_size) != 2 or min(self.image_size) <= 0:
                raise SequenceError(f"image_size must be (H, W), got {self.image_size}")
        if self.poses is not None:
            self.poses = np.asarray(self.poses, dtype=np.float64)
            if self.poses.shape != (T, 4, 4) or not np.all(np.isfinite(self.poses)):
                raise SequenceError(f"poses must be finite (T, 4, 4) = ({T}, 4, 4), got {self.poses.shape}")

    @staticmethod
    def _per_point(name: str, arrs: list | None, n: list, tail: tuple, dtype: Any) -> list | None:
        if arrs is None:
            return None
        arrs = [np.asarray(a) for a in arrs]
        if len(arrs) != len(n):
            raise SequenceError(f"{name} has {len(arrs)} frames, points has {len(n)}")
        for i, (a, m) in enumerate(zip(arrs, n)):
            if a.shape != (m, *tail):
                raise SequenceError(f"{name}[{i}] has shape {a.shape}, expected {(m, *tail)}")
            if a.dtype != dtype:
                raise SequenceError(f"{name}[{i}] has dtype {a.dtype}, expected {np.dtype(dtype).name}")
        return arrs

    # ---- basic queries -------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.points)

    @property
    def num_points(self) -> list:
        return [len(p) for p in self.points]

    @property
    def fps(self) -> float:
        if "fps" in self.meta:
            return float(self.meta["fps"])
        if len(self) > 1:
            return float(1.0 / np.median(np.diff(self.times)))
        return 1.0

    def __getitem__(self, sl: int | slice) -> "Sequence":
        """Frames by a slice (a frame range); the result is a new Sequence."""
        if isinstance(sl, int):
            sl = slice(sl, sl + 1 if sl != -1 else None)
        if not isinstance(sl, slice):
            raise TypeError("a Sequence is sliced by frame range: seq[a:b]")
        idx = range(len(self))[sl]
        if len(idx) == 0:
            raise SequenceError(f"slice {sl} selects no frames of {len(self)}")
        pick = lambda lst: None if lst is None else [lst[i] for i in idx]
        points = [self.points[i] for i in idx]
        return Sequence(
            points=points,
            times=self.times[list(idx)],
            colors=pick(self.colors),
            pixels=pick(self.pixels),
            intrinsics=self.intrinsics,
            image_size=self.image_size,
            poses=None if self.poses is None else self.poses[list(idx)],
            source=self.source,
            point_data={k: pick(v) for k, v in self.point_data.items()},
            meta={**self.meta, "frame_offset": int(self.meta.get("frame_offset", 0)) + idx[0]},
        )

    @property
    def recording_frames(self) -> list:
        """Sequence frame i -> the index of the recording frame it came from (T ints, increasing).

        The one mapping every consumer of a recording's images or ground truth uses: the front end
        skips empty frames and keeps the indices of the others in ``meta["frame_indices"]``, and
        slicing adds ``meta["frame_offset"]`` (an offset into those indices). Without
        ``frame_indices`` (a Sequence not made from a recording) frame i is recording frame
        ``frame_offset + i``."""
        T = len(self)
        off = int(self.meta.get("frame_offset", 0))
        if off < 0:
            raise SequenceError(f"meta frame_offset is {off}, it must be >= 0")
        fi = self.meta.get("frame_indices")
        if fi is None:
            return list(range(off, off + T))
        fi = [int(v) for v in fi]
        if len(fi) >= off + T:
            out = fi[off : off + T]
        else:
            raise SequenceError(
                f"meta frame_indices has {len(fi)} entries, the {T} frames at offset {off} need {off + T}"
            )
        if min(out) < 0 or any(b <= a for a, b in zip(out, out[1:])):
            raise SequenceError(f"meta frame_indices {out} are not increasing recording frame indices")
        return out

    def to_common(self, i: int) -> np.ndarray:
        """Frame i's points in the common frame, float64 metres (N_i, 3)."""
        p = self.points[i].astype(np.float64)
        return p if self.poses is None else rigid_transform(self.poses[i], p)

    # ---- files -----------------------------------------------------------------------
    def save(self, path: str) -> None:
        """Write an .npz atomically (temp file + rename)."""
        arrays: dict[str, Any] = {"times": self.times}
        for i, p in enumerate(self.points):
            arrays[f"points_{i:06d}"] = p
            if self.colors is not None:
                arrays[f"colors_{i:06d}"] = self.colors[i]
            if self.pixels is not None:
                arrays[f"pixels_{i:06d}"] = self.pixels[i]
            for k, v in self.point_data.items():
                arrays[f"pd__{k}__{i:06d}"] = v[i]
        if self.intrinsics is not None:
            arrays["intrinsics"] = self.intrinsics
        if self.poses is not None:
            arrays["poses"] = self.poses
        header = {
            "num_frames": len(self),
            "image_size": self.image_size,
            "source": self.source,
            "meta": self.meta,
            "point_data": sorted(self.point_data),
            "has_colors": self.colors is not None,
            "has_pixels": self.pixels is not None,
        }
        arrays["header"] = np.array(json.dumps(header))
        atomic_savez(path, arrays)

    @classmethod
    def load(cls, path: str) -> "Sequence":
        """Read a ``save``d .npz. Every member is read and checked here, so that a corrupt or
        foreign file (a CRC error, a missing member, a bad header) is one SequenceError naming it."""
        try:
            with np.load(path, allow_pickle=False) as z:
                header = json.loads(str(z["header"]))
                T = header["num_frames"]
                if isinstance(T, bool) or not isinstance(T, int) or T < 1:
                    raise ValueError(f"header num_frames is {T!r}")
                get = lambda pre: [z[f"{pre}_{i:06d}"] for i in range(T)]
                meta = header["meta"]
                if not isinstance(meta, dict):
                    raise ValueError("header meta is not a dict")
                seq = cls(
                    points=get("points"),
                    times=z["times"],
                    colors=get("colors") if header["has_colors"] else None,
                    pixels=get("pixels") if header["has_pixels"] else None,
                    intrinsics=z["intrinsics"] if "intrinsics" in z.files else None,
                    image_size=header["image_size"],
                    poses=z["poses"] if "poses" in z.files else None,
                    source=header["source"],
                    meta=meta,
                    point_data={k: [z[f"pd__{k}__{i:06d}"] for i in range(T)] for k in header["point_data"]},
                )
            seq.recording_frames  # meta frame_offset / frame_indices consistent with the frames
        except FileNotFoundError:
            raise SequenceError(f"{path}: no such file") from None
        except KeyError as e:
            raise SequenceError(f"{path}: not a complete taichi-flow sequence file (no member {e})") from None
        except SequenceError as e:
            raise SequenceError(f"{path}: {e}") from None
        except Exception as e:  # noqa: BLE001 - any unreadable file gets one clear message
            raise SequenceError(f"{path}: not a taichi-flow sequence file ({e})") from None
        return seq

    def __repr__(self) -> str:
        n = self.num_points
        return (
            f"Sequence({len(self)} frames, {min(n)}-{max(n)} points/frame, "
            f"{self.times[-1] - self.times[0]:.3f} s, source={self.source!r})"
        )
