"""Taichi's per-launch cost on the Python side: an empty CPU kernel with one ndarray argument,
with 16 ndarrays and 8 scalars, and with template arguments (a finding of the fourth session:
~20 µs a launch plus ~4.5 µs per ndarray argument here, ~1 ms of a grid step's 16 launches),
and the same kernels launched through ``taichi_flow.launch.fast`` (the fifth session's).

  python benchmarks/launch_overhead.py [--launches N]

Prints one JSON object of microseconds per launch.
"""

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--launches", type=int, default=2000)
    a = ap.parse_args()

    import taichi as ti

    from taichi_flow.engine import kernels, launch, runtime

    runtime.init("cpu", 32)
    arrs = [kernels.ndarray((10, 3)) for _ in range(16)]
    nd = ti.types.ndarray(ndim=2)

    @ti.kernel
    def one(a0: nd):
        a0[0, 0] = 1.0

    @ti.kernel
    def sixteen(
        a0: nd,
        a1: nd,
        a2: nd,
        a3: nd,
        a4: nd,
        a5: nd,
        a6: nd,
        a7: nd,
        a8: nd,
        a9: nd,
        a10: nd,
        a11: nd,
        a12: nd,
        a13: nd,
        a14: nd,
        a15: nd,
        s0: ti.i32,
        s1: ti.i32,
        f0: float,
        f1: float,
        f2: float,
        f3: float,
        f4: float,
        f5: float,
    ):
        a0[0, 0] = 1.0

    @ti.kernel
    def templated(a0: nd, t: ti.template(), u: ti.template()):
        a0[0, 0] = 1.0

    fone, fsixteen, ftemplated = launch.fast(one), launch.fast(sixteen), launch.fast(templated)
    variants = {
        "1_ndarray": lambda: one(arrs[0]),
        "16_ndarrays_8_scalars": lambda: sixteen(*arrs, 1, 2, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0),
        "1_ndarray_2_templates": lambda: templated(arrs[0], True, False),
        # the same kernels through taichi_flow.launch.fast (what taichi_flow's kernels use)
        "fast_1_ndarray": lambda: fone(arrs[0]),
        "fast_16_ndarrays_8_scalars": lambda: fsixteen(*arrs, 1, 2, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0),
        "fast_1_ndarray_2_templates": lambda: ftemplated(arrs[0], True, False),
    }
    out = {}
    for name, fn in variants.items():
        fn()
        ti.sync()
        t0 = time.perf_counter()
        for _ in range(a.launches):
            fn()
        ti.sync()
        out[name + "_us"] = round((time.perf_counter() - t0) / a.launches * 1e6, 1)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
