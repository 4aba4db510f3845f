"""Fitting a field to a Sequence: the optimiser loop of docs/objective.md §3.1.

Adam (PyTorch's defaults), lr 8e-5 constant by default; one epoch is one pass over all windows
in a fresh permutation seeded by the epoch index (``np.random.default_rng(epoch)``, as the
authors). Two stopping rules (``stop``):

- ``plateau`` (default): every P steps (P = ``plateau_steps``, by default 100 for the grid field
  and 400 for the MLP, rounded up to whole epochs) the mean step cost of the last P steps is
  compared with that of the P before; a relative improvement under ``plateau_tol`` ends the
  stage. Counted in steps, not epochs, so a two-frame fit (one window) and a 30-frame one (26)
  get the same number of steps to show progress. The last weights are the result (the lowest
  cost is not the lowest error).
- ``epochs`` (the authors'): early stopping on the epoch-mean cost (``patience`` epochs,
  ``min_delta``); the weights of the best epoch (lowest epoch cost) are kept and used.

Coarse-to-fine (``radii``, metres, widest first; set by ``--preset auto`` from the motion
estimate, taichi_flow/fitting/motion.py): the fit starts with the objective's truncation radius at the
first entry and moves to the next each time the plateau test fires (with either rule; for a
coarse stage with a tolerance COARSE_TOL x looser, and after COARSE_STEPS x P steps at most), the
last stage running the objective's own ``tau``; the stages are in ``history["stages"]``. Checkpoints let ``resume``
continue a killed fit exactly where its last checkpoint was taken; a step or time budget ends a
fit early (and leaves a checkpoint to resume from). NaN or divergence stops with a clear
message and keeps the last good weights.

``fit`` resolves the configuration, builds the field and the guide, and hands them to a
``FitLoop``, whose steps go through the budget, the plateau test (the next stage or the stop) and
the end of an epoch (the kept weights, early stopping, checkpoints); its ``FitState`` is what a
checkpoint keeps.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass, field as dc_field, replace

import numpy as np

from capture.sequence import Sequence

from taichi_flow.fitting import presets
from taichi_flow.fitting import deskew as _deskew
from taichi_flow.fitting import progress as _prog
from taichi_flow.store.folder import BOOKKEEPING, COMPLETE, RunFolder, RunFolderError
from taichi_flow.units import Units, positions_of
from taichi_flow.engine import kernels, runtime
from taichi_flow.engine.fitter import Fitter
from taichi_flow.engine.objective import Objective, ObjectiveConfig
from taichi_flow.engine.fields import make_field
from taichi_flow.engine.optim import learning_rate
from taichi_flow.errors import UserError


class FitError(UserError, RuntimeError):
    """A fit could not start or was stopped by a bad state (NaN, divergence, bad checkpoint)."""


@dataclass
class FitConfig:
    preset: str = "auto"  # auto (from the input, as `taichi-flow fit`), tabletop (scale 35) or lidar (scale 1)
    scale: float | None = None  # model units per metre; None = the preset's
    center: bool = False  # subtract the sequence's centroid before scaling (authors: no)
    # auto (the preset's: the grid), grid or mlp (the authors' method)
    field: str = dc_field(default="auto", metadata={"choices": ("auto", "mlp", "grid")})
    depth: int = dc_field(default=8, metadata={"field": "mlp"})  # "field": the only field kind that uses it
    width: int = dc_field(default=128, metadata={"field": "mlp"})
    field_options: dict = dc_field(default_factory=dict)  # extra options of the field kind
    epochs: int | None = None  # None: EPOCHS, and under the plateau stop PLATEAU_BUDGET tests' steps at least
    max_steps: int | None = None
    max_seconds: float | None = None
    lr: float = 8e-5
    lr_schedule: str = "constant"
    lr_min: float = 0.0
    lr_warmup: int = 0
    schedule_steps: int | None = None  # horizon of a decaying schedule (default: the step budget)
    patience: int = 150
    min_delta: float = 0.001
    seed: int = 0
    arch: str = dc_field(default="auto", metadata={"choices": ("auto", "cpu", "cuda")})
    fp: int = 32
    max_points: int | None = None  # seeded cap on points per frame; None = the preset's, 0 = every point
    # how the cap samples: random per frame, or lattice (one voxel lattice for all frames)
    cap_sampling: str = dc_field(default="random", metadata={"choices": ("random", "lattice")})
    use_poses: bool = False  # fit in the common frame given by sequence.poses
    checkpoint_every: int = 30  # epochs (the authors save every 30)
    checkpoint_seconds: float = 120.0  # and at least this often in wall-clock time
    divergence_cost: float = 1e6  # a window cost above this stops the fit
    objective: ObjectiveConfig = dc_field(default_factory=ObjectiveConfig)
    progress: bool = True
    # plateau (the cost's relative improvement) or epochs (patience)
    stop: str = dc_field(default="plateau", metadata={"choices": ("plateau", "epochs")})
    plateau_steps: int | None = None  # steps per plateau test; None = PLATEAU_STEPS[field]
    plateau_tol: float = 0.002  # relative improvement of the mean cost per plateau_steps
    radii: list | None = None  # coarse-to-fine truncation radii in metres (last = objective.tau's)
    # the guide (presets.GUIDE_CHOICES, docs/objective.md §13): first guesses of the flow that the
    # field is regressed onto before the first step (engine/warm_start.py) and pulled towards in
    # every stage. "rigid": rigid cluster registrations (taichi_flow/fitting/guides/rigid.py); "appearance":
    # the colour optical flow lifted through the depth (capture/appearance.py: Sequence.point_data
    # of an RGB-D recording with colour), weighted by its confidence; "appearance+rigid": the
    # appearance guess where it is confident, the rigid one elsewhere ("rigid+appearance": the
    # rigid guess where there is one, the appearance one elsewhere); "nonrigid": an embedded
    # deformation graph fitted by non-rigid ICP (taichi_flow/fitting/guides/nonrigid.py), "appearance+nonrigid"
    # with the appearance guesses as its correspondences; "auto": the preset's under
    # preset auto (presets.guide_for: rigid+appearance on RGB-D with colour, rigid otherwise;
    # appearance+nonrigid, or nonrigid without colour, where the rigid guide would fragment the
    # scene), off under a named preset
    guide: str = "auto"
    # its weight (ObjectiveConfig.guide_weight) in the stages before the last, and in the last one
    # (the same by default: a guide dropped in the last stage lets a deforming surface's error rise;
    # under preset auto the chosen guide's presets.GUIDE_PULL where the two are left at 3 and the
    # motion is beyond the Chamfer's reach)
    guide_weight: float = 3.0
    guide_final_weight: float = 3.0
    auto: dict | None = None  # what --preset auto / --field auto measured and chose (resolve)

    def __post_init__(self):
        if isinstance(self.objective, dict):
            self.objective = ObjectiveConfig(**self.objective)
        if self.preset != "auto":
            presets.get(self.preset)  # a ValueError naming the presets
        for name in ("field", "stop", "cap_sampling"):  # the values their metadata lists
            choices, v = self.__dataclass_fields__[name].metadata["choices"], getattr(self, name)
            if v not in choices:
                one_of = ", ".join(map(repr, choices[:-1])) + f" or {choices[-1]!r}"
                raise ValueError(f"{name} (--{name.replace('_', '-')}) must be {one_of}, got {v!r}")
        if self.plateau_steps is not None:
            _int("plateau_steps", self.plateau_steps, 1)
        _number("plateau_tol", self.plateau_tol)
        if self.radii is not None:
            if not isinstance(self.radii, (list, tuple)) or not self.radii:
                raise ValueError(f"radii must be a list of truncation radii in metres, got {self.radii!r}")
            for r in self.radii:
                _number("radii", r, positive=True, label="radii entries")
            self.radii = [float(r) for r in self.radii]
        for name in ("epochs", "depth", "width", "patience", "checkpoint_every"):
            if name != "epochs" or self.epochs is not None:
                _int(name, getattr(self, name), 1)
        _int("seed", self.seed, 0)
        _int("lr_warmup", self.lr_warmup, 0)
        if self.max_steps is not None:
            _int("max_steps", self.max_steps, 0)
        if self.schedule_steps is not None:
            _int("schedule_steps", self.schedule_steps, 1)
        if self.max_points is not None:
            _int("max_points", self.max_points, 0, "(0 = every point)")
        _number("lr", self.lr, positive=True)
        _number("lr_min", self.lr_min)
        _number("min_delta", self.min_delta)
        _number("checkpoint_seconds", self.checkpoint_seconds, positive=True)
        if self.scale is not None:
            _number("scale", self.scale, positive=True)
        if self.max_seconds is not None:
            _number("max_seconds", self.max_seconds, positive=True)
        if not (isinstance(self.divergence_cost, (int, float)) and self.divergence_cost > 0):
            raise ValueError(f"divergence_cost must be a number > 0, got {self.divergence_cost!r}")
        if self.guide != "auto":
            presets.guide_parts(self.guide)  # a ValueError naming the choices
        _number("guide_weight", self.guide_weight)
        _number("guide_final_weight", self.guide_final_weight)
        if self.fp not in (32, 64):
            raise ValueError(f"fp must be 32 or 64, got {self.fp!r}")
        from taichi_flow.engine.optim import SCHEDULES

        if self.lr_schedule not in SCHEDULES:
            raise ValueError(
                f"lr_schedule (--lr-schedule) must be one of {', '.join(SCHEDULES)}, got {self.lr_schedule!r}"
            )
        o = self.objective
        _int("window", o.window, 2)
        _int("rollout", o.rollout, 1)
        _number("cycle_weight", o.cycle_weight)
        _number("tau", o.tau, positive=True)
        _number("speed_threshold", o.speed_threshold, positive=True)
        if self.field != "auto":
            _check_field_options(self.field, self.field_options)

    @property
    def resolved(self) -> bool:
        return self.preset != "auto" and self.field != "auto" and self.guide != "auto"

    @property
    def model_scale(self) -> float:
        return float(self.scale) if self.scale is not None else presets.get(self.preset).scale

    @property
    def points_cap(self) -> int | None:
        """The cap on fitted points per frame that applies: None = every point."""
        if self.max_points is None:
            return presets.get(self.preset).max_points
        return self.max_points or None

    def field_config(self) -> dict:
        if self.preset == "auto" or self.field == "auto":
            raise ValueError("preset/field 'auto' must be resolved against the data first (fit_loop.resolve)")
        if self.field == "mlp":
            return {"kind": "mlp", "depth": self.depth, "width": self.width, **self.field_options}
        opts = dict(self.field_options)
        cells = presets.get(self.preset).grid_cells
        if self.field == "grid" and cells is not None and self.scale is None:
            opts.setdefault("cells", list(cells))
        return {"kind": self.field, **opts}

    def as_dict(self) -> dict:
        d = asdict(self)
        d["objective"] = self.objective.as_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "FitConfig":
        known = {k: v for k, v in d.items() if k in cls.__dataclass_fields__}
        return cls(**known)


PLATEAU_STEPS = {"grid": 100, "mlp": 400}  # steps per plateau test, by field (the MLP moves slower)
# The epoch limit when none is given (FitConfig.epochs None): the authors' 1000 epochs, and under
# the plateau stop at least PLATEAU_BUDGET plateau tests' steps. 1000 epochs of a 2-5 frame
# recording (one window, an epoch is one step) is 10 tests of the grid, 2.5 of the MLP: a
# coarse-to-fine fit ended there before its last stage could plateau
EPOCHS, PLATEAU_BUDGET = 1000, 30


def epoch_limit(cfg: "FitConfig", P: int, nw: int) -> int:
    """The fit's epoch limit: ``cfg.epochs`` when given, else EPOCHS, raised under the plateau
    stop to the epochs of PLATEAU_BUDGET plateau tests of P steps (nw windows per epoch)."""
    if cfg.epochs is not None:
        return cfg.epochs
    return max(EPOCHS, -(-PLATEAU_BUDGET * P // nw)) if cfg.stop == "plateau" else EPOCHS


# A coarse (wide-radius) stage only has to bring fast movers within the next radius: it ends on a
# plateau COARSE_TOL x looser, or after COARSE_STEPS plateau windows (a wide radius's cost can
# keep falling slowly long after the error is lowest)
COARSE_TOL, COARSE_STEPS = 5.0, 3


def resolve(cfg: FitConfig, seq: Sequence) -> FitConfig:
    """``cfg`` with ``preset='auto'`` and ``field='auto'`` made concrete for ``seq``: the sensor
    kind from the input (presets.sensor_kind), the preset's field, its objective overrides, and
    (preset auto only) the coarse-to-fine radii and grid cells from the motion estimate
    (taichi_flow.fitting.motion). What was measured and chosen is kept in ``cfg.auto`` (config.json).
    A config with nothing on auto comes back unchanged."""
    if cfg.resolved:
        return cfg
    from taichi_flow.fitting import motion

    auto = {}
    kind = cfg.preset
    if kind == "auto":
        kind = presets.sensor_kind(seq)
        auto["preset"] = kind
    p = presets.get(kind)
    fld = cfg.field
    if fld == "auto":
        fld = auto["field"] = p.fit_field
    changes = dict(preset=kind, field=fld)
    if cfg.guide == "auto":
        changes["guide"] = presets.guide_for(p, seq, auto) if cfg.preset == "auto" else "off"
        if cfg.preset == "auto":
            auto["guide"] = changes["guide"]
    if cfg.preset == "auto":
        if p.objective:
            changes["objective"] = replace(cfg.objective, **p.objective)
            auto["objective"] = dict(p.objective)
        scale = cfg.scale if cfg.scale is not None else p.scale
        pts = [seq.to_common(i) if cfg.use_poses else seq.points[i] for i in range(len(seq))]
        est = motion.estimate(pts, seed=cfg.seed)
        tau = changes.get("objective", cfg.objective).tau
        base = cfg.field_options.get("cells")
        if base is None and fld == "grid":
            from taichi_flow.engine.fields.grid import DEFAULTS

            base = p.grid_cells if (p.grid_cells is not None and cfg.scale is None) else DEFAULTS["cells"]
        m = p.motion
        ch = motion.choose(
            est,
            scale=scale,
            tau=tau,
            factor=m.get("factor", 2.0),
            max_radius=m.get("max_radius", math.inf),
            min_wide=m.get("min_wide", 1.0),
            base_cells=base if fld == "grid" else None,
            coarse_cell=m.get("coarse_cell", False),
        )
        auto["motion_m_per_frame"] = est.as_dict()
        # the chosen guide's pull where the motion is beyond the Chamfer's own reach (the last radius)
        pull = presets.GUIDE_PULL.get(changes["guide"]) if cfg.guide == "auto" else None
        default = FitConfig.__dataclass_fields__["guide_weight"].default
        if (
            pull is not None
            and est.bound > presets.PULL_MOTION * ch.radii[-1]
            and cfg.guide_weight == default
            and cfg.guide_final_weight == default
        ):
            changes["guide_weight"] = changes["guide_final_weight"] = auto["guide_weight"] = pull
            window = presets.PULL_PLATEAU.get(changes["guide"])
            if window is not None and fld == "grid" and cfg.plateau_steps is None:
                changes["plateau_steps"] = auto["plateau_steps"] = window
        auto["plane_removed"] = bool((seq.meta.get("preprocessing") or {}).get("remove_plane", False))
        auto["radii_m"] = list(ch.radii)
        if cfg.radii is None:
            changes["radii"] = list(ch.radii)
        if fld == "grid" and ch.cells is not None and "cells" not in cfg.field_options:
            changes["field_options"] = {**cfg.field_options, "cells": list(ch.cells)}
            auto["cells"] = list(ch.cells)
    return replace(cfg, auto=auto or cfg.auto, **changes)


def describe(cfg: FitConfig) -> str:
    """One line of what a fit will use: preset, field, scale, truncation radii, cells, stopping."""
    r = cfg.radii or [math.sqrt(cfg.objective.tau) / cfg.model_scale]
    parts = [
        f"preset {cfg.preset}",
        f"field {cfg.field}",
        f"scale {cfg.model_scale:g}",
        "truncation " + " -> ".join(f"{x * 100:.1f} cm" if x < 1 else f"{x:.2f} m" for x in r),
    ]
    if cfg.field == "grid":
        parts.append(f"cells {cfg.field_config().get('cells', 'default')}")
    if cfg.auto and "motion_m_per_frame" in cfg.auto:
        b = cfg.auto["motion_m_per_frame"]["bound"]
        parts.insert(0, f"motion estimate {b * 100:.1f} cm/frame" if b < 1 else f"motion estimate {b:.2f} m/frame")
    if cfg.auto and cfg.auto.get("plane_removed"):
        parts.append("table plane removed")
    if cfg.guide not in ("off", "auto"):
        parts.append(f"{cfg.guide} guide")
    parts.append(f"stop {cfg.stop}")
    return ", ".join(parts)


def _flag(name: str) -> str:
    return f"{name} (--{name.replace('_', '-')})"


def _int(name, v, lo, note=""):
    """An integer option >= lo (bools and floats are not integers here)."""
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
        raise ValueError(f"{_flag(name)} must be an integer >= {lo}{' ' + note if note else ''}, got {v!r}")


def _number(name, v, positive=False, label=None):
    """A finite real option, >= 0 (or > 0 with ``positive``)."""
    label = label or _flag(name)
    ok = isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool) and math.isfinite(v)
    if not ok or (v <= 0 if positive else v < 0):
        raise ValueError(f"{label} must be a finite number {'> 0' if positive else '>= 0'}, got {v!r}")


MLP_OPTIONS = {"depth", "width", "inputs", "activation"}  # MLPField.from_config's options


def _check_field_options(kind: str, opts: dict) -> None:
    """Every ``--field-option`` known to the field kind and of the right type and range, before
    any Taichi work (the field's own checks would come after the fit has started)."""
    label = lambda k: f"field option {k} (--field-option {k}=...)"
    if kind == "mlp":
        unknown = sorted(set(opts) - MLP_OPTIONS)
        if unknown:
            raise ValueError(f"{label(unknown[0])}: unknown for --field mlp; known: {', '.join(sorted(MLP_OPTIONS))}")
        for k in ("depth", "width"):
            if k in opts and (isinstance(opts[k], bool) or not isinstance(opts[k], int) or opts[k] < 1):
                raise ValueError(f"{label(k)} must be an integer >= 1, got {opts[k]!r}")
        return
    from taichi_flow.engine.fields.grid import DEFAULTS

    unknown = sorted(set(opts) - set(DEFAULTS))
    if unknown:
        raise ValueError(f"{label(unknown[0])}: unknown for --field grid; known: {', '.join(sorted(DEFAULTS))}")
    for k, v in opts.items():
        if k == "cells":
            if not isinstance(v, (list, tuple)) or not v:
                raise ValueError(f"{label(k)} must be a list of cell sizes in model units, e.g. [2.8,1.4], got {v!r}")
            for h in v:
                _number(k, h, positive=True, label=label(k) + " entries")
        elif k in ("reach", "margin"):
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"{label(k)} must be an integer >= 0, got {v!r}")
        else:
            _number(k, v, positive=k == "gain", label=label(k))


