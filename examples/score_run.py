#!/usr/bin/env python
"""Score a fitted run against ground truth (a synthetic recording's gt/ or Argoverse 2 labels).

python examples/score_run.py RUN [--gt RECORDING]
"""

import argparse

import taichi_flow
from taichi_flow.scoring.evaluate import evaluate_run
from taichi_flow.scoring.metrics import format_table, write_metrics

ap = argparse.ArgumentParser()
ap.add_argument("run")
ap.add_argument("--gt", default=None, help="recording with gt/ (default: the run's source)")
a = ap.parse_args()

run = taichi_flow.load_run(a.run)
m = evaluate_run(run, a.gt)  # flow at every pixel with ground truth, plus tracks when gt has them
print(format_table(m))
write_metrics(run.file("metrics.json"), m)
print("dynamic EPE %.4f m, static EPE %.4f m" % (m["flow"]["epe_dynamic"], m["flow"]["epe_static"]))
