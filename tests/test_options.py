"""The fit's command-line options come from FitConfig and ObjectiveConfig (taichi_flow.app.options):
their defaults are the dataclasses', every field is an option or named as left to the Python API,
an option the fit's field does not use is refused, and --help states each default."""

import argparse
import dataclasses
import re
import subprocess
import sys

import pytest

from taichi_flow.app import cli, options
from taichi_flow.engine.objective import ObjectiveConfig
from taichi_flow.fitting.loop import FitConfig


def _subparser(name):
    p = cli.build_parser()
    return next(a for a in p._actions if isinstance(a, argparse._SubParsersAction)).choices[name]


def _actions(name):
    return {a.dest: a for a in _subparser(name)._actions}


def _defaults(cls):
    return {
        f.name: f.default_factory() if f.default is dataclasses.MISSING else f.default for f in dataclasses.fields(cls)
    }


FIT_DEFAULTS, OBJECTIVE_DEFAULTS = _defaults(FitConfig), _defaults(ObjectiveConfig)


def test_every_fitconfig_field_is_an_option_or_left_to_the_api():
    fields = {f.name for f in dataclasses.fields(FitConfig)}
    table = {n for n, o in options.OPTIONS.items() if not o.objective}
    assert table | set(options.API_ONLY) == fields
    assert not table & set(options.API_ONLY)
    objective = {n for n, o in options.OPTIONS.items() if o.objective}
    assert objective <= {f.name for f in dataclasses.fields(ObjectiveConfig)}
    # what the CLI has always exposed stays exposed
    for name in ("preset", "scale", "field", "depth", "epochs", "stop", "patience", "max_steps", "max_seconds"):
        assert name in table, name
    for name in ("max_points", "cap_sampling", "guide", "seed", "lr", "lr_schedule", "use_poses", "arch"):
        assert name in table, name
    assert {"cycle_weight", "cluster_weight", "rigidity_weight", "advance_time", "rollout", "window"} <= objective


@pytest.mark.parametrize("command", ["fit", "batch"])
def test_the_parsers_defaults_are_the_configs(command):
    acts = _actions(command)
    for name, opt in options.OPTIONS.items():
        if command == "batch" and name == "checkpoint_every":
            assert name not in acts
            continue
        want = (OBJECTIVE_DEFAULTS if opt.objective else FIT_DEFAULTS)[name]
        a = acts[options.dest(name)]
        assert a.option_strings == [options.flag(name)]
        if name == "field_options":  # KEY=VALUE strings, parsed into the dict
            assert a.default is None and want == {}
            continue
        assert a.default == want and type(a.default) is type(want), (name, a.default, want)


def test_a_fit_with_no_options_is_fitconfigs_default():
    a = cli.build_parser().parse_args(["fit", "REC", "--out", "RUN"])
    cfg = cli._fit_config(a)
    assert cfg == FitConfig()


def test_choices_are_what_fitconfig_accepts():
    acts = _actions("fit")
    for name in ("field", "stop", "cap_sampling", "guide", "lr_schedule", "preset"):
        ch = acts[name].choices
        assert ch, name
        for v in ch:
            FitConfig(**{name: v})  # accepted
        with pytest.raises(ValueError, match=name):
            FitConfig(**{name: "no-such-value"})
    assert tuple(acts["preset"].choices) == ("auto", "tabletop", "lidar")
    assert tuple(acts["field"].choices) == ("auto", "mlp", "grid")
    assert tuple(acts["arch"].choices) == ("auto", "cpu", "cuda")


def test_options_set_the_config():
    p = cli.build_parser()
    argv = ["fit", "REC", "--out", "RUN", "--field", "mlp", "--depth", "3", "--window", "4", "--lr", "1e-3"]
    cfg = cli._fit_config(p.parse_args(argv + ["--checkpoint-every", "7", "--use-poses", "--stop", "epochs", "-q"]))
    assert (cfg.field, cfg.depth, cfg.objective.window, cfg.lr, cfg.checkpoint_every) == ("mlp", 3, 4, 1e-3, 7)
    assert cfg.use_poses and cfg.stop == "epochs" and not cfg.progress
    cfg = cli._fit_config(p.parse_args(["fit", "REC", "--out", "RUN", "--field-option", "smooth=10"]))
    assert cfg.field_options == {"smooth": 10}
    # a batch namespace has no --checkpoint-every: FitConfig's default
    cfg = cli._fit_config(p.parse_args(["batch", "REC", "--out", "B"]))
    assert cfg.checkpoint_every == FIT_DEFAULTS["checkpoint_every"]