@dataclass
class FitResult:
    field: object  # the fitted Field holding the best epoch's weights
    units: Units
    sequence: Sequence  # the points that were fitted (after the point cap)
    config: FitConfig
    history: dict
    best_epoch: int
    best_cost: float
    steps: int
    seconds: float
    stop_reason: str
    arch: str
    out: str | None = None

    def save(self, out) -> str:
        """Write this result as a run folder at ``out`` (config.json, sequence.npz, field.npz,
        history.json: what ``fit(..., out=out)`` writes), for ``taichi_flow.load_run`` and the
        commands (``taichi-flow flow/track/eval/view OUT``). ``out`` must not exist or be
        empty. Returns the folder's path."""
        folder = out if isinstance(out, RunFolder) else RunFolder(out)
        try:
            folder.prepare()
        except RunFolderError as e:
            raise FitError(str(e)) from None
        seq, field = self.sequence, self.field
        rt = {"arch": self.arch, "fp": self.config.fp}
        folder.write_config(
            {**_config_doc(self.config, rt, seq, self.units, field), "sequence_digest": sequence_digest(seq)}
        )
        folder.write_sequence(seq)
        folder.write_field(
            params=field.params.to_numpy(),
            state=field.state(),
            field_config=field.config(),
            units=self.units.as_dict(),
            num_frames=len(seq),
            best_epoch=self.best_epoch,
            best_cost=self.best_cost,
            steps=self.steps,
            poses=seq.poses if self.config.use_poses else None,
        )
        folder.write_history(self.history)
        if self.out is None:
            self.out = folder.path
        return folder.path


