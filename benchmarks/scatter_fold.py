#!/usr/bin/env python
"""The Chamfer's Y -> X gradient scatter on the CPU: the reproducible fold (the default there)
against the atomic adds (the GPU's), in ms per grid-field optimiser step of the faithful
objective, on one NumPy scene (benchmarks/device_check.py's) and the same points; the two
strategies take turns in blocks of steps so both see the same machine state. Prints JSON.

  TAICHI_FLOW_THREADS=2 python benchmarks/scatter_fold.py --points 6000 --blocks 5 --steps 5
"""

import argparse
import json
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, HERE)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=6000)
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--blocks", type=int, default=5)
    ap.add_argument("--steps", type=int, default=5)
    a = ap.parse_args()
    import taichi as ti
    from device_check import scene_points
    from taichi_flow.engine import kernels, runtime
    from taichi_flow.engine.fields.grid import GridField
    from taichi_flow.engine.fitter import Fitter

    rt = runtime.init("cpu", 32)
    P, _ = scene_points(a.frames, a.points, 640, 480)
    X = [p.astype(np.float64) * 35.0 for p in P]
    fitter = Fitter(GridField.from_config({"kind": "grid"}, frames=X), [kernels.from_numpy(x) for x in X])
    ch, nw = fitter.objective.chamfer, fitter.num_windows
    times = {"fold": [], "atomic": []}
    step = 0
    for b in range(a.blocks + 1):
        for mode in ("fold", "atomic"):
            ch.fold = mode == "fold"
            ti.sync()
            t0 = time.perf_counter()
            for _ in range(a.steps):
                fitter.step(step % nw)
                step += 1
            ti.sync()
            if b:  # block 0 compiles both variants
                times[mode].append((time.perf_counter() - t0) / a.steps * 1e3)
    out = {
        "arch": rt["arch"],
        "cpu_threads": rt["cpu_threads"],
        "points_per_frame": a.points,
        "frames": a.frames,
        **{f"{m}_ms_per_step_median": float(np.median(v)) for m, v in times.items()},
        "blocks": times,
    }
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
