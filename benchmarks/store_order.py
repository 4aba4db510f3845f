"""Why the CPU kernels do every load before any store (a finding of the fourth session).

In a parallel Taichi loop on the CPU, a body that interleaves stores with later loads, e.g.
``for c in static(range(6)): g[6 v + c] += p[6 v + c]``, ran about 6x slower here than the
same work with the six loads of each array first and the six stores after (and 4x slower than
the interleaved loop run serially on one thread). The grid field's priors, its forward and
its backward's scatter, and the Adam update are written loads-first because of it. This
script times the pattern and the Adam update two ways, on 663,174 values (6 x 110,529
vertices: the grid field's parameters at 3,000 points per frame).

  python benchmarks/store_order.py [--values N] [--repeats R]

Prints one JSON object of min / median milliseconds per variant.
"""

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--values", type=int, default=663_174)
    ap.add_argument("--repeats", type=int, default=40)
    a = ap.parse_args()

    import taichi as ti

    from taichi_flow.engine import kernels, runtime
    from taichi_flow.engine.optim import _adam_step

    runtime.init("cpu", 32)
    n = a.values - a.values % 6
    rng = np.random.default_rng(0)
    p = kernels.from_numpy(rng.normal(size=n).astype(np.float32))
    g = kernels.from_numpy(rng.normal(size=n).astype(np.float32))
    m, v, keep = kernels.ndarray((n,)), kernels.ndarray((n,)), kernels.ndarray((n,))

    @ti.kernel
    def interleaved(src: ti.types.ndarray(ndim=1), dst: ti.types.ndarray(ndim=1)):
        for i in range(src.shape[0] // 6):
            for c in ti.static(range(6)):
                dst[i * 6 + c] += src[i * 6 + c]

    @ti.kernel
    def interleaved_serial(src: ti.types.ndarray(ndim=1), dst: ti.types.ndarray(ndim=1)):
        ti.loop_config(serialize=True)
        for i in range(src.shape[0] // 6):
            for c in ti.static(range(6)):
                dst[i * 6 + c] += src[i * 6 + c]

    @ti.kernel
    def loads_first(src: ti.types.ndarray(ndim=1), dst: ti.types.ndarray(ndim=1)):
        for i in range(src.shape[0] // 6):
            s = ti.Vector([src[i * 6 + c] for c in ti.static(range(6))])
            s += ti.Vector([dst[i * 6 + c] for c in ti.static(range(6))])
            for c in ti.static(range(6)):
                dst[i * 6 + c] = s[c]

    @ti.kernel
    def adam_interleaved(
        p: ti.types.ndarray(ndim=1),
        g: ti.types.ndarray(ndim=1),
        m: ti.types.ndarray(ndim=1),
        v: ti.types.ndarray(ndim=1),
        lr: float,
        b1: float,
        b2: float,
        eps: float,
        bc1: float,
        bc2_sqrt: float,
    ):
        for i in range(p.shape[0]):  # the update as the third session wrote it
            m[i] = b1 * m[i] + (1.0 - b1) * g[i]
            v[i] = b2 * v[i] + (1.0 - b2) * g[i] * g[i]
            p[i] -= (lr / bc1) * m[i] / (ti.sqrt(v[i]) / bc2_sqrt + eps)

    @ti.kernel
    def copy_and_zero(p: ti.types.ndarray(ndim=1), keep: ti.types.ndarray(ndim=1), g: ti.types.ndarray(ndim=1)):
        for i in range(p.shape[0]):  # what the fused update saves: the loop's copy and zero_grad
            keep[i] = p[i]
            g[i] = 0.0

    hp = (8e-5, 0.9, 0.999, 1e-8, 0.5, 0.3)
    variants = {
        "interleaved": lambda: interleaved(p, g),
        "interleaved_serial": lambda: interleaved_serial(p, g),
        "loads_first": lambda: loads_first(p, g),
        "adam_interleaved_plus_copy_and_zero": lambda: (adam_interleaved(p, g, m, v, *hp), copy_and_zero(p, keep, g)),
        "adam_lanes_keep_zero": lambda: _adam_step(p, g, m, v, keep, *hp, 0.0, 0, n, True, True),
    }
    out = {"values": n}
    for name, fn in variants.items():
        fn()
        ti.sync()
        ts = []
        for _ in range(a.repeats):
            t0 = time.perf_counter()
            fn()
            ti.sync()
            ts.append(time.perf_counter() - t0)
        out[name] = {"min_ms": round(min(ts) * 1e3, 3), "median_ms": round(float(np.median(ts)) * 1e3, 3)}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
