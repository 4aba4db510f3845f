"""Command-line options: help on every fit/synth option, -q after the subcommand, and the
preprocessing options (--workspace, --remove-outliers) passed through to Recording.to_sequence."""

import argparse

import numpy as np
import pytest

from taichi_flow.app import cli

from rosbag_helpers import _SOURCE, synthetic_source


def subparsers():
    p = cli.build_parser()
    return next(a for a in p._actions if isinstance(a, argparse._SubParsersAction)).choices


@pytest.mark.parametrize("command", ["fit", "synth", "info", "record"])
def test_every_option_has_a_help_line(command):
    missing = [a.dest for a in subparsers()[command]._actions if not a.help]
    assert missing == []


def test_quiet_before_or_after_the_subcommand():
    p = cli.build_parser()
    assert p.parse_args(["fit", "x", "--out", "y", "-q"]).quiet is True
    assert p.parse_args(["-q", "fit", "x", "--out", "y"]).quiet is True
    assert p.parse_args(["fit", "x", "--out", "y"]).quiet is False
    assert p.parse_args(["synth", "out", "--quiet"]).quiet is True


def test_workspace_and_outliers_reach_to_sequence(tmp_path_factory):
    from taichi_flow.app import pipeline

    synthetic_source(tmp_path_factory)
    rec = _SOURCE["rec"]
    a = cli.build_parser().parse_args(
        ["fit", rec.path, "--out", "r", "--workspace", "-0.2", "-0.2", "0.3", "0.2", "0.2", "1.0", "--remove-outliers"]
    )
    ws = cli._workspace(a)
    assert ws == ((-0.2, -0.2, 0.3), (0.2, 0.2, 1.0)) and a.remove_outliers
    seq, _ = pipeline.open_input(rec.path, workspace=ws, remove_outliers=a.remove_outliers, voxel_size=0.01)
    want = rec.to_sequence(seed=0, workspace=ws, remove_outliers=True, voxel_size=0.01)
    plain = rec.to_sequence(seed=0, voxel_size=0.01)
    for i in range(len(want)):
        np.testing.assert_array_equal(seq.points[i], want.points[i])
        assert len(want.points[i]) < len(plain.points[i])
        assert np.all((want.points[i] >= ws[0]) & (want.points[i] <= ws[1]))
    assert seq.meta["preprocessing"]["remove_outliers"] is True
