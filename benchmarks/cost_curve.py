#!/usr/bin/env python
"""The per-step cost curve of a short grid fit and a short MLP fit with the taichi_flow of any
checkout, so that two versions can be compared step by step ("the same fits give the same cost
curves"). Run it with one Taichi thread for a bit-for-bit comparison:

  git worktree add /tmp/before <commit>
  TAICHI_FLOW_THREADS=1 python benchmarks/cost_curve.py /tmp/before REC before.json
  TAICHI_FLOW_THREADS=1 python benchmarks/cost_curve.py . REC after.json

REC: a recording (e.g. ``taichi-flow synth REC --frames 8 --width 160 --height 120 --seed 5``).
Writes {"grid": [cost per step], "mlp": [...]} (40 grid steps, 12 MLP steps, 800 points per
frame, seed 1) and prints the last costs.
"""

import json
import os
import sys

tree, rec, out = sys.argv[1:4]
sys.path.insert(0, os.path.abspath(tree))
import capture  # noqa: E402
import taichi_flow  # noqa: E402
from taichi_flow import FitConfig  # noqa: E402

seq = capture.open(rec).to_sequence()
curves = {}
for field, steps in (("grid", 40), ("mlp", 12)):
    res = taichi_flow.fit(
        seq, FitConfig(preset="tabletop", field=field, max_steps=steps, max_points=800, progress=False, seed=1)
    )
    curves[field] = res.history["step_cost"]
with open(out, "w") as f:
    json.dump(curves, f)
print({k: v[-1] for k, v in curves.items()})
