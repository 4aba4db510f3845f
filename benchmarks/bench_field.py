"""MLP field speed: forward (with tape) and backward (with grad_x), printed as JSON.

    python benchmarks/bench_field.py [--arch cpu|cuda] [--n 6000 30000] [--reps 5] [--sweep]

FLOPs: forward 2 x MACs (5W + (L-1)W^2 + 3W per point), backward twice that. Reference on the
same run: NumPy's GEMM (N, W) @ (W, W) and NumPy's whole forward pass (matmul chain + ReLU).
``--sweep`` also times the cpu family's register-block choices (for tuning the constants in
``taichi_flow/fields/mlp.py``). Times are the minimum over ``--reps`` runs (other processes
share the machine), each ended with ``ti.sync()``; ``*_cpu_ms`` are the process's CPU seconds
for the same runs (less sensitive to other processes than wall time on a shared machine, as
long as both cores are ours; NumPy's BLAS threads spin, so its CPU time is not comparable).
``fwd_bwd_vs_numpy_gemm``: the field's forward+backward GFLOP/s over NumPy's GEMM GFLOP/s
measured in the same run (the ratio to compare across runs).
"""

import argparse
import contextlib
import json
import os
import sys
import time

import numpy as np


@contextlib.contextmanager
def stdout_to_stderr():
    """Taichi prints banners on stdout (from Python and C++): keep stdout for the JSON."""
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


with stdout_to_stderr():
    import taichi as ti

    from taichi_flow.engine import kernels, runtime
    from taichi_flow.engine.fields import mlp
    from taichi_flow.engine.fields.mlp import MLPField


def best_time(fn, reps, cpu=False):
    """Minimum wall seconds over reps (and minimum CPU seconds when ``cpu``)."""
    fn()
    ti.sync()
    ts, cs = [], []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        ti.sync()
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    return (min(ts), min(cs)) if cpu else min(ts)


def numpy_reference(n, depth, width, reps):
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, width)).astype(np.float32)
    w = rng.standard_normal((width, width)).astype(np.float32)
    t = best_time(lambda: a @ w.T, reps)
    layers = [rng.standard_normal((fo, fi)).astype(np.float32) * 0.1 for fi, fo in mlp.layer_sizes(depth, width)]
    x = rng.standard_normal((n, 5)).astype(np.float32)

    def fwd():
        h = x
        for k, m in enumerate(layers):
            h = h @ m.T
            if k < len(layers) - 1:
                np.maximum(h, 0, out=h)
        return h

    tf = best_time(fwd, reps)
    macs = n * sum(fi * fo for fi, fo in mlp.layer_sizes(depth, width))
    return {
        "numpy_gemm_gflops": 2 * n * width * width / t / 1e9,
        "numpy_forward_ms": tf * 1e3,
        "numpy_forward_gflops": 2 * macs / tf / 1e9,
    }


def bench_field(field, n, reps):
    rng = np.random.default_rng(1)
    x = kernels.from_numpy(rng.uniform(-2, 2, (n, 3)))
    out = kernels.ndarray((n, 3))
    go = kernels.from_numpy(rng.normal(size=(n, 3)))
    gx = kernels.ndarray((n, 3))
    state = {}

    def fwd():
        field.reset_tape()
        state["h"] = field.forward(x, 0.1, 1.0, out, save=True)

    def fwd_nosave():
        field.forward(x, 0.1, 1.0, out, save=False)

    tf, cf = best_time(fwd, reps, cpu=True)
    tn = best_time(fwd_nosave, reps)
    tb, cb = best_time(lambda: field.backward(state["h"], go, gx), reps, cpu=True)
    tb0 = best_time(lambda: field.backward(state["h"], go, None), reps)
    macs = n * sum(fi * fo for fi, fo in field.sizes)
    return {
        "forward_ms": tf * 1e3,
        "forward_nosave_ms": tn * 1e3,
        "backward_ms": tb * 1e3,
        "backward_no_grad_x_ms": tb0 * 1e3,
        "forward_cpu_ms": cf * 1e3,
        "backward_cpu_ms": cb * 1e3,
        "fwd_bwd_gflop_per_cpu_s": 6 * macs / (cf + cb) / 1e9,
        "forward_gflops": 2 * macs / tf / 1e9,
        "backward_gflops": 4 * macs / tb / 1e9,
        "fwd_bwd_gflops": 6 * macs / (tf + tb) / 1e9,
        "point_evals_per_s": n / (tf + tb),
        "tape_mib": field.tape_bytes() / 2**20,
    }