@pytest.mark.parametrize(
    "argv, field",
    [
        (["--field", "grid", "--depth", "4"], "grid field (--field grid)"),
        (["--depth", "4"], "grid field that --field auto chooses"),
        (["--preset", "lidar", "--depth", "4"], "grid field that --field auto chooses"),
    ],
)
def test_an_option_the_field_does_not_use_is_refused(argv, field):
    msg = f"--depth is an option of the mlp field; the {field} does not use it"
    with pytest.raises(cli.UserError, match=f"^{re.escape(msg)}$"):
        cli._fit_config(cli.build_parser().parse_args(["fit", "REC", "--out", "RUN", *argv]))


def test_a_grid_option_under_the_mlp_is_refused():
    a = cli.build_parser().parse_args(["fit", "REC", "--out", "RUN", "--field", "mlp", "--field-option", "smooth=3"])
    with pytest.raises(ValueError, match="smooth.*unknown for --field mlp"):
        cli._fit_config(a)
    # --field auto: the field the presets choose (the grid) is checked before the data is read
    a = cli.build_parser().parse_args(["fit", "REC", "--out", "RUN", "--field-option", "depth=3"])
    with pytest.raises(ValueError, match="depth.*unknown for --field grid"):
        cli._fit_config(a)


def test_the_field_is_left_to_the_data_when_the_presets_differ(monkeypatch):
    """A --field auto the data decides: nothing refused before, the same line once it is known."""
    from taichi_flow.fitting import presets

    monkeypatch.setitem(presets.PRESETS, "lidar", dataclasses.replace(presets.PRESETS["lidar"], fit_field="mlp"))
    assert options.resolved_field("auto", "auto") is None
    assert options.resolved_field("lidar", "auto") == "mlp" and options.resolved_field("tabletop", "auto") == "grid"
    a = cli.build_parser().parse_args(["fit", "REC", "--out", "RUN", "--depth", "4"])
    values, _ = options.config_values(a)
    assert cli._fit_config(a).depth == 4
    msg = options.unused_option(values, "grid", given="auto")
    assert msg == "--depth is an option of the mlp field; the grid field that --field auto chooses does not use it"
    assert options.unused_option(values, "mlp", given="auto") is None
    cfg = cli._fit_config(a)  # the same line from the config, once the data has chosen the grid
    assert options.unused_in(cfg, "grid") == msg and options.unused_in(cfg, "mlp") is None
    assert options.unused_in(FitConfig(), "grid") is None


def test_a_refused_option_exits_2_with_one_line(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "taichi_flow.app.cli", "fit", "REC", "--out", str(tmp_path / "r")]
        + ["--field", "grid", "--depth", "3"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        "taichi-flow: error: --depth is an option of the mlp field; the grid field (--field grid) does not use it"
    ]


def test_help_states_every_default():
    sp = _subparser("fit")
    text = " ".join(sp.format_help().split())
    fmt = sp._get_formatter()
    for name, opt in options.OPTIONS.items():
        a = _actions("fit")[options.dest(name)]
        assert options.flag(name) in text
        h = fmt._get_help_string(a) % {"default": a.default}
        if a.default is None or a.default is False:  # stated in words, or a flag
            assert a.default is False or "default" in h, name
            continue
        assert "default" in h and str(a.default) in h, (name, h)
        said = h[h.lower().rindex("default") :]  # as --help prints it (argparse may break a word at a hyphen)
        assert " ".join(said.split()) in text, name


def test_building_the_parser_does_not_import_taichi():
    code = (
        "import sys; from taichi_flow.app import cli; p = cli.build_parser(); "
        "p.parse_args(['info', 'X']); print('taichi' in sys.modules)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "False", r.stderr
