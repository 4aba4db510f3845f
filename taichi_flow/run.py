"""Run folders: the fitted field's file (field.npz) and ``load_run``.

field.npz keys: ``params`` (P,) the best epoch's weights; ``field_config`` (JSON: kind and
architecture); ``units`` (JSON: scale in model units per metre, offset in metres);
``num_frames``; ``time_feature`` (the mapping idx -> t); ``best_epoch``; ``best_cost``;
``use_poses`` and, when true, ``poses`` (T, 4, 4) frame -> common frame.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass

import numpy as np

from capture.files import atomic_savez
from capture.sequence import Sequence

from .engine import runtime
from .units import Units


class RunError(ValueError):
    """A run folder is missing or its files are unreadable."""


def write_field_file(path: str, result) -> None:
    seq = result.sequence
    arrays = {**{f"state__{k}": v for k, v in result.field.state().items() if k != "params"},
              "params": result.field.params.to_numpy(),
              "field_config": np.array(json.dumps(result.field.config())),
              "units": np.array(json.dumps(result.units.as_dict())),
              "num_frames": np.array(len(seq)),
              "time_feature": np.array("idx / (num_frames - 1) - 0.5"),
              "best_epoch": np.array(result.best_epoch), "best_cost": np.array(result.best_cost),
              "steps": np.array(result.steps),
              "use_poses": np.array(bool(result.config.use_poses))}
    if result.config.use_poses:
        arrays["poses"] = seq.poses
    atomic_savez(path, arrays)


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

    def file(self, name: str) -> str:
        return os.path.join(self.path, name)

    @property
    def recording_path(self) -> str | None:
        """The recording the sequence came from, when it is a folder that still exists."""
        src = self.sequence.source
        return src if src and os.path.exists(src) else None


def load_field(path: str):
    from .engine.fields import make_field
    try:
        z = np.load(path, allow_pickle=False)
        cfg = json.loads(str(z["field_config"]))
        units = Units(**json.loads(str(z["units"])))
        params = z["params"]
        state = {k[len("state__"):]: z[k] for k in z.files if k.startswith("state__")}
        meta = {"num_frames": int(z["num_frames"]), "best_epoch": int(z["best_epoch"]),
                "poses": z["poses"] if bool(z["use_poses"]) else None}
    except FileNotFoundError:
        raise RunError(f"{path}: no such file (is this a run folder written by `taichi-flow fit`?)") from None
    except Exception as e:  # noqa: BLE001
        raise RunError(f"{path}: not a taichi-flow field file ({e})") from None
    field = make_field(cfg, state=state)
    field.load_params(params)
    return field, units, meta


def load_run(path: str, arch: str = "auto") -> Run:
    """Open a run folder; initialises the Taichi runtime if nobody has."""
    if not os.path.isdir(path):
        raise RunError(f"{path}: no such run folder")
    for name in ("config.json", "field.npz", "sequence.npz"):
        if not os.path.exists(os.path.join(path, name)):
            raise RunError(f"{path}: {name} is missing (is this a run folder written by `taichi-flow fit`?)")
    try:
        config = json.load(open(os.path.join(path, "config.json")))
    except Exception as e:  # noqa: BLE001
        raise RunError(f"{os.path.join(path, 'config.json')}: unreadable ({e})") from None
    runtime.ensure(arch, int(config.get("fp", 32)))
    field, units, meta = load_field(os.path.join(path, "field.npz"))
    seq = Sequence.load(os.path.join(path, "sequence.npz"))
    hp = os.path.join(path, "history.json")
    history = json.load(open(hp)) if os.path.exists(hp) else None
    return Run(path=path, config=config, field=field, units=units, sequence=seq, num_frames=meta["num_frames"],
               poses=meta["poses"], history=history, best_epoch=meta["best_epoch"])
