"""The fit's command-line options, written once.

``taichi-flow fit`` (and ``batch``, ``demo``) expose fields of ``FitConfig`` and of its
``ObjectiveConfig`` as options named after them (``max_points`` is ``--max-points``). What an
option offers comes from the config it sets: its default and type from the dataclass field, its
choices from the field's ``metadata["choices"]`` (or the table of what it chooses from: the
presets, the guides, the learning-rate schedules), and the field kind that alone uses it from
``metadata["field"]``. This module holds only what the dataclasses cannot say: each option's help
text (``OPTIONS``) and the fields the command line leaves to the Python API (``API_ONLY``).

To add an option: give the dataclass field its default (and metadata), add a line to ``OPTIONS``.

``FitConfig``'s module imports Taichi, which commands that do not fit need not load: the fit's
options are added to a parser when it is first used (``DeferredParser``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Option:
    """One option's help (``str.format``-ed with ``facts()``; argparse's ``%%`` for a percent sign;
    its default is appended unless the text states one) and, for an option that is not a store
    of the field's type, its argparse keywords."""

    help: str
    objective: bool = False  # a field of ObjectiveConfig (FitConfig.objective)
    flag: str | None = None  # default: --the-field-name
    kwargs: dict = dataclasses.field(default_factory=dict)


# FitConfig (and ObjectiveConfig) fields the command line exposes, in the order --help lists them
OPTIONS = {
    "preset": Option(
        "auto: the sensor kind from the input (RGB-D: tabletop, point clouds: lidar) and coarse-to-fine "
        "truncation radii from the recording's measured motion; {preset_rows}; the chosen values are printed "
        "and written to config.json"
    ),
    "scale": Option(
        "model units per metre (default: the preset's, {preset_scales}). The loss only sees motion under "
        "sqrt({tau:g}) model units per frame ({reach_cm:.0f} cm at scale {tabletop_scale:g}): a recording whose "
        "objects move more than that between frames needs a smaller scale"
    ),
    "arch": Option("Taichi backend; auto: CUDA when available, else the CPU"),
    "field": Option(
        "auto: the preset's ({preset_fields}; see README); grid: the sparse space-time grid, minutes on a "
        "CPU; mlp: the authors' ReLU MLP (their method, hours on a CPU)"
    ),
    "depth": Option("MLP depth (ReLU layers)"),
    "field_options": Option(
        "an option of the field kind, e.g. for --field grid: smooth=10, temporal=100, cells=[2.8,1.4,0.7] "
        "(model units); repeatable (default: the field kind's own values)",
        flag="--field-option",
        kwargs={"action": "append", "metavar": "KEY=VALUE", "dest": "field_option", "default": None},
    ),
    "epochs": Option(
        "at most this many passes over all windows (default {epochs}, and under --stop plateau at least "
        "{plateau_budget} plateau tests' steps: {plateau_budget_steps} grid steps for a 2-5 frame recording)"
    ),
    "stop": Option(
        "plateau: stop when the mean cost over the last {plateau_grid} steps ({plateau_mlp} for the MLP) "
        "improves by under {plateau_percent:g}%% on the {plateau_grid} before (every {plateau_pull} steps for a depth-only "
        "deformable pulled hard onto its guide, as config.json's auto.plateau_steps says); epochs: the authors' "
        "early stopping (--patience)"
    ),
    "patience": Option("with --stop epochs: epochs without improvement before stopping"),
    "max_steps": Option("stop after this many optimiser steps (default: no cap, the --stop rule ends the fit)"),
    "max_seconds": Option("stop after this many seconds of wall-clock fitting (default: no cap)"),
    "max_points": Option("seeded cap on points per frame (default: {preset_caps}; 0 = no cap)"),
    "cap_sampling": Option(
        "how --max-points samples each frame: a random subset per frame or one voxel lattice for all frames "
        "(static surfaces keep their samples: lower static EPE)"
    ),
    "guide": Option(
        "first guesses of the motion that the field starts from and keeps a pull towards (movers faster than "
        "the truncation radius): rigid: each DBSCAN cluster registered between frames by ICP; appearance: the "
        "colour images' optical flow lifted through the depth (RGB-D with colour); appearance+rigid: the colour "
        "flow's guess where it is confident, the rigid one elsewhere; rigid+appearance: the rigid guess where "
        "there is one, the colour flow's elsewhere; nonrigid: a deformation graph fitted to the next frame by "
        "non-rigid ICP (deforming surfaces, depth only); appearance+nonrigid: the colour flow's guesses as its "
        "correspondences; rigid+nonrigid: the rigid guess where there is one, the graph (held to it) "
        "elsewhere; auto: under --preset auto {auto_guides}; off under a named preset"
    ),
    "seed": Option("seed of the initialisation, window order and point sampling"),
    "lr": Option("Adam learning rate"),
    "lr_schedule": Option("learning-rate schedule over the steps"),
    "cycle_weight": Option("weight of the forward-backward cycle-consistency term", objective=True),
    "cluster_weight": Option(
        "weight of the cluster-consistency prior for rigid movers, over DBSCAN clusters; 0 = off", objective=True
    ),
    "rigidity_weight": Option(
        "weight of the local-rigidity (as-rigid-as-possible) prior for deformables; 0 = off", objective=True
    ),
    "advance_time": Option("textbook Euler in the k-step rollouts", objective=True),
    "rollout": Option("length k of the long rollouts", objective=True),
    "window": Option("frames per optimiser step", objective=True),
    "use_poses": Option("fit in the common frame given by camera poses"),
    "checkpoint_every": Option(
        "write RUN/checkpoint.npz every this many epochs (and at least every {checkpoint_seconds:g} s)",
        kwargs={"metavar": "EPOCHS"},
    ),
}

