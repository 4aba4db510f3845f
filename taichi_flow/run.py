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
    def recording_info(self) -> dict | None:
        """{"path" (absolute), "digest", "has_gt"} of the recording the run was fitted to, from
        config.json (or sequence.npz's meta); None for a run folder written before they were kept,
        or one fitted to a sequence .npz that does not name its recording."""
        for doc in (self.config.get("recording"), self.sequence.meta.get("recording")):
            if isinstance(doc, dict) and isinstance(doc.get("path"), str) and isinstance(doc.get("digest"), str):
                return doc
        return None

    @property
    def recording_path(self) -> str | None:
        """The recording the sequence came from, when it still exists (its absolute path as kept
        in config.json; for an older run folder the source as typed, from the current folder).
        Not checked against its digest: ``find_recording`` checks."""
        info = self.recording_info
        src = info["path"] if info is not None else self.sequence.source
        return src if src and os.path.exists(src) else None

    def find_recording(self, given: str | None = None, *, option: str = "--recording",
                       required: bool = True) -> str | None:
        """The path of the recording the run was fitted to, checked: ``given`` (the command's
        ``option``) or the absolute path in config.json, whose files must have the digest they
        had at the fit (another recording, or one edited since, is refused: RunError naming
        ``option``). A missing recording is a RunError when ``required``, else None. A run folder
        without a kept path and digest (an older one): ``given`` or the source as typed, found
        from the current folder, unchecked (with a warning)."""
        info = self.recording_info
        if info is None:
            path = given or self.recording_path
            if path is None:
                if required:
                    raise RunError(f"{self.path}: the recording it was fitted to ({self.sequence.source or 'unknown'}) "
                                   f"is not found; pass {option} RECORDING to point at it")
                return None
            if given is None:
                _warn(f"{self.file('config.json')} does not keep its recording's absolute path and digest (a run "
                      f"folder from an older version): using {path} as found from here, unchecked")
            return path
        path = given or info["path"]
        if not os.path.exists(path):
            if given is not None:
                raise RunError(f"{option} {given}: no such file or folder")
            if required:
                raise RunError(f"{self.path}: the recording it was fitted to, {info['path']}, is missing; "
                               f"pass {option} RECORDING to point at it")
            return None
        if recording_digest(path) != info["digest"]:
            if given is not None:
                raise RunError(f"{option} {given}: not the recording {self.path} was fitted to (its files differ from "
                               f"those of {info['path']} at the fit: another recording, or edited since)")
            raise RunError(f"{path}: its files changed since {self.path} was fitted to it (replaced by another "
                           f"recording, or edited); pass {option} RECORDING to point at the one it was fitted to")
        return path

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


def _warn(msg: str) -> None:
    import sys
    print(f"taichi-flow: warning: {msg}", file=sys.stderr)


_SKIP_DIRS = ("config.json", "batch.json", "chunks.json")  # a run or batch folder inside a recording folder


def recording_digest(path: str) -> str:
    """SHA-256 (hex) of a recording as it is on disk: a file's bytes, or for a folder every file
    under it (relative path, size and bytes, in sorted order; hidden files and run or batch
    folders written inside it are left out), so that a copy of a recording has its digest and
    an edited or other one does not."""
    import hashlib
    h = hashlib.sha256()

    def add_file(p, rel):
        h.update(rel.encode("utf-8", "surrogateescape") + b"\0")
        h.update(str(os.path.getsize(p)).encode() + b"\0")
        with open(p, "rb") as f:
            while True:
                b = f.read(1 << 20)
                if not b:
                    break
                h.update(b)
    path = os.fspath(path)
    if not os.path.isdir(path):
        add_file(path, os.path.basename(path))
        return h.hexdigest()
    for root, dirs, files in os.walk(path):
        dirs[:] = sorted(d for d in dirs if not d.startswith(".")
                         and not any(os.path.isfile(os.path.join(root, d, n)) for n in _SKIP_DIRS))
        for name in sorted(files):
            if name.startswith("."):
                continue
            p = os.path.join(root, name)
            if os.path.isfile(p):
                add_file(p, os.path.relpath(p, path).replace(os.sep, "/"))
    return h.hexdigest()


def recording_identity(recording) -> dict:
    """What a run keeps of the recording it is fitted to: {"path": absolute, "digest"
    (``recording_digest``), "has_gt"}."""
    path = os.path.abspath(recording.path)
    return {"path": path, "digest": recording_digest(path), "has_gt": bool(getattr(recording, "has_gt", False))}


def load_field(folder: RunFolder):
    """field.npz -> (Field with the saved weights, Units, {num_frames, best_epoch, poses})."""
    from .engine.fields import make_field
    z = folder.read_field()
    try:
        units = Units(**z["units"])
        field = make_field(z["field_config"], state=z["state"])
        params = np.asarray(z["params"])
        if params.dtype.kind == "f" and not np.all(np.isfinite(params)):
            bad = int(np.count_nonzero(~np.isfinite(params)))
            raise RunError(f"{folder.file('field.npz')}: {bad} of {params.size} field parameters are NaN or "
                           "infinite; the field predicts nothing (refit the run)")
        field.load_params(params)
    except RunError:
        raise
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