def cap_points(seq: Sequence, max_points: int | None, seed: int, lattice: bool = False) -> Sequence:
    """A seeded random cap on points per frame (deterministic for a seed); with ``lattice``, a
    voxel down-sampling on one lattice for all frames (in the poses' common frame when the
    sequence has poses), so static surfaces keep the same samples (``taichi_flow.fitting.sampling``)."""
    if max_points is None or all(n <= max_points for n in seq.num_points):
        return seq
    if lattice:
        from taichi_flow.fitting.sampling import lattice_cap_indices

        pts = [seq.to_common(i) if seq.poses is not None else seq.points[i] for i in range(len(seq))]
        picks = lattice_cap_indices(pts, max_points, seed)[0]
    else:  # the front end's own seeded subset, keyed by (seed, sequence frame)
        from capture.preprocess import cap_indices

        picks = [cap_indices(n, max_points, seed, i) for i, n in enumerate(seq.num_points)]
    sel = lambda lst: None if lst is None else [a[k] for a, k in zip(lst, picks)]
    return Sequence(
        points=sel(seq.points),
        times=seq.times,
        colors=sel(seq.colors),
        pixels=sel(seq.pixels),
        intrinsics=seq.intrinsics,
        image_size=seq.image_size,
        poses=seq.poses,
        source=seq.source,
        point_data={k: sel(v) for k, v in seq.point_data.items()},
        meta={
            **seq.meta,
            "max_points": max_points,
            "cap_seed": seed,
            **({"cap_sampling": "lattice"} if lattice else {}),
        },
    )


def model_frames(seq: Sequence, units: Units, use_poses: bool) -> list:
    """Each frame's points in model units (float64 NumPy (N_i, 3))."""
    return [units.to_model(seq.to_common(i) if use_poses else seq.points[i]) for i in range(len(seq))]


def make_units(seq: Sequence, cfg: FitConfig) -> Units:
    offset = np.zeros(3)
    if cfg.center:
        allp = np.concatenate([seq.to_common(i) if cfg.use_poses else seq.points[i] for i in range(len(seq))])
        offset = allp.mean(0)
    # frames skipped as empty are a real time gap for the field (units.py, docs/objective.md §1)
    return Units(scale=cfg.model_scale, offset=offset, frame_positions=positions_of(seq.recording_frames))


def _init_runtime(cfg: FitConfig) -> dict:
    if runtime.is_initialized() and cfg.arch == "auto" and runtime.info()["fp"] == cfg.fp:
        return runtime.info()
    return runtime.init(cfg.arch, cfg.fp)


class _Progress:
    """The fit's bar, shown from the first step after the compiling one: its total is the step
    budget, or under the plateau stop the expected steps (progress.PlateauEstimate), estimated
    again every ESTIMATE_EVERY steps; with a time budget (``max_seconds``, of which
    ``seconds_before`` went before a resume), no more steps than fit in it at the measured
    rate. ``estimates`` keeps each estimate for history.json: [step, seconds so far, expected
    total steps, expected total seconds]."""

    ESTIMATE_EVERY = 10

    def __init__(
        self,
        enabled,
        total,
        estimate=None,
        desc=None,
        overall=None,
        position=None,
        max_seconds=None,
        seconds_before=0.0,
    ):
        self.enabled, self.total, self.estimate, self.desc = enabled, int(total), estimate, desc
        self.overall, self.position = overall, position
        self.max_seconds, self.seconds_before = max_seconds, float(seconds_before)
        self.bar, self.estimates, self.expected = None, [], int(total)

    def start(self, step):
        if self.enabled and self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(
                total=self.expected,
                initial=step,
                unit="step",
                dynamic_ncols=True,
                desc=self.desc,
                leave=self.position is None,
                position=self.position,
            )

    def reestimate(self, step_cost, stage, stage_start, seconds, first_seconds, steps_here):
        """A new expected total; ``seconds``: the loop's seconds so far, ``first_seconds``: of
        them the first (compiling) step's, ``steps_here``: the steps this process made."""
        step = len(step_cost)
        rate = (seconds - first_seconds) / max(steps_here - 1, 1)
        timed = self.max_seconds is not None and steps_here > 1
        if self.estimate is None and not timed:
            return self.expected
        self.expected = self.estimate.update(step_cost, stage, stage_start) if self.estimate else self.total
        if timed:  # the steps the time budget leaves at the rate so far
            left = self.max_seconds - self.seconds_before - seconds
            self.expected = max(min(self.expected, step + int(max(left, 0.0) / max(rate, 1e-9))), step)
        self.estimates.append(
            [step, round(seconds, 3), self.expected, round(seconds + (self.expected - step) * rate, 3)]
        )
        if self.bar is not None and self.bar.total != self.expected:
            self.bar.total = self.expected
            self.bar.refresh()
        if self.overall is not None:
            self.overall.expect(self.expected)
        return self.expected

    def update(self, n, **post):
        if self.overall is not None:
            self.overall.update(n)
        if self.bar is not None:
            self.bar.update(n)
            self.bar.set_postfix(post, refresh=False)

    def close(self):
        if self.bar is not None:
            if self.estimate is not None or self.max_seconds is not None:
                self.bar.total = self.bar.n  # a plateau or time stop ends the bar full
            self.bar.close()