# FitConfig fields without an option of their own, and why
API_ONLY = {
    "center": "the authors' convention (no centring) is kept",
    "width": "MLP width: the Python API's (FitConfig(width=...)) or --field-option width=...",
    "lr_min": "the decaying schedules' floor: Python API",
    "lr_warmup": "warmup-cosine's warm-up steps: Python API",
    "schedule_steps": "a decaying schedule's horizon: Python API",
    "min_delta": "--stop epochs' improvement threshold: Python API",
    "fp": "float precision: Python API",
    "checkpoint_seconds": "stated in --checkpoint-every's help",
    "divergence_cost": "a safety limit, not a choice",
    "objective": "its fields have options of their own (--window, --rollout, the weights)",
    "progress": "-q / --quiet",
    "plateau_steps": "per field (loop.PLATEAU_STEPS): Python API",
    "plateau_tol": "stated in --stop's help: Python API",
    "radii": "set by --preset auto from the motion estimate: Python API",
    "guide_weight": "Python API",
    "guide_final_weight": "Python API",
    "auto": "what --preset/--field auto chose, written by resolve",
}

FIT = tuple(n for n in OPTIONS if n != "checkpoint_every")  # the options `fit` and `batch` share
DEMO = ("arch", "max_steps")  # the fit's options `demo` takes


def flag(name: str) -> str:
    return OPTIONS[name].flag or "--" + name.replace("_", "-")


def dest(name: str) -> str:
    return OPTIONS[name].kwargs.get("dest", name)


def _config_field(name: str) -> dataclasses.Field:
    from taichi_flow.engine.objective import ObjectiveConfig
    from taichi_flow.fitting.loop import FitConfig

    cls = ObjectiveConfig if OPTIONS[name].objective else FitConfig
    return {f.name: f for f in dataclasses.fields(cls)}[name]


def default(name: str):
    """The default of the config field behind option ``name``."""
    f = _config_field(name)
    return f.default_factory() if f.default is dataclasses.MISSING else f.default


def choices(name: str) -> tuple | None:
    from taichi_flow.engine.optim import SCHEDULES
    from taichi_flow.fitting import presets

    tables = {"preset": ("auto", *presets.PRESETS), "guide": presets.GUIDE_CHOICES, "lr_schedule": SCHEDULES}
    return tables.get(name) or _config_field(name).metadata.get("choices")


def only_field(name: str) -> str | None:
    """The one field kind that uses option ``name`` (None: every field uses it)."""
    return _config_field(name).metadata.get("field")


def facts() -> dict:
    """The figures the help texts quote, from where they are kept."""
    from taichi_flow.engine.objective import ObjectiveConfig
    from taichi_flow.fitting import loop, presets

    P = presets.PRESETS
    describe = {"tabletop": "a depth camera on a tabletop", "lidar": "a LiDAR"}
    fields = {p.fit_field for p in P.values()}
    rgbd = P["tabletop"].guide  # presets.guide_for drops the colour flow where there is none
    return {
        "preset_rows": "; ".join(
            f"{n}: {describe.get(n, 'the ' + n + ' preset')} (scale {p.scale:g})" for n, p in P.items()
        ),
        "preset_scales": ", ".join(f"{n} {p.scale:g}" for n, p in P.items()),
        "preset_caps": ", ".join(f"{p.max_points or 'none'} for {n}" for n, p in P.items()),
        "preset_fields": f"{fields.pop()} for every preset"
        if len(fields) == 1
        else ", ".join(f"{n}: {p.fit_field}" for n, p in P.items()),
        "auto_guides": f"{rgbd} on RGB-D with colour, {'+'.join(g for g in rgbd.split('+') if g != 'appearance')} "
        "otherwise",
        "tau": ObjectiveConfig.tau,
        "tabletop_scale": P["tabletop"].scale,
        "reach_cm": 100 * math.sqrt(ObjectiveConfig.tau) / P["tabletop"].scale,
        "epochs": loop.EPOCHS,
        "plateau_budget": loop.PLATEAU_BUDGET,
        "plateau_budget_steps": loop.PLATEAU_BUDGET * loop.PLATEAU_STEPS["grid"],
        "plateau_grid": loop.PLATEAU_STEPS["grid"],
        "plateau_mlp": loop.PLATEAU_STEPS["mlp"],
        "plateau_pull": presets.PULL_PLATEAU["nonrigid"],
        "plateau_percent": 100 * loop.FitConfig.plateau_tol,
        "checkpoint_seconds": loop.FitConfig.checkpoint_seconds,
    }


