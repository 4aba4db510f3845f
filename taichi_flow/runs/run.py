"""``load_run``: a run folder (``RunFolder``) opened as the fitted field, its points and units; a
chunked run folder (``fit --chunk``) read back as ONE field (``ChunkedField``: for a global time,
the chunk that owns it evaluated at its local time; the plan and the ownership rule are
``taichi_flow.fitting.chunked``'s)."""

from __future__ import annotations

import json
import math
import os
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np

from capture.sequence import Sequence

from taichi_flow.engine import runtime
from taichi_flow.store.folder import RunFolder, RunFolderError
from taichi_flow.fitting.chunked import CHUNKS_FILE, frame_owners, plan_chunks
from taichi_flow.units import Units, check_positions, frame_of_time, positions_of, time_feature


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

    def find_recording(
        self, given: str | None = None, *, option: str = "--recording", required: bool = True
    ) -> str | None:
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
                    raise RunError(
                        f"{self.path}: the recording it was fitted to ({self.sequence.source or 'unknown'}) "
                        f"is not found; pass {option} RECORDING to point at it"
                    )
                return None
            if given is None:
                _warn(
                    f"{self.file('config.json')} does not keep its recording's absolute path and digest (a run "
                    f"folder from an older version): using {path} as found from here, unchecked"
                )
            return path
        path = given or info["path"]
        if not os.path.exists(path):
            if given is not None:
                raise RunError(f"{option} {given}: no such file or folder")
            if required:
                raise RunError(
                    f"{self.path}: the recording it was fitted to, {info['path']}, is missing; "
                    f"pass {option} RECORDING to point at it"
                )
            return None
        if recording_digest(path) != info["digest"]:
            if given is not None:
                raise RunError(
                    f"{option} {given}: not the recording {self.path} was fitted to (its files differ from "
                    f"those of {info['path']} at the fit: another recording, or edited since)"
                )
            raise RunError(
                f"{path}: its files changed since {self.path} was fitted to it (replaced by another "
                f"recording, or edited); pass {option} RECORDING to point at the one it was fitted to"
            )
        return path

    def flow(
        self, frame: int, points: np.ndarray | None = None, *, direction: int = +1, with_confidence: bool = False
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Scene flow of frame ``frame`` over one frame interval: (N, 3) float32 metres per frame,
        in frame ``frame``'s axes. points: (N, 3) metres in that frame's coordinates; by default
        the frame's fitted points (``run.sequence.points[frame]``, the rows of flow.npz).
        direction: +1 (to frame + 1) or -1 (to frame - 1, the field's backward output).
        with_confidence: return (flow, confidence (N,) float32 in [0, 1]), the confidence of
        taichi_flow/analysis/confidence.py (flow.npz's ``confidence_%06d`` for the fitted points
        and direction +1), with the free-space test where the run's recording is found."""
        from taichi_flow.analysis.query import flow_at

        if points is None:
            if not (isinstance(frame, (int, np.integer)) and 0 <= frame < self.num_frames):
                raise ValueError(f"frame {frame!r} is outside the run's frames 0..{self.num_frames - 1}")
            points = self.sequence.points[int(frame)]
        f = flow_at(self.field, self.units, self.num_frames, frame, points, direction=direction, poses=self.poses)
        if not with_confidence:
            return f
        return f, self._confidence(int(frame), points, f, direction)

    def _confidence(self, frame: int, points: np.ndarray, flow: np.ndarray, direction: int) -> np.ndarray:
        from taichi_flow.analysis import confidence as C

        j = frame + direction
        if not (0 <= j < self.num_frames):
            raise ValueError(f"frame {frame} has no frame {j} for a confidence (frames 0..{self.num_frames - 1})")
        seq, depth, K = self.sequence, None, self.sequence.intrinsics
        if K is not None and seq.pixels is not None:
            rec = self._recording()
            depth = None if rec is None else rec[seq.recording_frames[j]].depth
        pd = seq.point_data
        key = "guide_fw" if direction > 0 else "guide_bw"
        guide = None
        if points is seq.points[frame] and key in pd and key + "_w" in pd:
            guide = (pd[key][frame], pd[key + "_w"][frame])
        cfg = C.settings(self.config, self.units)
        sig = C.pair_signals(
            self.field,
            self.units,
            self.num_frames,
            frame,
            points,
            seq.points[j],
            radius=cfg["radius"],
            direction=direction,
            flow=flow,
            poses=self.poses,
            depth=depth,
            K=K,
            tol=2.0 * cfg["tau"],
            guide=guide,
        )
        return C.confidence(sig, cfg["tau"])

    def _recording(self) -> Any:
        """The run's recording opened (once; None where it is not found), for its depth images."""
        if not hasattr(self, "_rec"):
            import capture

            path = self.find_recording(required=False) if self.recording_info is not None else None
            self._rec = None if path is None else capture.open(path, **(self.sequence.meta.get("open_options") or {}))
        return self._rec

    def track(self, points: np.ndarray, from_frame: int | np.ndarray = 0, *, substeps: int = 1) -> np.ndarray:
        """Carry points through every frame of the run: (T, Q, 3) float32 metres, frame i's row
        in frame i's coordinates (like tracks.npz's ``points``). points: (Q, 3) metres in the
        coordinates of their query frame ``from_frame`` (one index, or (Q,) indices); substeps:
        Euler sub-steps per frame (1, 2, 4 or 8). Visibility needs the depth images: see
        ``taichi-flow track``."""
        from taichi_flow.analysis.tracks import track

        return track(self.field, self.units, self.num_frames, points, from_frame, substeps=substeps, poses=self.poses)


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

    def add_file(p: str, rel: str) -> None:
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
        dirs[:] = sorted(
            d
            for d in dirs
            if not d.startswith(".") and not any(os.path.isfile(os.path.join(root, d, n)) for n in _SKIP_DIRS)
        )
        for name in sorted(files):
            if name.startswith("."):
                continue
            p = os.path.join(root, name)
            if os.path.isfile(p):
                add_file(p, os.path.relpath(p, path).replace(os.sep, "/"))
    return h.hexdigest()


def recording_identity(recording: Any) -> dict:
    """What a run keeps of the recording it is fitted to: {"path": absolute, "digest"
    (``recording_digest``), "has_gt"}."""
    path = os.path.abspath(recording.path)
    return {"path": path, "digest": recording_digest(path), "has_gt": bool(getattr(recording, "has_gt", False))}


def load_field(folder: RunFolder) -> tuple[Any, Units, dict]:
    """field.npz -> (Field with the saved weights, Units, {num_frames, best_epoch, poses})."""
    from taichi_flow.engine.fields import make_field

    z = folder.read_field()
    try:
        units = Units(**z["units"])
        field = make_field(z["field_config"], state=z["state"])
        params = np.asarray(z["params"])
        if params.dtype.kind == "f" and not np.all(np.isfinite(params)):
            bad = int(np.count_nonzero(~np.isfinite(params)))
            raise RunError(
                f"{folder.file('field.npz')}: {bad} of {params.size} field parameters are NaN or "
                "infinite; the field predicts nothing (refit the run)"
            )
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
        raise RunError(
            f"{folder.file('sequence.npz')}: holds {len(seq)} frames, field.npz was fitted on {meta['num_frames']}"
        )
    return Run(
        path=path,
        config=config,
        field=field,
        units=units,
        sequence=seq,
        num_frames=meta["num_frames"],
        poses=meta["poses"],
        history=folder.read_history(),
        best_epoch=meta["best_epoch"],
    )


# ---- reading back: one field ---------------------------------------------------------------
class ChunkedField:
    """The chunks' fields as one field of the whole Sequence: ``evaluate(x, t, d)`` with the
    global time feature (module docstring). Loads chunk fields on demand, keeps ``keep``."""

    kind = "chunked"

    def __init__(self, path: str, doc: dict, keep: int = 2, frame_positions: tuple | None = None) -> None:
        self.path, self.doc, self.keep = path, doc, max(1, int(keep))
        self.T = int(doc["num_frames"])
        # the whole sequence's places on the recording's frame axis (units.py; None = evenly spaced)
        self.frame_positions = check_positions(frame_positions)
        self.plan = [(int(c["start"]), int(c["stop"])) for c in doc["chunks"]]
        self.owners = frame_owners(self.plan, int(doc["overlap"]))
        self._cache: OrderedDict = OrderedDict()
        self.loads = 0  # chunk fields loaded so far (a measure of the cache's work)

    def config(self) -> dict:
        return {"kind": self.kind, "num_frames": self.T, "chunk": self.doc["chunk"], "overlap": self.doc["overlap"]}

    def chunk_field(self, c: int) -> Any:
        f = self._cache.get(c)
        if f is None:
            f, _, _ = load_field(RunFolder(os.path.join(self.path, self.doc["chunks"][c]["dir"])))
            self.loads += 1
            self._cache[c] = f
            while len(self._cache) > self.keep:
                self._cache.popitem(last=False)
        self._cache.move_to_end(c)
        return f

    def locate(self, t: float, d: float) -> tuple[int, float]:
        """(chunk, local time feature) of global time feature ``t`` in direction ``d``."""
        s = frame_of_time(t, self.T, self.frame_positions)
        r = round(s)
        if abs(s - r) < 1e-6:
            s = float(r)
        k = int(math.floor(s)) if d > 0 else int(math.ceil(s))
        c = int(self.owners[min(max(k, 0), self.T - 1)])
        a, b = self.plan[c]
        P = self.frame_positions
        local = None if P is None else check_positions([p - P[a] for p in P[a:b]])  # the chunk's own (make_units)
        return c, time_feature(s - a, b - a, local)

    def evaluate(self, x: np.ndarray, t: float, d: float) -> np.ndarray:
        c, tl = self.locate(t, d)
        return self.chunk_field(c).evaluate(x, tl, d)


def is_chunked(path: str) -> bool:
    return os.path.isfile(os.path.join(path, CHUNKS_FILE))


def read_chunks(path: str) -> dict:
    p = os.path.join(path, CHUNKS_FILE)
    try:
        with open(p) as f:
            doc = json.load(f)
        T = int(doc["num_frames"])
        plan = plan_chunks(T, int(doc["chunk"]), int(doc["overlap"]))
        if [(c["start"], c["stop"]) for c in doc["chunks"]] != [tuple(x) for x in plan]:
            raise ValueError("its chunks are not those of its chunk and overlap")
    except (OSError, ValueError, KeyError, TypeError) as e:
        from taichi_flow.store.folder import RunFolderError

        raise RunFolderError(f"{p}: not a readable chunk plan ({e})") from None
    return doc


def load_chunked_run(path: str, arch: str = "auto") -> "Run":
    """``load_run`` of a chunked run folder: a ``Run`` whose field is a ``ChunkedField``."""
    folder = RunFolder(path)
    doc = read_chunks(path)
    if doc.get("complete") is False:  # written so from the start of a chunked fit until its end
        done = sum(1 for c in doc["chunks"] if c.get("done"))
        raise RunError(
            f"{folder.file(CHUNKS_FILE)}: the chunked fit did not finish ({done} of {len(doc['chunks'])} "
            "chunks done); continue it with `taichi-flow fit INPUT --out RUN --chunk N --resume`"
        )
    config = folder.read_config()
    runtime.ensure(arch, int(config.get("fp", 32)))
    seq = Sequence.load(folder.file("sequence.npz"))
    if len(seq) != doc["num_frames"]:
        raise RunError(
            f"{folder.file('sequence.npz')}: holds {len(seq)} frames, {CHUNKS_FILE} says {doc['num_frames']}"
        )
    positions = positions_of(seq.recording_frames)
    field = ChunkedField(path, doc, frame_positions=positions)
    z = RunFolder(os.path.join(path, doc["chunks"][0]["dir"])).read_field()  # every chunk has the same scale
    try:
        units = Units(**{**z["units"], "frame_positions": positions})  # the whole sequence's time axis
    except (TypeError, ValueError) as e:
        raise RunError(f"{path}: chunk 0's field.npz has bad units ({e})") from None
    poses = seq.poses if z["poses"] is not None else None
    return Run(
        path=path,
        config=config,
        field=field,
        units=units,
        sequence=seq,
        num_frames=len(seq),
        poses=poses,
        history=folder.read_history(),
        best_epoch=int(z["best_epoch"]),
    )
