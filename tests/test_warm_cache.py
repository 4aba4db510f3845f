"""The set-up's warm-up of Taichi's offline cache (Makefile ``warm-cache``, run by ``make setup``):
a warm-up that cannot run warns, with the end of its log, and never fails the set-up."""

import os
import shutil
import subprocess

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.skipif(shutil.which("make") is None, reason="no make")
def test_a_failed_warm_up_warns_and_does_not_fail_the_set_up(tmp_path):
    venv = tmp_path / "no-venv"  # no taichi-flow there: the first tiny fit cannot start
    r = subprocess.run(
        ["make", "-s", "--no-print-directory", "warm-cache", f"VENV={venv}"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "warning: warming Taichi's kernel cache failed" in r.stdout
    assert f"{venv}/bin/taichi-flow" in r.stdout  # the log's end names what failed
