#!/usr/bin/env python
"""What a parallel loop costs on the CPU, with Taichi's pool workers pinned one per core
(runtime.init's default) and not (TAICHI_FLOW_PIN=0). Each setting runs in its own process;
the last line printed is JSON.

  python benchmarks/thread_pool.py

Measured per setting (µs or ms per launch, median of repeats):
- an empty kernel, a serial loop and a parallel loop of 64 / 3,000 / 30,000 trivial iterations:
  the parallel loop's fixed cost is its thread-pool wake-up;
- a ~4 ms and a ~19 ms two-thread compute loop launched back to back, as an optimiser step
  launches its kernels: unpinned, the second worker is often woken onto the busy core and the
  loop runs at one core's speed.
"""

import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def child() -> dict:
    sys.path.insert(0, os.path.join(HERE, ".."))
    import numpy as np
    import taichi as ti
    from taichi_flow.engine import runtime
    from taichi_flow.engine._calibrate import busy_loop as comp  # the pinning's own compute loop

    info = runtime.init("cpu", 32)

    @ti.kernel
    def empty(a: ti.types.ndarray(ndim=1)):
        pass

    @ti.kernel
    def par(a: ti.types.ndarray(ndim=1)):
        for i in range(a.shape[0]):
            a[i] += 1.0

    @ti.kernel
    def ser(a: ti.types.ndarray(ndim=1)):
        ti.loop_config(serialize=True)
        for i in range(a.shape[0]):
            a[i] += 1.0

    def per_call(fn, reps):
        for _ in range(10):
            fn()
        ti.sync()
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            fn()
            ti.sync()
            ts.append(time.perf_counter() - t0)
        return float(np.median(ts))

    out = {"pinned": info["pinned"], "cpu_threads": info["cpu_threads"], "launch_us": {}}
    for n in (64, 3000, 30000):
        a = ti.ndarray(ti.f32, (n,))
        out["launch_us"][n] = {
            k: round(per_call(f, 500) * 1e6, 1)
            for k, f in (("empty", lambda: empty(a)), ("serial", lambda: ser(a)), ("parallel", lambda: par(a)))
        }
    a = ti.ndarray(ti.f32, (20000,))
    out["back_to_back_ms"] = {reps: round(per_call(lambda: comp(a, reps), 40) * 1e3, 2) for reps in (20, 100)}
    return out


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        print(json.dumps(child()))
        return
    res = {}
    for pin in ("1", "0"):
        env = {**os.environ, "TAICHI_FLOW_PIN": pin}
        p = subprocess.run(
            [sys.executable, os.path.abspath(__file__), "--child"], env=env, capture_output=True, text=True, check=True
        )
        res["pinned" if pin == "1" else "unpinned"] = json.loads(p.stdout.strip().splitlines()[-1])
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
