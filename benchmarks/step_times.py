#!/usr/bin/env python
"""Min / median / mean ms per optimiser step of the faithful objective, for one field, with the
taichi_flow of any checkout (--tree) that has ``taichi_flow.engine.fitter`` (the one step the fit
loop takes), so that two versions can be timed alternately on a noisy machine. The last line
printed is JSON (Taichi prints its banner first).

  git worktree add /tmp/before <commit>
  for i in 1 2 3; do for t in /tmp/before .; do
    python benchmarks/step_times.py --tree $t --recording REC --field grid --points 3000 --steps 40
  done; done
"""

import argparse
import json
import os
import sys
import time


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--tree",
        default=os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."),
        help="checkout whose taichi_flow and capture are timed (default: this one)",
    )
    ap.add_argument("--recording", required=True, help="a synthetic recording (taichi-flow synth)")
    ap.add_argument("--field", choices=["grid", "mlp"], default="grid")
    ap.add_argument("--points", type=int, default=3000)
    ap.add_argument("--steps", type=int, default=30)
    a = ap.parse_args()
    tree = os.path.abspath(a.tree)
    sys.path.insert(0, tree)
    import numpy as np
    import taichi as ti
    import capture
    from taichi_flow.engine import kernels, runtime
    from taichi_flow.engine.fields import make_field
    from taichi_flow.fitting.loop import cap_points, model_frames
    from taichi_flow.engine.fitter import Fitter
    from taichi_flow.units import Units

    runtime.init("cpu", 32)
    seq = cap_points(capture.open(a.recording).to_sequence(), a.points, 0)
    frames = model_frames(seq, Units(scale=35.0), False)
    cfg = {"kind": "grid"} if a.field == "grid" else {"kind": "mlp", "depth": 8, "width": 128}
    field = make_field(cfg, seed=0, frames=frames)
    fitter = Fitter(field, [kernels.from_numpy(p) for p in frames], lr=8e-5)
    obj = fitter.objective

    def step(w):  # the fit loop's step
        fitter.step(w)

    for s in range(3):  # compilation and first-touch of the buffers
        step(s % obj.num_windows)
    ti.sync()
    ts = []
    for s in range(a.steps):
        t0 = time.perf_counter()
        step(s % obj.num_windows)
        ti.sync()
        ts.append((time.perf_counter() - t0) * 1e3)
    ts = np.array(ts)
    print(
        json.dumps(
            {
                "tree": tree,
                "field": a.field,
                "points_per_frame": a.points,
                "steps": a.steps,
                "min_ms": round(float(ts.min()), 2),
                "median_ms": round(float(np.median(ts)), 2),
                "mean_ms": round(float(ts.mean()), 2),
            }
        )
    )


if __name__ == "__main__":
    main()
