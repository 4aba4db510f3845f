"""The README's and docs/*.md's code blocks do what they show.

- Python blocks fenced as ```` ```python run ```` are executed, in order, each in a fresh
  namespace, in a temp folder holding a tiny synthetic recording: the recording path the README
  uses (``/tmp/rec``) is replaced by that recording's, and ``DIR`` (docs/export-format.md's
  export folder) by a folder `taichi-flow export` wrote in the format the block reads.
- Every ``taichi-flow`` command line in a bash/sh block names a real subcommand, and each of its
  ``--options`` is one that subcommand (or the top level) accepts.
"""

import argparse
import glob
import os
import re
import shlex

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOCS = [os.path.join(ROOT, "README.md")] + sorted(glob.glob(os.path.join(ROOT, "docs", "*.md")))
FENCE = re.compile(r"^```([^\n]*)\n(.*?)^```", re.M | re.S)


def blocks(path):
    """(info string, code) of every fenced block of a Markdown file."""
    with open(path) as f:
        return [(m.group(1).strip(), m.group(2)) for m in FENCE.finditer(f.read())]


def python_blocks():
    return [
        (os.path.relpath(p, ROOT), code)
        for p in DOCS
        for info, code in blocks(p)
        if info.split()[:2] == ["python", "run"]
    ]


def command_lines():
    """Each ``taichi-flow ...`` command of the docs' shell blocks as (file, argv)."""
    out = []
    for p in DOCS:
        for info, code in blocks(p):
            if info.split()[:1] not in (["bash"], ["sh"], ["console"]):
                continue
            text = code.replace("\\\n", " ")
            for line in text.splitlines():
                line = line.strip().lstrip("$ ")
                try:
                    toks = shlex.split(line, comments=True)
                except ValueError:
                    continue
                cmd = []
                for t in toks + [";"]:
                    end = t in (";", "&&", "||", "|") or t.endswith(";")
                    t = t.rstrip(";")
                    if t and t not in ("&&", "||", "|"):
                        cmd.append(t)
                    if end:
                        if cmd and cmd[0] == "taichi-flow":
                            out.append((os.path.relpath(p, ROOT), cmd))
                        cmd = []
    return out


def _options(parser):
    return {s for a in parser._actions for s in a.option_strings}


def test_every_documented_command_and_option_exists():
    from taichi_flow.app.cli import build_parser

    p = build_parser()
    sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    top = _options(p)
    cmds = command_lines()
    assert len(cmds) > 20  # the README shows many
    seen = set()
    for path, argv in cmds:
        words = [w for w in argv[1:] if not w.startswith("-")]
        opts = [w.strip("[]").split("=")[0] for w in argv[1:] if w.strip("[]").startswith("-")]
        if not words:  # taichi-flow --version
            assert set(opts) <= top, (path, argv)
            continue
        name = words[0] if argv[1] == words[0] else next(w for w in argv[1:] if w in sub.choices)
        assert name in sub.choices, f"{path}: `{' '.join(argv)}`: no subcommand {name!r}"
        known = _options(sub.choices[name]) | top
        for o in opts:
            assert o in known, f"{path}: `{' '.join(argv)}`: {name} has no option {o}"
        seen.add(name)
    assert {"synth", "fit", "eval", "track", "flow", "view", "info", "export"} <= seen


def test_every_option_says_its_default():
    """Every option has help text, and the help shows its default when it has one."""
    from taichi_flow.app.cli import build_parser

    p = build_parser()
    sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    for name, sp in sub.choices.items():
        text = sp.format_help()
        for a in sp._actions:
            assert a.help and a.help != argparse.SUPPRESS or not a.option_strings or a.dest == "help", (name, a.dest)
            if a.option_strings and a.default not in (None, False, argparse.SUPPRESS) and a.dest != "help":
                h = sp._get_formatter()._get_help_string(a) % {"default": a.default}
                assert "default" in h.lower(), f"{name} {a.option_strings[0]}: help states no default: {h!r}"
        assert "taichi-flow" in text


@pytest.mark.slow
def test_documented_python_runs(tmp_path, monkeypatch):
    from capture import synthetic
    from taichi_flow.app.cli import main

    code_blocks = python_blocks()
    assert [p for p, _ in code_blocks].count("README.md") >= 1
    assert [p for p, _ in code_blocks].count(os.path.join("docs", "export-format.md")) == 2
    rec = synthetic.render(str(tmp_path / "rec"), frames=4, width=160, height=120, seed=2)
    monkeypatch.chdir(tmp_path)
    exports = {}
    for path, code in code_blocks:
        if "DIR" in code:
            if not exports:  # a run folder named `run`, with its flow, exported in both formats
                run = str(tmp_path / "run")
                assert main(["-q", "fit", rec, "--out", run, "--max-steps", "5", "--no-rrd"]) == 0
                for fmt in ("npz", "feather"):
                    assert main(["export", run, "--format", fmt, "--out", str(tmp_path / fmt)]) == 0
                    exports[fmt] = str(tmp_path / fmt)
            code = code.replace("DIR", exports["feather" if "feather" in code else "npz"])
        code = code.replace("/tmp/rec", rec)
        try:
            exec(compile(code, f"{path} (python run block)", "exec"), {"__name__": "__doc_block__"})
        except Exception as e:  # noqa: BLE001 - the message says which block failed
            raise AssertionError(f"{path}: a `python run` block failed: {type(e).__name__}: {e}\n{code}") from e
    assert os.path.isfile(tmp_path / "runs" / "rec-py" / "field.npz")  # the README's res.save