_TYPES = {"int": int, "float": float, "str": str, "bool": bool}


def add_options(parser, names, texts: dict | None = None) -> None:
    """Add the options of the config fields ``names`` to ``parser`` (``texts``: help that replaces
    OPTIONS' for this parser)."""
    known = facts()
    for name in names:
        opt = OPTIONS[name]
        text = ((texts or {}).get(name) or opt.help).format(**known)
        kw = dict(opt.kwargs)
        if "action" not in kw:
            t = _config_field(name).type  # a class, or its name under `from __future__ import annotations`
            kind = t if isinstance(t, type) else _TYPES[t.replace(" | None", "")]
            kw["default"] = default(name)
            if kind is bool:
                assert kw["default"] is False, name  # a flag turns on what is off by default
                kw["action"] = "store_true"
            else:
                if kind is not str:  # argparse's own
                    kw["type"] = kind
                if choices(name):
                    kw["choices"] = choices(name)
        parser.add_argument(flag(name), help=text, **kw)


def _field_options(a) -> dict:
    opts = {}
    for kv in getattr(a, "field_option", None) or []:
        k, sep, v = kv.partition("=")
        if not sep or not k:
            raise ValueError(f"--field-option expects KEY=VALUE, got {kv!r}")
        try:
            opts[k] = json.loads(v)
        except ValueError:
            opts[k] = v
    return opts


def config_values(a) -> tuple[dict, dict]:
    """(FitConfig keywords, ObjectiveConfig keywords) from the options on namespace ``a``; an
    option ``a`` lacks (``batch`` has no --checkpoint-every) keeps the config's default."""
    fit, objective = {}, {}
    for name, opt in OPTIONS.items():
        if hasattr(a, dest(name)):
            value = _field_options(a) if name == "field_options" else getattr(a, dest(name))
            (objective if opt.objective else fit)[name] = value
    if hasattr(a, "quiet"):
        fit["progress"] = not a.quiet
    return fit, objective


def resolved_field(preset: str, field: str) -> str | None:
    """The field kind a fit with these --preset and --field values uses, when known before the data
    is read (--field auto: the preset's; under --preset auto, when every preset has the same)."""
    if field != "auto":
        return field
    from taichi_flow.fitting import presets

    rows = presets.PRESETS.values() if preset == "auto" else [presets.get(preset)]
    kinds = {p.fit_field for p in rows}
    return kinds.pop() if len(kinds) == 1 else None


def unused_option(values: dict, field: str, given: str = "") -> str | None:
    """The one-line refusal of the first option in ``values`` (config keywords, as
    ``config_values`` gives) set away from its default that the ``field`` kind does not use; None
    when there is none. ``given``: the --field value when it was auto."""
    for name, value in values.items():
        kind = only_field(name) if name in OPTIONS else None
        if kind is not None and kind != field and value != default(name):
            how = f"that --field {given} chooses" if given and given != field else f"(--field {field})"
            return f"{flag(name)} is an option of the {kind} field; the {field} field {how} does not use it"
    return None


def unused_in(config, field: str) -> str | None:
    """``unused_option`` for a FitConfig whose field kind became known later (``--field auto``
    resolved against the data as ``field``): the same one line, or None."""
    values = {n: getattr(config, n) for n, o in OPTIONS.items() if not o.objective and hasattr(config, n)}
    return unused_option(values, field, given=config.field)


class DeferredParser(argparse.ArgumentParser):
    """An ArgumentParser that adds options given by ``defer(parser, add)`` when it is first used
    (parsing, help, or a look at its actions), not when it is built."""

    def __init__(self, *args, **kwargs):
        self._deferred = []
        super().__init__(*args, **kwargs)

    @property
    def _actions(self):
        pending, self._deferred = self.__dict__.get("_deferred"), []
        for add in pending or ():
            add(self)
        return self.__dict__["_deferred_actions"]

    @_actions.setter
    def _actions(self, value):
        self.__dict__["_deferred_actions"] = value


def defer(parser: DeferredParser, add) -> None:
    """``add(parser)`` on the parser's first use; call it after the parser's other options are added
    (the next look at its actions runs it)."""
    parser._deferred.append(add)
