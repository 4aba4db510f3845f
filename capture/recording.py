"""``Recording`` (a lazy, indexable sequence of frames) and ``Frame``.

A Recording reads a frame from disk when it is asked for one and keeps nothing, so a long
640x480 recording never needs its video in memory. The layouts themselves (which files, which
scale) live in ``capture.readers`` (one module each); this module holds what they share: the frame type, time
and pose bookkeeping, and ``to_sequence``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

import numpy as np

from capture.errors import CaptureError, LayoutError
from capture.intrinsics import Intrinsics

DEFAULT_RGBD_FPS = 30.0  # a depth camera's usual rate
DEFAULT_POINTS_FPS = 10.0  # a spinning LiDAR's usual rate
MIN_FPS, MAX_FPS = 1e-3, 1e5  # frames per second a recording may say it has (one frame in 17 min .. 100 kHz)


@dataclass
class Frame:
    """One frame of a recording.

    RGB-D frames have ``depth`` (H, W) float32 metres along z (0 = no return) and ``color``
    (H, W, 3) uint8 RGB or None. Point-cloud frames have ``points`` (N, 3) float32 metres and
    optionally ``colors`` (N, 3) uint8 RGB; their depth and color are None.
    """

    index: int
    time: float  # seconds since the recording's first frame
    depth: np.ndarray | None = None  # (H, W) float32 metres
    color: np.ndarray | None = None  # (H, W, 3) uint8 RGB
    points: np.ndarray | None = None  # (N, 3) float32 metres
    colors: np.ndarray | None = None  # (N, 3) uint8 RGB, point-cloud frames only
    source: str | None = None  # the file (or file#frame) the frame was read from

    def __repr__(self):
        what = (
            f"depth {self.depth.shape}"
            if self.depth is not None
            else f"{0 if self.points is None else len(self.points)} points"
        )
        return f"Frame({self.index}, t={self.time:.4f} s, {what}, source={self.source!r})"


class Recording:
    """A recording on disk: ``len(rec)``, ``rec[i] -> Frame``, iteration, ``to_sequence()``.

    Attributes: ``path`` (str), ``kind`` ("open3d", "tum", "realsense", "kinect", "points",
    "av2"), ``intrinsics`` (Intrinsics or None), ``fps`` (float), ``times`` ((T,) float64
    seconds from the first frame), ``start_time`` (absolute time of frame 0 in seconds where the
    recording has one, else 0), ``poses`` ((T, 4, 4) float64 camera-to-world or None),
    ``depth_scale`` (depth units per metre, RGB-D only), ``is_rgbd``.
    """

    kind = "?"
    is_rgbd = True

    def __init__(
        self,
        path,
        *,
        num_frames: int,
        times,
        fps: float,
        intrinsics: Intrinsics | None,
        depth_scale: float | None,
        poses=None,
        start_time: float = 0.0,
    ):
        self.path = os.fspath(path)
        self._n = int(num_frames)
        self.times = np.asarray(times, dtype=np.float64)
        self.fps = float(fps)
        self.intrinsics = intrinsics
        self.depth_scale = None if depth_scale is None else float(depth_scale)
        self.poses = poses
        self.start_time = float(start_time)
        assert self.times.shape == (self._n,)

    # ---- the sequence protocol ---------------------------------------------------------
    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i) -> Frame:
        if isinstance(i, slice):
            raise TypeError("index a Recording by frame number; use to_sequence(frames=slice) for a range")
        i = int(i)
        if i < 0:
            i += self._n
        if not 0 <= i < self._n:
            raise IndexError(f"{self.path}: frame {i} out of range (recording has {self._n} frames)")
        return self._read(i)

    def __iter__(self):
        for i in range(self._n):
            yield self._read(i)

    def _read(self, i: int) -> Frame:  # pragma: no cover - every layout overrides it
        raise NotImplementedError

    def frame_source(self, i: int) -> str:
        """The file frame i is read from (for messages)."""
        return f"{self.path}#{i}"

    # ---- extras ----------------------------------------------------------------------------
    @property
    def gt_dir(self) -> str | None:
        d = os.path.join(self.path, "gt")
        return d if os.path.isdir(d) else None

    @property
    def has_gt(self) -> bool:
        return self.gt_dir is not None

    @property
    def image_size(self) -> tuple | None:
        """(H, W) pixels, or None without intrinsics."""
        return None if self.intrinsics is None else self.intrinsics.image_size

    def to_sequence(self, **preprocessing):
        """Preprocess every frame into a ``capture.Sequence``; see ``capture.preprocess``."""
        from capture.preprocess import build_sequence

        return build_sequence(self, **preprocessing)

    def close(self) -> None:
        """Release file handles (readers of video containers hold one)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self):
        return (
            f"{type(self).__name__}({self.path!r}, kind={self.kind!r}, {len(self)} frames, "
            f"{self.fps:g} fps, intrinsics={self.intrinsics!r})"
        )