def sweep(n, depth, width, reps):
    """Time the cpu family's block choices (forward, backward data, dW) one at a time."""
    field = MLPField(depth, width, layout="cpu")
    rows = []
    saved = (mlp.CPU_FWD_BLOCK, mlp.CPU_BWD_BLOCK, mlp.CPU_DW_BLOCK, mlp.CPU_DW_CHUNK)
    saved_pts = mlp.CPU_FWD_POINTS
    for fwd_b, pts in [((4, 4), 32), ((2, 8), 32), ((6, 4), 24), ((4, 4), 16), ((4, 4), 64)]:
        mlp.CPU_FWD_BLOCK, mlp.CPU_FWD_POINTS = fwd_b, pts
        rows.append({"fwd_block": fwd_b, "fwd_points": pts, **bench_field(field, n, reps)})
    mlp.CPU_FWD_BLOCK, mlp.CPU_FWD_POINTS = saved[0], saved_pts
    for bwd_b, dw_b, ch in [
        ((4, 4), (4, 4), 2048),
        ((2, 8), (4, 4), 2048),
        ((6, 4), (4, 4), 2048),
        ((4, 4), (8, 4), 2048),
        ((4, 4), (4, 4), 512),
        ((4, 4), (4, 4), 8192),
    ]:
        mlp.CPU_BWD_BLOCK, mlp.CPU_DW_BLOCK, mlp.CPU_DW_CHUNK = bwd_b, dw_b, ch
        field._chunk, field._bwd_cap = ch, 0  # partial-sum buffers are sized by the chunk
        rows.append({"bwd_block": bwd_b, "dw_block": dw_b, "dw_chunk": ch, **bench_field(field, n, reps)})
    mlp.CPU_FWD_BLOCK, mlp.CPU_BWD_BLOCK, mlp.CPU_DW_BLOCK, mlp.CPU_DW_CHUNK = saved
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", default="cpu", choices=["cpu", "cuda", "auto"])
    ap.add_argument("--n", type=int, nargs="+", default=[6000, 30000])
    ap.add_argument("--depth", type=int, default=8)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--layout", default="auto", choices=["auto", "cpu", "gpu"])
    ap.add_argument("--sweep", action="store_true")
    args = ap.parse_args()
    with stdout_to_stderr():
        info = runtime.init(arch=args.arch, fp=32)
    field = MLPField(args.depth, args.width, layout=args.layout)
    result = {
        "runtime": info,
        "layout": field.layout,
        "depth": args.depth,
        "width": args.width,
        "mflop_per_point_eval_fwd_bwd": 6 * sum(fi * fo for fi, fo in field.sizes) / 1e6,
        "runs": [],
    }
    for n in args.n:
        row = {"n": n, **bench_field(field, n, args.reps), **numpy_reference(n, args.depth, args.width, args.reps)}
        # one optimiser step = 20 evaluations + backward over 5 frames of n/5 points each
        row["step_estimate_s_at_n_points"] = 20 * (row["forward_ms"] + row["backward_ms"]) / 1e3
        row["fwd_bwd_vs_numpy_gemm"] = row["fwd_bwd_gflops"] / row["numpy_gemm_gflops"]
        result["runs"].append(row)
    if args.sweep:
        result["sweep"] = sweep(args.n[-1], args.depth, args.width, args.reps)
    print(json.dumps(result, indent=1, default=str))


if __name__ == "__main__":
    main()
