#!/usr/bin/env python
"""What a first run costs: Taichi's JIT compilation in the first optimiser steps of a fit.

Each configuration is fitted in a fresh process, twice: with an empty Taichi offline cache
(a new machine, a new user) and again with the cache the first run filled. Printed per run:
seconds to import and initialise, seconds of the first step (and of the first epoch, which
meets every kernel variant of the objective), the median of the later steps, and how many
kernels were compiled into the cache. The last line printed is JSON.

  python benchmarks/first_step.py --recording REC --fields grid mlp --points 3000 --steps 12
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile

CHILD = r"""
import json, sys, time
t0 = time.perf_counter()
import capture, taichi_flow
from taichi_flow import FitConfig
from taichi_flow.engine import runtime
runtime.init("cpu", 32)
t_init = time.perf_counter() - t0
seq = capture.open(sys.argv[1]).to_sequence()
times = []
last = [time.perf_counter()]
def cb(step, field, info):
    now = time.perf_counter()
    times.append(now - last[0])
    last[0] = now
t_fit = time.perf_counter()
last[0] = t_fit
res = taichi_flow.fit(seq, FitConfig(preset="tabletop", field=sys.argv[2], max_points=int(sys.argv[3]), max_steps=int(sys.argv[4]),
                                     progress=False), callback=cb)
nw = res.history["windows_per_epoch"]
later = sorted(times[nw:]) or [float("nan")]
print(json.dumps({"import_init_s": t_init, "first_step_s": times[0], "first_epoch_s": sum(times[:nw]),
                  "windows": nw, "later_step_median_s": later[len(later) // 2], "steps": len(times)}))
"""


def cache_files(d: str) -> int:
    return sum(len(f) for _, _, f in os.walk(d))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recording", required=True, help="a recording folder (taichi-flow synth)")
    ap.add_argument("--fields", nargs="+", default=["grid", "mlp"])
    ap.add_argument("--points", type=int, default=3000, help="points per frame")
    ap.add_argument("--steps", type=int, default=12, help="steps per fit (more than one epoch)")
    a = ap.parse_args()
    out = []
    for field in a.fields:
        with tempfile.TemporaryDirectory() as cache:
            env = {**os.environ, "TI_OFFLINE_CACHE_FILE_PATH": cache}
            for kind in ("cold", "warm"):
                r = subprocess.run(
                    [sys.executable, "-c", CHILD, a.recording, field, str(a.points), str(a.steps)],
                    env=env,
                    capture_output=True,
                    text=True,
                    check=True,
                )
                row = {
                    "field": field,
                    "cache": kind,
                    **json.loads(r.stdout.strip().splitlines()[-1]),
                    "cache_files": cache_files(cache),
                }
                print(" ".join(f"{k}={v:.2f}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()))
                out.append(row)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