# ---- shared helpers for the layouts ------------------------------------------------------


def frame_times(folder: str, n: int, fps_override, default_fps: float):
    """(times (n,) seconds from frame 0, fps, start_time) of a folder layout.

    Precedence: the ``fps=`` override; ``timestamps.txt`` (one time in seconds per frame);
    ``meta.json`` {"fps": ...}; the default.
    """
    if fps_override is not None:
        fps = check_fps(fps_override, "fps override")
        return np.arange(n) / fps, fps, 0.0
    ts = os.path.join(folder, "timestamps.txt")
    if os.path.isfile(ts):
        t = read_timestamps(ts, n)
        fps = float(1.0 / np.median(np.diff(t))) if n > 1 else default_fps
        return t - t[0], fps, float(t[0])
    meta = read_meta(folder)
    if "fps" in meta:
        fps = check_fps(meta["fps"], os.path.join(folder, "meta.json"))
        return np.arange(n) / fps, fps, 0.0
    return np.arange(n) / default_fps, default_fps, 0.0


def check_fps(v, what) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise CaptureError(f"{what}: fps must be a number, got {v!r}") from None
    if not np.isfinite(f) or f <= 0:
        raise CaptureError(f"{what}: fps must be positive and finite, got {v!r}")
    if not MIN_FPS <= f <= MAX_FPS:  # 1e308 fps: frame times under 1e-300 s, which no later step can use
        raise CaptureError(f"{what}: fps {v!r} is outside {MIN_FPS:g}..{MAX_FPS:g} frames per second")
    return f


def read_meta(folder: str) -> dict:
    """``meta.json`` of a folder layout as a dict ({} when absent)."""
    p = os.path.join(folder, "meta.json")
    if not os.path.isfile(p):
        return {}
    try:
        with open(p) as f:
            d = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise LayoutError(f"{p}: not a readable JSON file ({e})") from None
    if not isinstance(d, dict):
        raise LayoutError(f'{p}: expected a JSON object such as {{"fps": 30}}')
    return d


def read_timestamps(path: str, n: int) -> np.ndarray:
    """``timestamps.txt``: n strictly increasing times in seconds, one per line."""
    try:
        with open(path) as f:
            vals = [ln.split()[0] for ln in f if ln.strip() and not ln.lstrip().startswith("#")]
        t = np.array([float(v) for v in vals], dtype=np.float64)
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise LayoutError(f"{path}: expected one time in seconds per line ({e})") from None
    if len(t) != n:
        raise LayoutError(f"{path}: has {len(t)} timestamps but the recording has {n} frames")
    if not np.all(np.isfinite(t)) or (n > 1 and not np.all(np.diff(t) > 0)):
        raise LayoutError(f"{path}: timestamps must be finite and strictly increasing")
    return t


def read_trajectory_log(path: str) -> np.ndarray:
    """Open3D ``.log`` trajectory -> (T, 4, 4) float64 camera-to-world poses.

    The format repeats: a line of three integers (``i i i+1``: frame ids), then 4 rows of the 4x4.
    """
    try:
        with open(path) as f:
            lines = [ln.split() for ln in f if ln.strip()]
    except (OSError, UnicodeDecodeError) as e:
        raise LayoutError(f"{path}: cannot read trajectory ({e})") from None
    if len(lines) == 0 or len(lines) % 5:
        raise LayoutError(
            f"{path}: not an Open3D .log trajectory (expected blocks of a 3-number "
            f"line then 4 rows of 4 numbers; got {len(lines)} lines)"
        )
    poses = []
    for b in range(0, len(lines), 5):
        head, rows = lines[b], lines[b + 1 : b + 5]
        try:
            [int(v) for v in head]
            M = np.array([[float(v) for v in r] for r in rows], dtype=np.float64)
        except ValueError:
            raise LayoutError(f"{path}: block at line {b + 1} is not numeric") from None
        if len(head) != 3 or M.shape != (4, 4):
            raise LayoutError(f"{path}: block at line {b + 1} is not 'i j k' then a 4x4 matrix")
        if not np.all(np.isfinite(M)) or not np.allclose(M[3], [0, 0, 0, 1]):
            raise LayoutError(f"{path}: pose at line {b + 2} is not a finite rigid transform")
        poses.append(M)
    return np.stack(poses)


def poses_for(folder: str, n: int) -> np.ndarray | None:
    """``trajectory.log`` of a folder, checked to have one pose per frame; None when absent."""
    p = os.path.join(folder, "trajectory.log")
    if not os.path.isfile(p):
        return None
    poses = read_trajectory_log(p)
    if len(poses) != n:
        raise LayoutError(f"{p}: has {len(poses)} poses but the recording has {n} frames")
    return poses
