#!/usr/bin/env python
"""The plain fit with one of its measured choices forced, for a before/after in one run: the
Chamfer's cells per radius (``chamfer.cells_per_radius_for``: ``auto`` = the rule's choice, or a
fixed 1, 2, 3), the warm start's regression steps and points (``engine/warm_start.py``
STEPS, MAX_TOTAL), the rigid guide's relay pass (``--relay off``: each pair registered once) and the
de-skew of points with capture times (``--deskew on``, ``--deskew-passes N``: ``fitting/deskew.py``). Prints one JSON line: the choices used, the whole fit's seconds, the warm
start's, its steps, seconds per step, the last step's cost and, with ground truth, the scores.

    python benchmarks/forced_fit.py REC RUN [--cells auto|1|2|3] [--warm-steps N] [--warm-points N]
        [--relay on|off] [--deskew on|off] [--deskew-passes N] [FIT ARGS ...]

e.g. the cells alternated on one recording (the same answers, so the same last cost):

    for i in 1 2; do for c in 1 2 3; do python benchmarks/forced_fit.py REC RUN --cells $c --max-steps 150; done; done
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recording")
    ap.add_argument("run")
    ap.add_argument("--cells", default="auto", choices=("auto", "1", "2", "3"))
    ap.add_argument("--warm-steps", type=int, default=None, help="warm_start.STEPS (default: its own)")
    ap.add_argument("--warm-points", type=int, default=None, help="warm_start.MAX_TOTAL (default: its own)")
    ap.add_argument("--relay", default="on", choices=("on", "off"), help="the rigid guide's relay pass")
    ap.add_argument("--deskew", default="off", choices=("on", "off"), help="de-skew by capture times (deskew.ENABLED)")
    ap.add_argument("--deskew-passes", type=int, default=None, help="deskew.PASSES (default: its own)")
    a, fit_args = ap.parse_known_args(argv)

    from taichi_flow.engine import objective, warm_start

    used = []
    rule = objective.cells_per_radius_for

    def cells(clouds, radius2):
        used.append(rule(clouds, radius2) if a.cells == "auto" else int(a.cells))
        return used[-1]

    objective.cells_per_radius_for = cells
    if a.warm_steps is not None:
        warm_start.STEPS = a.warm_steps
        warm_start.regress_on_guide.__kwdefaults__["steps"] = a.warm_steps
    if a.warm_points is not None:
        warm_start.MAX_TOTAL = a.warm_points
        warm_start.points_per_frame.__defaults__ = (a.warm_points,)
    if a.relay == "off":
        import dataclasses

        from taichi_flow.fitting.guides import rigid

        options_for = rigid.options_for
        rigid.options_for = lambda *args, **kw: dataclasses.replace(options_for(*args, **kw), relay=False)
    from taichi_flow.fitting import deskew

    deskew.ENABLED = a.deskew == "on"
    if a.deskew_passes is not None:
        deskew.PASSES = a.deskew_passes
    from taichi_flow.app import cli

    shutil.rmtree(a.run, ignore_errors=True)
    t0 = time.perf_counter()
    rc = cli.main(["-q", "fit", a.recording, "--out", a.run, "--no-rrd", *fit_args])
    wall = time.perf_counter() - t0
    with open(os.path.join(a.run, "history.json")) as f:
        h = json.load(f)
    ph = h["phases"]
    row = {
        "recording": os.path.basename(os.path.normpath(a.recording)),
        "cells": a.cells,
        "cells_used": used,
        "warm_steps": warm_start.STEPS,
        "warm_points": warm_start.MAX_TOTAL,
        "relay": a.relay,
        "deskew": a.deskew,
        "deskew_passes": deskew.PASSES,
        "guide_seconds": round(ph.get("guide", 0.0), 2),
        "exit": rc,
        "fit_seconds": round(wall, 1),
        "warm_start_seconds": round(ph.get("warm_start", 0.0), 2),
        "steps": ph["steps"]["count"],
        "seconds_per_step": round(ph["steps"]["seconds"] / max(ph["steps"]["count"], 1), 4),
        "last_cost": h["step_cost"][-1],
    }
    if "deskew" in h.get("guide", {}):
        row["deskew_info"] = h["guide"]["deskew"]
    mpath = os.path.join(a.run, "metrics.json")
    if os.path.exists(mpath):
        with open(mpath) as f:
            m = json.load(f)
        if isinstance(m.get("flow"), dict):
            row["dynamic_epe_mm"] = round(m["flow"]["epe_dynamic"] * 1e3, 3)
            row["epe_mm"] = round(m["flow"]["epe"] * 1e3, 3)
        elif "buckets" in m:
            row["dynamic_normalised_epe"] = round(m["buckets"]["mean_dynamic_normalized"], 4)
            row["static_epe_mm"] = round(m["official"]["epe_static"] * 1e3, 2)
            row["dynamic_epe_m"] = round(m["official"]["epe_dynamic"], 4)
    print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