def fit(
    sequence: Sequence,
    config: FitConfig | None = None,
    *,
    out=None,
    resume: bool = False,
    callback=None,
    init_params=None,
    phases=None,
    regress_warm: bool = False,
) -> FitResult:
    """Fit a field to ``sequence``. With ``out`` (a path or a ``RunFolder``), write the run
    folder there (config.json, sequence.npz, field.npz, history.json, checkpoint.npz; the
    checkpoint is removed when the fit ends complete, by early stopping or its epochs).
    ``callback(step, field, info)`` is called after every optimiser step (for evaluation curves);
    a true return value stops the fit. ``init_params(field) -> (P,) array or None``: a warm
    start, called once on the new field before the first step (``taichi_flow.fitting.chunked``); with
    ``regress_warm`` the warm-started field is also regressed onto the guide, as a cold one is
    (a chunk's frames past the previous chunk have no fitted motion to start from).
    ``phases``: a ``taichi_flow.fitting.progress.Phases`` that prints each phase as it starts and keeps
    its seconds (history.json's ``phases``); default: a new one, printing when ``progress``.

    The stages, in order: the configuration resolved against the data (``_resolve_for_fit``);
    the points capped, Taichi started and the field built (``_build_field``), a warm start
    loaded; the guide and the field regressed onto it (``_guide_and_warm_start``); then a
    ``FitLoop`` opens the run folder (resuming from its checkpoint), runs the steps and writes
    the result."""
    cfg = config or FitConfig()
    ph = phases if phases is not None else _prog.Phases(cfg.progress)
    try:
        return _fit(cfg, sequence, ph, out, resume, callback, init_params, regress_warm)
    finally:
        ph.quiet()  # however the fit ends (an error, Ctrl-C), the heartbeat stops naming its phase


def _fit(cfg, sequence, ph, out, resume, callback, init_params, regress_warm) -> FitResult:
    cfg = _resolve_for_fit(cfg, sequence, ph)
    ph.say(f"starting Taichi and building the {cfg.field} field")
    t_phase = time.perf_counter()
    seq = cap_points(sequence, cfg.points_cap, cfg.seed, lattice=cfg.cap_sampling == "lattice")
    if min(seq.num_points) == 0:
        raise FitError(f"frame {int(np.argmin(seq.num_points))} has no points")
    folder = None if out is None else (out if isinstance(out, RunFolder) else RunFolder(out))
    rt = _init_runtime(cfg)
    units = make_units(seq, cfg)
    frames_np = model_frames(seq, units, cfg.use_poses)
    field = _build_field(cfg, seq, units, frames_np)
    warm = init_params(field) if init_params is not None else None
    if warm is not None:
        field.load_params(np.asarray(warm))  # a warm start (chunked fits), before Fitter copies it
    radii = cfg.radii or [math.sqrt(cfg.objective.tau) / units.scale]
    ph.add("prepare", time.perf_counter() - t_phase)
    guide, guide_info = None, None
    if cfg.guide not in ("off", "auto"):
        resuming = resume and folder is not None and folder.exists("checkpoint.npz")
        guide, guide_info, frames_np, seq = _guide_and_warm_start(
            cfg, seq, units, field, frames_np, ph, regress=(warm is None or regress_warm) and not resuming
        )
        if len(radii) == 1:  # a guided stage at the final radius first
            radii = radii * 2
    frames_ti = [kernels.from_numpy(p) for p in frames_np]
    loop = FitLoop(cfg, seq, units, field, frames_ti, radii, guide, guide_info, rt=rt, folder=folder, ph=ph)
    loop.open_folder(resume)
    loop.plan()
    return loop.finish(loop.run(callback))


def _resolve_for_fit(cfg: FitConfig, sequence: Sequence, ph) -> FitConfig:
    """``cfg`` resolved against ``sequence`` (``resolve``: preset, field, guide, radii), after the
    checks that need no Taichi: two frames at least, poses when asked for, the appearance
    guide's guesses when it is chosen. The motion estimate's seconds go to ``ph``."""
    if len(sequence) < 2:
        raise FitError(f"a fit needs at least 2 frames, the sequence has {len(sequence)}")
    if cfg.use_poses and sequence.poses is None:
        raise FitError("use_poses was asked for but the sequence has no poses")
    t_phase, measured = time.perf_counter(), not cfg.resolved
    if measured:
        ph.say("motion estimate: how far the points move between frames")
    try:
        cfg = resolve(cfg, sequence)
    except ValueError as e:
        raise FitError(f"{sequence.source or 'the sequence'}: {e}") from None
    if "appearance" in presets.guide_parts(cfg.guide) and not presets.has_appearance(sequence):
        appearance_guide(sequence, None, False)  # its FitError, before any Taichi work
    if measured:
        ph.add("motion_estimate", time.perf_counter() - t_phase)
    return cfg


def _build_field(cfg: FitConfig, seq: Sequence, units: Units, frames_np: list):
    """The field of the resolved configuration over the fitted frames (model units), after a
    check that the points are at a plausible range (metres); a layout the data cannot fill is
    a FitError naming the data."""
    src = seq.source or "the sequence"
    lo = np.min([p.min(0) for p in seq.points], 0).astype(np.float64)
    hi = np.max([p.max(0) for p in seq.points], 0).astype(np.float64)
    span = float((hi - lo).max())
    if max(np.abs(lo).max(), np.abs(hi).max()) > 1e6:
        raise FitError(
            f"{src}: points reach {max(np.abs(lo).max(), np.abs(hi).max()):.3g} m from the origin; "
            "check the recording's depth scale (metres expected) and intrinsics"
        )
    try:
        fc = cfg.field_config()
        if fc["kind"] == "grid" and units.frame_positions is not None:
            fc["frame_positions"] = list(units.frame_positions)  # its frame slots invert the time axis
        return make_field(fc, seed=cfg.seed, frames=frames_np)
    except ValueError as e:  # a layout the data cannot fill: name the data, not only the field
        raise FitError(
            f"{src}: {e} (the points span {span:.3g} m; check the recording's depth scale and intrinsics, or --scale)"
        ) from None


def _guide_and_warm_start(cfg: FitConfig, seq: Sequence, units: Units, field, frames_np: list, ph, regress: bool):
    """(guide, guide_info, frames_np, seq): the guide of the fitted frames (``make_guide``) and
    what it found (history.json's ``guide``); with ``regress`` (a cold field, or a warm one asked
    to, and not resuming) the field is first regressed onto the guide's guesses on a seeded
    subsample of each frame (``engine.warm_start``), its figures under ``guide_info["warm_start"]``.
    Points with capture times (``deskew.applies``, common-frame sequences) are first de-skewed
    by the guide's motion (``deskew.guided_passes``, its figures under ``guide_info["deskew"]``):
    the frames and the Sequence returned hold the de-skewed points, else they are the ones given."""
    ph.say(f"{cfg.guide} guide: first guesses of the motion between frames")
    kw = dict(kinds=presets.guide_parts(cfg.guide), seq=seq, units=units, use_poses=cfg.use_poses)
    if cfg.use_poses or not _deskew.applies(seq):
        guide, guide_info = make_guide(frames_np, cfg.preset, units.scale, **kw)
    else:
        t0, infos = time.perf_counter(), []

        def one(frames):
            g, i = make_guide(frames, cfg.preset, units.scale, **kw)
            infos.append(i)
            return g

        frames_np, guide, shifts, dinfo = _deskew.guided_passes(frames_np, seq, one)
        guide_info = {**infos[-1], "seconds": time.perf_counter() - t0}
        guide_info["deskew"] = {**dinfo, "max_shift_m": dinfo["max_shift"] / units.scale}
        seq = _deskewed_sequence(seq, shifts, units)
    ph.add("guide", guide_info["seconds"])
    if regress:
        from capture.preprocess import cap_indices
        from taichi_flow.engine.warm_start import points_per_frame, regress_on_guide

        ph.say("warm start: the field regressed onto the guide's motion")
        t0 = time.perf_counter()
        n_warm = points_per_frame(len(frames_np))  # a seeded subsample of each frame (seed 0)
        warm_idx = [cap_indices(len(p), n_warm, 0, t) for t, p in enumerate(frames_np)]
        guide_info["warm_start"] = regress_on_guide(
            field, frames_np, guide, indices=warm_idx, lr=cfg.lr, frame_positions=units.frame_positions
        )
        guide_info["warm_start"]["seconds"] = time.perf_counter() - t0
        ph.add("warm_start", guide_info["warm_start"]["seconds"])
    return guide, guide_info, frames_np, seq


