#!/usr/bin/env python
"""Step benchmark: ms per optimiser step of the faithful EulerFlow objective (5-frame window,
20 field evaluations, 20 two-sided truncated Chamfer terms), field evaluations per second,
achieved GFLOP/s against the machine's peak, and the Chamfer share; optionally side by side with
the PyTorch reference (../shared/reference/eulerflow_torch.py) on the same recording and the
same sampled points, in the same run. Prints one JSON object.

  python benchmarks/bench_step.py --points 6000 --steps 20 --arch cpu \\
      --reference-python /path/to/venv-with-torch/bin/python
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
REFERENCE = os.path.normpath(os.path.join(HERE, "..", "..", "shared", "reference", "eulerflow_torch.py"))
sys.path.insert(0, os.path.join(HERE, ".."))


def reference_points(path, n_points, seed=0, max_depth=1.6):
    """The reference's sampling (eulerflow_torch.load_scene), restated: valid pixels with depth
    < max_depth, n_points per frame drawn by one rng(seed) in frame order. (N_i, 3) metres."""
    import cv2

    intr = json.load(open(os.path.join(path, "camera_intrinsic.json")))
    K = np.array(intr["intrinsic_matrix"]).reshape(3, 3).T
    files = sorted(os.listdir(os.path.join(path, "depth")))
    rng = np.random.default_rng(seed)
    P, pix = [], []
    for f in files:
        d = cv2.imread(os.path.join(path, "depth", f), -1).astype(np.float64) / 1000.0
        v, u = np.nonzero((d > 0) & (d < max_depth))
        sel = rng.choice(len(u), size=min(n_points, len(u)), replace=False)
        u, v = u[sel], v[sel]
        z = d[v, u]
        P.append(np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1).astype(np.float32))
        pix.append(np.stack([v, u], 1).astype(np.int32))
    return P, pix


def mlp_flops_per_point(depth=8, width=128):
    macs = 5 * width + (depth - 1) * width * width + width * 3
    return 2 * macs, 4 * macs  # forward, backward (params + inputs)


def bench_taichi(P, arch, steps, depth, warmup=2, threads=None):
    from taichi_flow.engine import kernels, runtime
    from taichi_flow.engine.fields import make_field
    from taichi_flow.engine.fitter import Fitter

    rt = runtime.init(arch, 32, threads=threads)
    field = make_field({"kind": "mlp", "depth": depth, "width": 128}, seed=0)
    fitter = Fitter(field, [kernels.from_numpy(p.astype(np.float64) * 35.0) for p in P])
    obj = fitter.objective
    W = min(5, len(P))
    nw = len(P) - W + 1

    def step(a):  # the fit loop's step
        return fitter.step(a).cost

    for s in range(warmup):
        step(s % nw)
    import taichi as ti

    ti.sync()
    t0 = time.perf_counter()
    for s in range(steps):
        step(s % nw)
    ti.sync()
    sec = (time.perf_counter() - t0) / steps
    obj.profile = {}
    t1 = time.perf_counter()
    for s in range(min(steps, 5)):
        step(s % nw)
    ti.sync()
    prof_total = time.perf_counter() - t1
    chamfer_share = obj.profile.get("chamfer", 0.0) / prof_total
    n = np.array([len(p) for p in P])
    # per window: 8 first steps, 8 rollout sub-steps, 4 cycle evaluations (points of their anchor frames)
    evals = (
        float(
            np.mean(
                [
                    n[a : a + 4].sum()
                    + n[a + 1 : a + 5].sum()
                    + 2 * (n[a] + n[a + 1] + n[a + 3] + n[a + 4])
                    + n[a : a + 4].sum()
                    for a in range(nw)
                ]
            )
        )
        if W == 5
        else float("nan")
    )
    fwd, bwd = mlp_flops_per_point(depth)
    gflops = evals * (fwd + bwd) / sec / 1e9
    return {
        "arch": rt["arch"],
        "ms_per_step": sec * 1e3,
        "point_evaluations_per_step": evals,
        "field_evaluations_per_second": evals / sec,
        "gflops": gflops,
        "chamfer_share": chamfer_share,
    }


def bench_reference(python, recording, points, steps, depth, device="cpu"):
    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "ref.json")
        cmd = [
            python,
            REFERENCE,
            recording,
            "--points",
            str(points),
            "--steps",
            str(steps),
            "--eval-every",
            str(steps),
            "--depth",
            str(depth),
            "--device",
            device,
            "--out",
            out,
        ]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        log = json.load(open(out))
    last = log[-1]
    return {
        "device": device,
        "ms_per_step": last["seconds"] / last["step"] * 1e3,
        "steps": last["step"],
        "wall_seconds": time.perf_counter() - t0,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recording", default=None, help="recording folder (default: render a 10-frame synthetic one)")
    ap.add_argument("--points", type=int, default=6000)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--depth", type=int, default=8)
    ap.add_argument("--arch", default="cpu", choices=("cpu", "cuda", "auto"))
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--peak-gflops", type=float, default=380.0, help="the machine's fp32 peak (2-core CPU here: ~380)")
    ap.add_argument("--reference-python", default=None, help="python of a venv with torch: also time the reference")
    ap.add_argument("--reference-device", default="cpu")
    a = ap.parse_args()
    rec = a.recording
    tmp = None
    if rec is None:
        from capture import synthetic

        tmp = tempfile.mkdtemp(prefix="bench-rec-")
        rec = synthetic.render(os.path.join(tmp, "rec"), frames=10, seed=0)
    P, _ = reference_points(rec, a.points)
    out = {
        "recording": rec,
        "points_per_frame": a.points,
        "frames": len(P),
        "depth": a.depth,
        "taichi_flow": bench_taichi(P, a.arch, a.steps, a.depth, threads=a.threads),
    }
    out["taichi_flow"]["fraction_of_peak"] = out["taichi_flow"]["gflops"] / a.peak_gflops
    if a.reference_python:
        out["reference"] = bench_reference(
            a.reference_python, rec, a.points, max(5, a.steps), a.depth, a.reference_device
        )
        out["speedup_per_step"] = out["reference"]["ms_per_step"] / out["taichi_flow"]["ms_per_step"]
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
