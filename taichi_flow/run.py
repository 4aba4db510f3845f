"""``load_run``: a run folder (``RunFolder``) opened as the fitted field, its points and units."""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from capture.sequence import Sequence

from .engine import runtime
from .run_folder import RunFolder, RunFolderError
from .units import Units


class RunError(RunFolderError):
    """A run folder is missing or its files are unreadable."""


@dataclass
class Run:
    path: str
    config: dict  # config.json
    field: object  # Field with the fitted weights
    units: Units
    sequence: Sequence  # the fitted points (metres, frames as given)
    num_frames: int
    poses: np.ndarray | None  # (T, 4, 4) when the fit used a common frame, else None
    history: dict | None
    best_epoch: int

    @property
    def folder(self) -> RunFolder:
        return RunFolder(self.path)

    def file(self, name: str) -> str:
        return self.folder.file(name)

    @property
    def recording_path(self) -> str | None:
        """The recording the sequence came from, when it is a folder that still exists."""
        src = self.sequence.source
        return src if src and os.path.exists(src) else None

    def flow(self, frame: int, points=None, *, direction: int = +1) -> np.ndarray:
        """Scene flow of frame ``frame`` over one frame interval: (N, 3) float32 metres per frame,
        in frame ``frame``'s axes. points: (N, 3) metres in that frame's coordinates; by default
        the frame's fitted points (``run.sequence.points[frame]``, the rows of flow.npz).
        direction: +1 (to frame + 1) or -1 (to frame - 1, the field's backward output)."""
        from .query import flow_at
        if points is None:
            if not (isinstance(frame, (int, np.integer)) and 0 <= frame < self.num_frames):
                raise ValueError(f"frame {frame!r} is outside the run's frames 0..{self.num_frames - 1}")
            points = self.sequence.points[int(frame)]
        return flow_at(self.field, self.units, self.num_frames, frame, points, direction=direction,
                       poses=self.poses)

    def track(self, points, from_frame=0, *, substeps: int = 1) -> np.ndarray:
        """Carry points through every frame of the run: (T, Q, 3) float32 metres, frame i's row
        in frame i's coordinates (like tracks.npz's ``points``). points: (Q, 3) metres in the
        coordinates of their query frame ``from_frame`` (one index, or (Q,) indices); substeps:
        Euler sub-steps per frame (1, 2, 4 or 8). Visibility needs the depth images: see
        ``taichi-flow track``."""
        from .tracks import track
        return track(self.field, self.units, self.num_frames, points, from_frame, substeps=substeps,
                     poses=self.poses)


def load_field(folder: RunFolder):
    """field.npz -> (Field with the saved weights, Units, {num_frames, best_epoch, poses})."""
    from .engine.fields import make_field
    z = folder.read_field()
    try:
        units = Units(**z["units"])
        field = make_field(z["field_config"], state=z["state"])
        field.load_params(z["params"])
    except Exception as e:  # noqa: BLE001 - a field file that does not build is a bad file
        raise RunError(f"{folder.file('field.npz')}: not a taichi-flow field file ({e})") from None
    return field, units, {k: z[k] for k in ("num_frames", "best_epoch", "poses")}


def load_run(path: str, arch: str = "auto") -> Run:
    """Open a run folder; initialises the Taichi runtime if nobody has."""
    if not os.path.isdir(path):
        raise RunError(f"{path}: no such run folder")
    from .chunked import is_chunked, load_chunked_run
    if is_chunked(path):  # fit --chunk: one field over the chunks' fields
        return load_chunked_run(path, arch)
    folder = RunFolder(path)
    for name in ("config.json", "field.npz", "sequence.npz"):
        if not folder.exists(name):
            raise RunError(f"{path}: {name} is missing (is this a run folder written by `taichi-flow fit`?)")
    config = folder.read_config()
    runtime.ensure(arch, int(config.get("fp", 32)))
    field, units, meta = load_field(folder)
    seq = Sequence.load(folder.file("sequence.npz"))
    if len(seq) != meta["num_frames"]:
        raise RunError(f"{folder.file('sequence.npz')}: holds {len(seq)} frames, field.npz was fitted on "
                       f"{meta['num_frames']}")
    return Run(path=path, config=config, field=field, units=units, sequence=seq, num_frames=meta["num_frames"],
               poses=meta["poses"], history=folder.read_history(), best_epoch=meta["best_epoch"])