def _deskewed_sequence(seq: Sequence, shifts: list, units: Units) -> Sequence:
    """``seq`` with its points moved by ``shifts`` (model units, per frame; ``deskew``), the
    shifts in metres in ``point_data["deskew_shift"]`` and ``meta["deskewed"]`` set."""
    pts = [(np.asarray(p, np.float64) + units.flow_to_metres(s)).astype(np.float32) for p, s in zip(seq.points, shifts)]
    pd = {**seq.point_data, "deskew_shift": [units.flow_to_metres(s).astype(np.float32) for s in shifts]}
    return replace(seq, points=pts, point_data=pd, meta={**seq.meta, "deskewed": True})


@dataclass
class FitState:
    """Where the loop is: what checkpoint.npz keeps (its ``state`` member, these keys) and a
    resumed fit continues from.

    ``epoch``, ``pos``: the epoch and the position in its window permutation; ``step``: optimiser
    steps so far; ``epoch_sum``: the summed step costs of the epoch so far; ``best_cost`` and
    ``best_epoch``: the kept epoch (the lowest epoch cost under the epochs stop, the last under the
    plateau stop); ``es_best``, ``es_bad``: the early-stopping rule's best epoch cost and epochs
    without an improvement of ``min_delta``; ``elapsed``: seconds fitted (before a resume too);
    ``stage``, ``stage_start``: the coarse-to-fine stage and the step it began at."""

    epoch: int = 0
    pos: int = 0
    step: int = 0
    epoch_sum: float = 0.0
    best_cost: float = math.inf
    best_epoch: int = -1
    es_best: float = math.inf
    es_bad: int = 0
    elapsed: float = 0.0
    stage: int = 0
    stage_start: int = 0

    def as_dict(self) -> dict:
        return asdict(self)

    def update(self, saved: dict) -> None:
        """Take a checkpoint's saved state (keys this class does not know are left out)."""
        for k, v in saved.items():
            if k in self.__dataclass_fields__:
                setattr(self, k, v)


