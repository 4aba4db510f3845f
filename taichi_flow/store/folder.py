"""``RunFolder``: every file name of a run folder, for writing and for reading.

A run folder (docs/formats.md) holds::

    config.json      the resolved configuration, versions, arch, seed, sequence_digest
    sequence.npz     the fitted points (capture.Sequence.save)
    field.npz        the fitted field: params, field_config, units, num_frames, best epoch, poses
    checkpoint.npz   the fit's state for --resume (weights, Adam moments, loop state, history,
                     sequence_digest: SHA-256 of the fitted points and times, so that a resume on
                     other points is refused); kept while a fit can be resumed (a step or time
                     budget's end, a kill), removed when the fit ends complete (``COMPLETE``)
    chunks.json      a chunked fit (``taichi_flow.fitting.chunked``): the chunks, their frames and owners;
                     the chunks' own run folders are chunk_000/, chunk_001/, ...
    history.json     per-step and per-epoch costs, seconds per step, stop reason
    flow.npz         flow per frame (taichi-flow flow)
    tracks.npz       point tracks (taichi-flow track)
    metrics.json     scores against ground truth (taichi-flow eval)
    recording.rrd    the Rerun recording
    cost.png         the cost curve

Every write is atomic (``capture.files``). Pure NumPy: the engine hands over arrays.
"""

from __future__ import annotations

import json
import os
from contextlib import contextmanager

import numpy as np

from capture.files import atomic_savez, atomic_write_text
from taichi_flow.errors import UserError

FILES = (
    "config.json",
    "sequence.npz",
    "field.npz",
    "checkpoint.npz",
    "history.json",
    "flow.npz",
    "tracks.npz",
    "metrics.json",
    "recording.rrd",
    "cost.png",
    "chunks.json",
)
COMPLETE = ("early_stopping", "epochs", "converged")  # stop reasons of a fit that is done: no checkpoint kept
CHECKPOINT_MEMBERS = (
    "params",
    "best_params",
    "adam_m",
    "adam_v",
    "adam_t",
    "state",
    "history",
    "fit_config",
    "field_config",
)
BOOKKEEPING = ".taichi-flow"  # names starting so (the writer's lock, batch's marker) are no run data
TIME_FEATURE = "idx / (num_frames - 1) - 0.5"  # with units.frame_positions: p(idx) / p[-1] - 0.5 (units.py)


@contextmanager
def naming(path: str):
    """Re-raise an OSError that names no file (a failed write: ENOSPC, EFBIG, EIO) as one naming
    ``path``, so that the command's one-line error says which file could not be written."""
    try:
        yield
    except OSError as e:
        if e.filename is None and e.filename2 is None:
            raise OSError(e.errno, e.strerror or str(e), os.fspath(path)) from None
        raise


class RunFolderError(UserError, ValueError):
    """A run folder cannot be written or read (the message names the path)."""