def plateau_window(cfg: FitConfig, nw: int) -> int:
    """Steps per plateau test: ``plateau_steps`` (default PLATEAU_STEPS of the field) rounded up
    to whole epochs of ``nw`` windows, so that every window counts equally in each mean."""
    P = cfg.plateau_steps or PLATEAU_STEPS[cfg.field]
    return -(-P // nw) * nw


class FitLoop:
    """The optimiser loop of one fit over a built field, its frames (Taichi) and guide.

    ``open_folder`` prepares the run folder and, resuming, loads its checkpoint into ``state``
    (a FitState) and the optimiser; ``plan`` sets the step budget and the progress bar; ``run``
    steps until a stopping rule fires; ``finish`` records the end, leaves a checkpoint (after
    a budget stop) and writes the field. Each step of ``run``:

    - the budget (``_over_budget``): ``max_steps``, ``max_seconds``;
    - one Adam step on the next window of the epoch's permutation, at the schedule's rate;
    - the callback, which may stop the fit;
    - the plateau test (``_plateau_test``): every P steps of a stage, on a plateau (looser and
      at most COARSE_STEPS x P steps for a coarse stage) a coarse stage moves on to the next
      truncation radius (``_next_stage``) and the last stage ends the fit (``converged``, under
      the plateau stop);
    - at the end of an epoch (``_end_epoch``): the epoch's cost, the kept epoch, the early
      stopping and epoch limit, and a checkpoint every ``checkpoint_every`` epochs or
      ``checkpoint_seconds``;
    - the progress bar and its estimate (``_report_progress``)."""

    TIMED = 5  # steps timed after the first (compiling) one for the rate printed

    def __init__(self, cfg, seq, units, field, frames_ti, radii, guide, guide_info, *, rt, folder, ph):
        self._t_prepare = time.perf_counter()
        self.cfg, self.seq, self.units, self.field, self.frames_ti = cfg, seq, units, field, frames_ti
        self.radii, self.guide, self.rt, self.folder, self.ph = radii, guide, rt, folder, ph
        self.last = len(radii) - 1  # the last stage: the objective's own truncation radius
        self.fitter = Fitter(
            field, frames_ti, self.stage_config(0), lr=cfg.lr, frame_positions=units.frame_positions, guide=guide
        )
        self.nw = self.fitter.num_windows
        self.P = plateau_window(cfg, self.nw)
        self.state = FitState()
        self.history = {
            "epoch_cost": [],
            "epoch_seconds": [],
            "epoch_steps": [],
            "step_cost": [],
            "lr": [],
            "seconds_per_step": None,
            "windows_per_epoch": self.nw,
            "plateau_steps": self.P,
            "stages": [{"step": 0, "radius_m": radii[0]}],
        }
        if guide_info is not None:
            self.history["guide"] = guide_info
            pri = getattr(self.fitter.objective, "priors", None)
            if (
                pri is not None and getattr(pri, "hold", None) is not None
            ):  # the static hold's points (priors.static_hold)
                h = pri.hold["forward"][:-1] + pri.hold["backward"][1:]
                guide_info["static_held"] = float(sum(int(m.sum()) for m in h) / max(sum(len(m) for m in h), 1))
        self.best_params = field.params.to_numpy()  # the kept epoch's weights (the epochs stop)
        self.digest = None

    # ---- the coarse-to-fine stages ----

    def stage_config(self, k: int) -> ObjectiveConfig:
        """The objective of stage k: truncation radius ``radii[k]`` (the last stage: the
        objective's own ``tau``), and with a guide its weight in a coarse or the last stage."""
        cfg = self.cfg
        o = (
            cfg.objective
            if k == self.last
            else replace(cfg.objective, tau=float((self.radii[k] * self.units.scale) ** 2))
        )
        if self.guide is not None:
            o = replace(o, guide_weight=float(cfg.guide_weight if k < self.last else cfg.guide_final_weight))
        return o

    def stage_objective(self, k: int) -> Objective:
        return Objective(
            self.field,
            self.frames_ti,
            self.stage_config(k),
            frame_positions=self.units.frame_positions,
            guide=self.guide,
        )

    def _next_stage(self) -> None:
        """On to the next, narrower truncation radius; the costs of the new radius start the
        early stopping and the kept epoch afresh."""
        st = self.state
        st.stage += 1
        st.stage_start = st.step
        self.fitter.objective = self.stage_objective(st.stage)
        self.history["stages"].append({"step": st.step, "radius_m": self.radii[st.stage]})
        st.es_best, st.es_bad, st.best_cost = math.inf, 0, math.inf

    # ---- the run folder: config, resume, checkpoints ----

    def open_folder(self, resume: bool) -> None:
        """Prepare the run folder (with ``resume``: load its checkpoint, or check that its
        config.json describes this fit when it has none), then write config.json and
        sequence.npz."""
        folder, st = self.folder, self.state
        if folder is not None:
            try:
                folder.prepare(resume)
            except RunFolderError as e:
                raise FitError(str(e)) from None
        self.digest = sequence_digest(self.seq)
        if resume:
            if folder is None:
                raise FitError("resume needs a run folder (out=)")
            if folder.exists("checkpoint.npz"):
                self.best_params = _load_checkpoint(folder, self.cfg, self.fitter, st, self.history, self.digest)
                self.ph.say(
                    f"resuming from step {st.step} (epoch {st.epoch}, stage {st.stage + 1} of {len(self.radii)}, "
                    f"{st.elapsed:.1f} s fitted before) from {folder.file('checkpoint.npz')}"
                )
            else:  # killed before its first checkpoint: the same fit again from step 0
                _check_restart(folder, self.cfg, self.field, self.digest)
                self.ph.say("resuming from step 0: no checkpoint yet, the same fit again")
            if st.stage > 0:
                self.fitter.objective = self.stage_objective(st.stage)
        if folder is not None:
            folder.write_config(
                {**_config_doc(self.cfg, self.rt, self.seq, self.units, self.field), "sequence_digest": self.digest}
            )
            if not folder.exists("sequence.npz"):
                folder.write_sequence(self.seq)

    def checkpoint(self) -> None:
        if self.folder is not None:
            self.state.elapsed = time.perf_counter() - self.t_start
            _save_checkpoint(
                self.folder, self.cfg, self.fitter, self.state, self.history, self.best_params, self.digest
            )

    # ---- the budget and the progress bar ----

    def plan(self) -> None:
        """The step budget (``epochs``: epoch_limit; ``max_steps``; ``total_steps``, the lesser)
        and the progress bar, with under the plateau stop an estimate of the steps it takes."""
        cfg, st, ph, nw = self.cfg, self.state, self.ph, self.nw
        self.epochs = epoch_limit(cfg, self.P, nw)
        self.max_steps = cfg.max_steps if cfg.max_steps is not None else self.epochs * nw
        self.total_steps = min(self.max_steps, self.epochs * nw)
        estimate = (
            _prog.PlateauEstimate(
                self.P, cfg.plateau_tol, len(self.radii), COARSE_TOL, COARSE_STEPS, self.total_steps, windows=nw
            )
            if cfg.stop == "plateau"
            else None
        )
        self.bar = _Progress(
            cfg.progress,
            self.total_steps,
            estimate,
            desc=ph.prefix.rstrip(": ") or None,
            overall=ph.overall,
            position=None if ph.overall is None else 1,
            max_seconds=cfg.max_seconds,
            seconds_before=st.elapsed,
        )
        expected = self.bar.reestimate(self.history["step_cost"], st.stage, st.stage_start, 0.0, 0.0, 0)
        self.bar.estimates.clear()  # no step timed yet
        ph.add("prepare", time.perf_counter() - self._t_prepare)
        ph.say(
            f"fitting: {len(self.radii)} stage(s), "
            + (
                f"plateau test every {self.P} steps (expected stop ~{expected} steps, budget {self.total_steps})"
                if estimate
                else f"stop by {cfg.stop} (budget {self.total_steps} steps)"
            )
        )
        ph.say(_prog.compile_note(_prog.kernels_cached(self.rt["arch"], self.rt["fp"], cfg.field)))

    def _over_budget(self) -> str | None:
        if self.state.step >= self.max_steps:
            return "max_steps"
        if self.cfg.max_seconds is not None and time.perf_counter() - self.t_start >= self.cfg.max_seconds:
            return "max_seconds"
        return None

    def _first_step_done(self) -> None:
        """The first step of this process compiled the step's kernels: its seconds are a phase
        of their own, and the progress bar starts."""
        self.first_s = time.perf_counter() - self.t_loop
        self.ph.add("first_step", self.first_s)
        _prog.mark_kernels_cached(self.rt["arch"], self.rt["fp"], self.cfg.field)
        self.bar.start(self.state.step - 1)
        if self.bar.bar is not None:
            self.ph.quiet()  # the bar shows the steps from here

    def _report_progress(self, here: int, cost: float) -> None:
        """The bar's step; every ESTIMATE_EVERY steps (and at a stage's start) a new estimate of
        the steps to go, printed once, with the rate, after the first TIMED timed steps."""
        st, bar, TIMED = self.state, self.bar, self.TIMED
        if here % bar.ESTIMATE_EVERY == 0 or here == TIMED + 1 or st.step == st.stage_start:
            loop_s = time.perf_counter() - self.t_loop
            expected = bar.reestimate(self.history["step_cost"], st.stage, st.stage_start, loop_s, self.first_s, here)
            if here == TIMED + 1:
                rate = (loop_s - self.first_s) / TIMED
                self.ph.say(
                    f"{rate:.3f} s/step ({TIMED} steps timed after the first): "
                    f"{'about ' if bar.estimate else ''}{expected} steps "
                    + (
                        "expected (the plateau stop, estimated again as the fit goes"
                        if bar.estimate
                        else "(the step budget"
                    )
                    + (", within --max-seconds)" if self.cfg.max_seconds is not None else ")")
                    + f", about {_prog.fmt_seconds((expected - st.step) * rate)} to go on this machine"
                )
        bar.update(1, cost=f"{cost:.4f}", stage=f"{st.stage + 1}/{len(self.radii)}")

    # ---- the steps ----

    def run(self, callback=None) -> str:
        """Optimiser steps until a stopping rule fires (``callback(step, field, info)`` after
        each: a true return value stops the fit); returns the stop reason."""
        cfg, st = self.cfg, self.state
        self.step0, self.first_s = st.step, None
        self.t_loop = time.perf_counter()
        self.t_start = time.perf_counter() - st.elapsed
        self.t_epoch, self.steps_epoch0 = time.perf_counter(), st.step
        self.t_ckpt = time.perf_counter()
        stop_reason = None
        self.order = np.random.default_rng(st.epoch).permutation(self.nw)
        while stop_reason is None:
            stop_reason = self._over_budget()
            if stop_reason is not None:
                break
            a = int(self.order[st.pos])
            lr = learning_rate(
                cfg.lr_schedule,
                cfg.lr,
                st.step,
                cfg.schedule_steps or self.total_steps,
                min_lr=cfg.lr_min,
                warmup=cfg.lr_warmup,
            )
            res = self.fitter.step(a, lr, divergence_cost=cfg.divergence_cost)
            if not res.ok:
                stop_reason = res.status
                break
            cost = res.cost
            st.step += 1
            st.pos += 1
            here = st.step - self.step0
            if self.first_s is None:
                self._first_step_done()
            st.epoch_sum += cost
            self.history["step_cost"].append(float(cost))
            if callback is not None and callback(
                st.step, self.field, {"cost": cost, "epoch": st.epoch, "window": a, "stage": st.stage}
            ):
                stop_reason = "callback"
            stop_reason = self._plateau_test(stop_reason)
            if st.pos == self.nw:
                stop_reason = self._end_epoch(lr, stop_reason)
            self._report_progress(here, cost)
        return stop_reason

    def _plateau_test(self, stop_reason: str | None) -> str | None:
        """Every P steps of a stage (from 2 P on): on a plateau of the step cost (COARSE_TOL x
        looser in a coarse stage, which also ends after COARSE_STEPS x P steps) a coarse stage
        moves on to the next radius and the last one ends the fit under the plateau stop."""
        st, P = self.state, self.P
        n_stage = st.step - st.stage_start
        coarse = st.stage < self.last
        if (
            n_stage >= 2 * P
            and n_stage % P == 0
            and (
                plateau(self.history["step_cost"], P, self.cfg.plateau_tol * (COARSE_TOL if coarse else 1.0))
                or (coarse and n_stage >= COARSE_STEPS * P)
            )
        ):
            if coarse:
                self._next_stage()
            elif self.cfg.stop == "plateau" and stop_reason is None:
                stop_reason = "converged"
        return stop_reason

    def _end_epoch(self, lr: float, stop_reason: str | None) -> str | None:
        """The end of an epoch: its mean cost and seconds in the history, the kept epoch (the
        last under the plateau stop, the lowest cost under the epochs stop, whose weights are
        kept), the early-stopping count, the next epoch's permutation, the epochs stop's and the
        epoch limit's tests, and a checkpoint when one is due."""
        cfg, st, h = self.cfg, self.state, self.history
        mean = st.epoch_sum / self.nw
        now = time.perf_counter()
        h["epoch_cost"].append(mean)
        h["epoch_seconds"].append(now - self.t_epoch)
        h["epoch_steps"].append(st.step - self.steps_epoch0)
        h["lr"].append(lr)
        self.t_epoch, self.steps_epoch0 = now, st.step
        if cfg.stop == "plateau":  # the kept weights are the last: record the last epoch
            st.best_cost, st.best_epoch = mean, st.epoch
        elif mean < st.best_cost:
            st.best_cost, st.best_epoch = mean, st.epoch
            self.best_params = self.field.params.to_numpy()
        if mean < st.es_best - cfg.min_delta:
            st.es_best, st.es_bad = mean, 0
        else:
            st.es_bad += 1
        st.epoch += 1
        st.pos = 0
        st.epoch_sum = 0.0
        self.order = np.random.default_rng(st.epoch).permutation(self.nw)
        if st.es_bad >= cfg.patience and cfg.stop == "epochs":
            stop_reason = "early_stopping"
        elif st.epoch >= self.epochs and stop_reason is None:
            stop_reason = "epochs"
        if st.epoch % cfg.checkpoint_every == 0 or now - self.t_ckpt > cfg.checkpoint_seconds:
            self.checkpoint()
            self.t_ckpt = now
        return stop_reason

    # ---- the end ----

    def finish(self, stop_reason: str) -> FitResult:
        """The fit's end in the history (phases, seconds, stop reason, a NaN or divergence
        message), a checkpoint after a budget stop (--resume continues from it), the kept
        weights, and with a run folder field.npz and history.json (the checkpoint removed when
        the fit is complete)."""
        cfg, st, history, folder, field = self.cfg, self.state, self.history, self.folder, self.field
        self.bar.close()
        self.ph.quiet()
        seconds = time.perf_counter() - self.t_start
        loop_s = time.perf_counter() - self.t_loop
        self.ph.add("steps", loop_s - (self.first_s or 0.0), steps=max(st.step - self.step0 - 1, 0))
        history["phases"] = self.ph.as_dict()
        history["seconds"] = seconds
        if self.bar.estimates:
            history["estimates"] = self.bar.estimates
        history["seconds_per_step"] = seconds / max(st.step, 1)
        history["stop_reason"] = stop_reason
        if stop_reason in ("nan", "diverged"):
            msg = (
                f"fit stopped at step {st.step} (epoch {st.epoch}): the cost became "
                f"{'NaN or infinite' if stop_reason == 'nan' else 'too large'}; keeping the last good weights"
            )
            history["error"] = msg
            import logging

            logging.getLogger("taichi_flow").error(msg)
        if stop_reason not in ("nan", "diverged"):
            self.checkpoint()  # a budget stop leaves a checkpoint that --resume continues from
        if st.best_epoch >= 0 and cfg.stop == "epochs":
            field.load_params(self.best_params)  # the best epoch's weights are the result (§8.8)
        # else: no full epoch yet; the current (last good) weights are the result
        result = FitResult(
            field=field,
            units=self.units,
            sequence=self.seq,
            config=cfg,
            history=history,
            best_epoch=st.best_epoch,
            best_cost=st.best_cost,
            steps=st.step,
            seconds=seconds,
            stop_reason=stop_reason,
            arch=self.rt["arch"],
            out=None if folder is None else folder.path,
        )
        if folder is not None:
            folder.write_field(
                params=field.params.to_numpy(),
                state=field.state(),
                field_config=field.config(),
                units=self.units.as_dict(),
                num_frames=len(self.seq),
                best_epoch=result.best_epoch,
                best_cost=result.best_cost,
                steps=result.steps,
                poses=self.seq.poses if cfg.use_poses else None,
            )
            folder.write_history(history)
            if stop_reason in COMPLETE:
                folder.remove_checkpoint()  # a complete fit: nothing left to resume
        return result


# an appearance guess this confident (its weight) is kept over a later guide's (make_guide)
GUIDE_CONFIDENCE = 0.5
# a rigid guide whose clusters average fewer fitted points than this has broken the scene into
# fragments: an appearance guide after it goes first instead (make_guide). Compact objects make
# clusters of hundreds of points, whose rigid guesses are the better ones; a noisy, deforming
# surface makes fragments of a few dozen, which rigid registration lays wherever
FRAGMENTED = 100


def make_guide(
    frames,
    preset: str,
    scale: float,
    kinds=("rigid",),
    seq: Sequence | None = None,
    units=None,
    use_poses: bool = False,
):
    """The guide of the fitted frames (model units, a ``rigid_guide.Guide``) and what it found,
    for history.json: {"guides": kinds, "coverage" (fraction of the points, both directions, with
    a guess), "seconds", and per guide its "coverage" and "seconds" (and the rigid guide's
    "moving", "clusters"; the appearance guide's "mean_weight" and "flow_seconds", spent while
    the recording was read)}. ``kinds`` run in order (presets.GUIDE_KINDS); each later one fills
    the points where the guide so far has no guess of weight >= GUIDE_CONFIDENCE (``merge_guides``);
    an appearance guide after a rigid guide that fragmented the scene (FRAGMENTED) goes first.
    ``seq``/``units``: the fitted Sequence and its units (the appearance guide's guesses are in
    ``seq.point_data``, metres; with ``use_poses`` they are carried into the common frame)."""
    info = {"guides": list(kinds)}
    guide = None
    t_all = time.perf_counter()
    for kind in kinds:
        t0 = time.perf_counter()
        if kind == "appearance":
            g, part = appearance_guide(seq, units, use_poses)
        elif kind == "rigid":
            from taichi_flow.fitting.guides import rigid as rigid_guide

            g = rigid_guide.rigid_guide(frames, rigid_guide.options_for(frames, preset, scale))
            sizes = [c["points"] for c in g.clusters if not c.get("split")]
            part = {
                "moving": g.moving_fraction(),
                "clusters": len(g.clusters),
                "points_per_cluster": float(np.mean(sizes)) if sizes else 0.0,
                "kept": kept_fraction(g),
            }
        elif kind == "nonrigid":  # the guesses so far (the appearance guide's) are its correspondences
            from taichi_flow.fitting.guides import nonrigid as nonrigid_guide

            rep = {}
            g = nonrigid_guide.nonrigid_guide(
                frames, nonrigid_guide.options_for(frames, preset, scale), prior=guide, report=rep
            )
            part = {
                "nodes": [d["nodes"] for d in rep["directions"]],
                "steps": sum(d["steps"] for d in rep["directions"]),
            }
        else:  # presets.guide_parts admits only known kinds
            raise FitError(f"unknown guide {kind!r}")
        part = {"coverage": guide_coverage(g), "seconds": time.perf_counter() - t0, **part}
        if (
            guide is not None
            and kind == "appearance"
            and 0 < info.get("rigid", {}).get("points_per_cluster", 1e9) < FRAGMENTED
        ):
            # the rigid guide broke the scene into fragments (a noisy, deforming surface): the colour
            # flow's guesses first, the rigid ones where it has none
            part["first"] = True
            guide = merge_guides(g, guide, GUIDE_CONFIDENCE)
        else:
            guide = g if guide is None else merge_guides(guide, g, GUIDE_CONFIDENCE, still=kind == "appearance")
        info[kind] = part
    info["seconds"] = time.perf_counter() - t_all
    info["coverage"] = guide_coverage(guide)
    if "rigid" in info:  # the rigid guide's figures where history.json always had them
        info["moving"], info["clusters"] = info["rigid"]["moving"], info["rigid"]["clusters"]
    return guide, info


def kept_fraction(g) -> float:
    """Fraction of the points (both directions) whose guess the fit pulls harder on (a keep
    factor > 1, ``rigid.keep_factors``); 0 without keep factors."""
    n = sum(len(w) for w in g.wf + g.wb)
    return float(sum(int((np.asarray(k) > 1).sum()) for k in (g.kf or []) + (g.kb or [])) / max(n, 1))


def guide_coverage(g) -> float:
    """Fraction of the points (both directions, where the direction exists) with a guess of weight > 0."""
    T = len(g.wf)
    n = sum(len(g.wf[t]) for t in range(T - 1)) + sum(len(g.wb[t]) for t in range(1, T))
    k = sum(int((g.wf[t] > 0).sum()) for t in range(T - 1)) + sum(int((g.wb[t] > 0).sum()) for t in range(1, T))
    return k / max(n, 1)


def merge_guides(first, second, threshold: float, still: bool = False):
    """Per point and direction: ``first``'s guess where its weight is >= threshold or ``second``
    has none, else ``second``'s (guess and weight). With ``still``, also ``second``'s where it is
    a confident (weight >= threshold) exact zero: the appearance guide's "no image motion and no
    depth change" overrules a rigid cluster's motion (under depth noise a static surface's rigid
    guesses wander, its colour flow does not). A point's keep factor (``kf`` / ``kb``,
    ``rigid.keep_factors``) is that of the guess taken."""
    from taichi_flow.fitting.guides.rigid import Guide

    def pick(a, wa, ka, b, wb, kb):
        wa, wb, b = np.asarray(wa), np.asarray(wb), np.asarray(b)
        take = (wa < threshold) & (wb > 0)
        if still:
            take |= (wb >= threshold) & ~np.any(b != 0, axis=1)
        return np.where(take[:, None], b, a), np.where(take, wb, wa).astype(np.float64), np.where(take, kb, ka)

    def keeps(g, key, weights):  # the keep factors (rigid.keep_factors); 1 where a guide has none
        k = getattr(g, key, None)
        return k if k is not None else [np.ones(len(w)) for w in weights]

    out = {}
    for G, W, K in (("forward", "wf", "kf"), ("backward", "wb", "kb")):
        a, b = (zip(getattr(g, G), getattr(g, W), keeps(g, K, getattr(g, W))) for g in (first, second))
        out[G], out[W], out[K] = (list(x) for x in zip(*(pick(*x, *y) for x, y in zip(a, b))))
    if all(getattr(g, k, None) is None for g in (first, second) for k in ("kf", "kb")):
        out["kf"] = out["kb"] = None
    return Guide(**out, clusters=list(first.clusters) + list(second.clusters))


def appearance_guide(seq: Sequence, units, use_poses: bool):
    """The appearance guide's guesses of ``seq`` (``seq.point_data``: metres, each guess the
    matched point in the other frame's own coordinates minus the point) as a Guide in model
    units, weights = the confidences; with ``use_poses`` the matched point and the point are
    each carried into the common frame by their frame's pose."""
    from capture.geometry import rigid_transform
    from taichi_flow.fitting.guides.rigid import Guide

    if seq is None or not presets.has_appearance(seq):
        raise FitError(
            f"{(seq.source if seq is not None else None) or 'the sequence'}: the appearance guide needs "
            "the colour flow's guesses (an RGB-D recording with a colour image in every frame, read "
            "with appearance on); use --guide rigid or off"
        )
    pd, T = seq.point_data, len(seq)
    fw, bw, wf, wb = [], [], [], []
    for t in range(T):
        p = seq.points[t].astype(np.float64)
        n = len(p)
        out = []
        for key, other in (("guide_fw", t + 1), ("guide_bw", t - 1)):
            w = np.asarray(pd[key + "_w"][t], np.float64).reshape(n)
            g = np.asarray(pd[key][t], np.float64).reshape(n, 3)
            if not 0 <= other < T:
                g, w = np.zeros((n, 3)), np.zeros(n)
            elif use_poses and seq.poses is not None:
                g = rigid_transform(seq.poses[other], p + g) - rigid_transform(seq.poses[t], p)
            w = np.where(np.isfinite(w) & np.isfinite(g).all(1), np.clip(w, 0.0, 1.0), 0.0)
            out.append((np.where(w[:, None] > 0, g, 0.0) * units.scale, w))
        (f, a), (b, c) = out
        fw.append(f)
        wf.append(a)
        bw.append(b)
        wb.append(c)
    summary = seq.meta.get("appearance") or {}
    g = Guide(forward=fw, backward=bw, wf=wf, wb=wb, clusters=[])
    ws = np.concatenate([w[w > 0] for w in wf + wb] + [np.zeros(0)])
    return g, {"mean_weight": float(ws.mean()) if len(ws) else 0.0, "flow_seconds": summary.get("seconds")}


def plateau(costs, P: int, tol: float) -> bool:
    """True when the mean of the last P step costs improves on the mean of the P before by less
    than ``tol`` relative to it (a rise counts as no improvement); False with under 2P costs."""
    if len(costs) < 2 * P:
        return False
    prev = float(np.mean(costs[-2 * P : -P]))
    cur = float(np.mean(costs[-P:]))
    return (prev - cur) < tol * abs(prev)


# ---- the run folder's contents ----------------------------------------------------------


def _config_doc(cfg, rt, seq, units, field) -> dict:
    import taichi as ti
    from taichi_flow._version import __version__

    versions = {"taichi_flow": __version__, "taichi": ".".join(map(str, ti.__version__)), "numpy": np.__version__}
    return {
        "fit": cfg.as_dict(),
        "arch": rt["arch"],
        "fp": rt["fp"],
        "seed": cfg.seed,
        "field": field.config(),
        "units": units.as_dict(),
        "num_frames": len(seq),
        "num_points": seq.num_points,
        "source": seq.source,
        "versions": versions,
        "recording": seq.meta.get("recording"),
    }  # {path (absolute), digest, has_gt}: checked by later commands


def sequence_digest(seq: Sequence) -> str:
    """SHA-256 (hex) of the fitted points and times: what a checkpoint was fitted to."""
    import hashlib

    h = hashlib.sha256(np.ascontiguousarray(seq.times, np.float64).tobytes())
    for p in seq.points:
        h.update(np.asarray(p.shape, np.int64).tobytes())
        h.update(np.ascontiguousarray(p, np.float32).tobytes())
    return h.hexdigest()


_RESUME_KEYS = ("seed", "preset", "scale", "max_points", "lr", "lr_schedule", "use_poses", "center")


def _check_restart(folder, cfg, field, digest):
    """--resume without a checkpoint: allowed when the folder's config.json describes this same
    fit (its configuration and sequence), or when the folder holds no fit yet."""
    cpath = folder.file("config.json")
    if not os.path.exists(cpath):
        left = [n for n in os.listdir(folder.path) if not n.startswith((".tmp-", BOOKKEEPING))]  # the writer's lock
        if left:
            raise FitError(f"{folder.path}: --resume: no checkpoint.npz and no config.json; not a run folder")
        return
    try:
        doc = folder.read_config()
        saved, saved_field = doc["fit"], doc["field"]
    except (RunFolderError, KeyError, TypeError) as e:
        raise FitError(f"{cpath}: --resume: not a readable run configuration ({e})") from None
    for k in _RESUME_KEYS:  # options first, as _load_checkpoint
        if saved.get(k) != getattr(cfg, k):
            raise FitError(
                f"{cpath}: --resume: the run was started with {k}={saved.get(k)!r}, this fit has {getattr(cfg, k)!r}"
            )
    if saved.get("objective") != cfg.objective.as_dict():
        raise FitError(f"{cpath}: --resume: the run was started with another objective configuration")
    if doc.get("sequence_digest") not in (None, digest):
        raise FitError(
            f"{cpath}: --resume: the run was fitted to other points than this input gives "
            f"(source {doc.get('source')!r}); resume with the same input and options"
        )
    if saved_field != field.config():
        raise FitError(f"{cpath}: --resume: the run builds a {saved_field} field, this fit {field.config()}")
    import logging

    logging.getLogger("taichi_flow").info(f"{folder.path}: no checkpoint yet; the same fit again from step 0")


def _save_checkpoint(folder, cfg, fitter, st, history, best_params, digest):
    folder.write_checkpoint(
        {
            "params": fitter.field.params.to_numpy(),
            "best_params": best_params,
            "sequence_digest": np.array(digest),
            **fitter.optimizer.state(),
        },
        state=st.as_dict(),
        history=history,
        fit_config=cfg.as_dict(),
        field_config=fitter.field.config(),
    )


def _load_checkpoint(folder, cfg, fitter, st, history, digest):
    path = folder.file("checkpoint.npz")
    try:
        z = folder.read_checkpoint()
    except RunFolderError as e:
        raise FitError(str(e)) from None
    # options first (another seed also samples other points: name the option, not only the points)
    field = fitter.field
    saved_field, saved_cfg = z["field_config"], z["fit_config"]
    for k in _RESUME_KEYS:
        if saved_cfg.get(k) != getattr(cfg, k):
            raise FitError(
                f"{path}: the checkpoint was made with {k}={saved_cfg.get(k)!r}, this fit has {getattr(cfg, k)!r}"
            )
    if saved_cfg.get("objective") != cfg.objective.as_dict():
        raise FitError(f"{path}: the checkpoint was made with another objective configuration")
    if "sequence_digest" in z and str(z["sequence_digest"]) != digest:
        raise FitError(
            f"{path}: the checkpoint was fitted to other points than this input gives "
            f"(digest {str(z['sequence_digest'])[:12]} vs {digest[:12]}); resume with the same "
            "input and options"
        )
    if saved_field != field.config():
        raise FitError(f"{path}: the checkpoint holds a {saved_field} field, this fit builds {field.config()}")
    P = field.params.shape
    for k in ("params", "best_params", "adam_m", "adam_v"):
        if z[k].shape != P:
            raise FitError(f"{path}: member {k} has shape {z[k].shape}, this fit's field has {P} parameters")
    field.load_params(z["params"])
    fitter.optimizer.load_state({k: z[k] for k in ("adam_m", "adam_v", "adam_t")})
    kernels.copy1d(fitter.last_good, field.params)
    st.update(z["state"])
    history.update(z["history"])
    return z["best_params"]