class RunFolder:
    def __init__(self, path: str):
        self.path = os.fspath(path)

    def __repr__(self) -> str:
        return f"RunFolder({self.path!r})"

    def file(self, name: str) -> str:
        """The path of one of the run folder's files (a name of ``FILES``)."""
        if name not in FILES:
            raise ValueError(f"{name!r} is not a run-folder file; the files are {', '.join(FILES)}")
        return os.path.join(self.path, name)

    def exists(self, name: str) -> bool:
        return os.path.exists(self.file(name))

    # ---- writing ---------------------------------------------------------------------------
    def prepare(self, resume: bool = False) -> None:
        """Make the folder for a new fit (it must not exist or be empty), or check it for ``resume``."""
        p = self.path
        if os.path.exists(p) and not os.path.isdir(p):
            raise RunFolderError(f"{p}: exists and is not a folder")
        if os.path.isdir(p) and not resume and [n for n in os.listdir(p) if not n.startswith(BOOKKEEPING)]:
            raise RunFolderError(f"{p}: the run folder exists and is not empty; choose another --out or pass --resume")
        os.makedirs(p, exist_ok=True)

    def write_config(self, doc: dict) -> None:
        with naming(self.file("config.json")):
            atomic_write_text(self.file("config.json"), json.dumps({**doc, "time_feature": TIME_FEATURE}, indent=1))

    def write_sequence(self, sequence) -> None:
        with naming(self.file("sequence.npz")):
            sequence.save(self.file("sequence.npz"))

    def write_field(
        self,
        *,
        params: np.ndarray,
        state: dict,
        field_config: dict,
        units: dict,
        num_frames: int,
        best_epoch: int,
        best_cost: float,
        steps: int,
        poses: np.ndarray | None,
    ) -> None:
        """field.npz. params (P,) the result's weights; state: the field's layout arrays
        (``Field.state()`` less params); units {scale, offset}; poses (T, 4, 4) when the fit
        used a common frame, else None."""
        arrays = {
            **{f"state__{k}": v for k, v in state.items() if k != "params"},
            "params": np.asarray(params),
            "field_config": np.array(json.dumps(field_config)),
            "units": np.array(json.dumps(units)),
            "num_frames": np.array(int(num_frames)),
            "time_feature": np.array(TIME_FEATURE),
            "best_epoch": np.array(int(best_epoch)),
            "best_cost": np.array(float(best_cost)),
            "steps": np.array(int(steps)),
            "use_poses": np.array(poses is not None),
        }
        if poses is not None:
            arrays["poses"] = np.asarray(poses, np.float64)
        with naming(self.file("field.npz")):
            atomic_savez(self.file("field.npz"), arrays)

    def write_history(self, history: dict) -> None:
        with naming(self.file("history.json")):
            atomic_write_text(self.file("history.json"), json.dumps(history, indent=1))

    def write_checkpoint(
        self, arrays: dict, *, state: dict, history: dict, fit_config: dict, field_config: dict
    ) -> None:
        """checkpoint.npz: the weights and optimiser arrays plus JSON members for the loop state."""
        with naming(self.file("checkpoint.npz")):
            atomic_savez(
                self.file("checkpoint.npz"),
                {
                    **arrays,
                    "state": np.array(json.dumps(state)),
                    "history": np.array(json.dumps(history)),
                    "fit_config": np.array(json.dumps(fit_config)),
                    "field_config": np.array(json.dumps(field_config)),
                },
            )

    def remove_checkpoint(self) -> None:
        """Delete checkpoint.npz (after a complete fit: it is 4x the field's size and resumes nothing)."""
        try:
            os.remove(self.file("checkpoint.npz"))
        except FileNotFoundError:
            pass

    # ---- reading ---------------------------------------------------------------------------
    def read_checkpoint(self) -> dict:
        """checkpoint.npz -> {arrays..., "state", "history", "fit_config", "field_config" as dicts}."""
        path = self.file("checkpoint.npz")
        try:
            with np.load(path, allow_pickle=False) as z:
                out = {k: z[k] for k in z.files}
            missing = [k for k in CHECKPOINT_MEMBERS if k not in out]
            if missing:
                raise ValueError(f"no member {', '.join(missing)}")
            for k in ("state", "history", "fit_config", "field_config"):
                out[k] = json.loads(str(out[k]))
                if not isinstance(out[k], dict):
                    raise ValueError(f"member {k} is not a JSON object")
            for k in ("step", "epoch", "pos"):
                v = out["state"].get(k)
                if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                    raise ValueError(f"state {k} is {v!r}")
        except FileNotFoundError:
            raise RunFolderError(f"{path}: no checkpoint") from None
        except Exception as e:  # noqa: BLE001 - a corrupt or foreign file gets one clear message
            raise RunFolderError(f"{path}: not a readable checkpoint ({e})") from None
        return out

    def read_config(self) -> dict:
        path = self.file("config.json")
        try:
            with open(path) as f:
                doc = json.load(f)
        except FileNotFoundError:
            raise RunFolderError(f"{path}: missing (is this a run folder written by `taichi-flow fit`?)") from None
        except Exception as e:  # noqa: BLE001
            raise RunFolderError(f"{path}: unreadable ({e})") from None
        if not isinstance(doc, dict):
            raise RunFolderError(f"{path}: not a run configuration (a JSON object), got {type(doc).__name__}")
        for k in ("fit", "field", "units", "recording"):  # objects that the commands read keys of
            if doc.get(k) is not None and not isinstance(doc[k], dict):
                raise RunFolderError(f"{path}: {k!r} is {doc[k]!r}, expected a JSON object")
        if doc.get("fp", 32) not in (32, 64):
            raise RunFolderError(f"{path}: 'fp' is {doc['fp']!r}, expected 32 or 64")
        return doc

    def read_history(self) -> dict | None:
        path = self.file("history.json")
        if not os.path.exists(path):
            return None
        try:
            with open(path) as f:
                return json.load(f)
        except Exception as e:  # noqa: BLE001
            raise RunFolderError(f"{path}: unreadable ({e})") from None

    def read_field(self) -> dict:
        """field.npz -> {params, state, field_config, units, num_frames, best_epoch, poses or None}."""
        path = self.file("field.npz")
        try:
            with np.load(path, allow_pickle=False) as z:
                return {
                    "params": z["params"],
                    "field_config": json.loads(str(z["field_config"])),
                    "units": json.loads(str(z["units"])),
                    "state": {k[len("state__") :]: z[k] for k in z.files if k.startswith("state__")},
                    "num_frames": int(z["num_frames"]),
                    "best_epoch": int(z["best_epoch"]),
                    "poses": z["poses"] if bool(z["use_poses"]) else None,
                }
        except FileNotFoundError:
            raise RunFolderError(f"{path}: no such file (is this a run folder written by `taichi-flow fit`?)") from None
        except Exception as e:  # noqa: BLE001
            raise RunFolderError(f"{path}: not a taichi-flow field file ({e})") from None

    def read_npz(self, name: str) -> dict | None:
        """flow.npz / tracks.npz as a dict, or None when the file is absent."""
        path = self.file(name)
        if not os.path.exists(path):
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        except Exception as e:  # noqa: BLE001
            raise RunFolderError(f"{path}: not a readable .npz ({e})") from None
