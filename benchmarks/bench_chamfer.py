"""Benchmark the hashed-grid truncated NN and Chamfer (taichi_flow.engine.chamfer) against scipy's cKDTree.

Prints one JSON object: per cloud size, median milliseconds of
(and the minimum, *_min_ms: robust on a busy machine) of
  build        PointGrid.build on the target cloud
  nearest      PointGrid.nearest of the warped cloud against the target grid
  chamfer      truncated_chamfer without gradient (a ChamferBatch of one pair: includes its
               table and the rebuild of the warped grid)
  chamfer_grad truncated_chamfer with gradient (idem)
  scipy_*      cKDTree build on the target, one query, and the NN work of one two-sided
               Chamfer (build on both clouds + both queries with distance_upper_bound)
The cloud is tabletop-like: points on surfaces (table, boxes, a cylinder, a sphere) in a
~1.6 m scene, scaled x35 into model units; the warped cloud is a slightly perturbed copy.

Usage: python benchmarks/bench_chamfer.py [--arch cpu|cuda] [--fp 32|64] [--sizes 6000 50000]
"""

import argparse
import json
import os
import statistics
import sys
import time

import numpy as np


def tabletop_cloud(n: int, rng) -> np.ndarray:
    """(n, 3) float64 metres: surfaces of a tabletop scene ~1.6 m across."""
    parts = []
    k = [int(n * f) for f in (0.45, 0.25, 0.15)]
    k.append(n - sum(k))
    # table top 1.6 x 1.0 m at z = 0
    parts.append(np.c_[rng.uniform(-0.8, 0.8, k[0]), rng.uniform(-0.5, 0.5, k[0]), np.zeros(k[0])])
    # two boxes: sample their five visible faces
    for m, (c, s) in zip(
        np.array_split(np.arange(k[1]), 2),
        [((0.3, 0.1, 0.1), (0.2, 0.15, 0.2)), ((-0.4, -0.2, 0.06), (0.12, 0.12, 0.12))],
    ):
        u = rng.uniform(-0.5, 0.5, (len(m), 3)) * s
        face = rng.integers(0, 5, len(m))
        ax = face // 2
        sign = np.where(face % 2 == 0, 0.5, -0.5)
        sign[face == 4] = 0.5  # top face
        ax[face == 4] = 2
        u[np.arange(len(m)), ax] = sign * np.asarray(s)[ax]
        parts.append(u + c)
    # a cylinder (a can) of radius 5 cm, height 15 cm
    th = rng.uniform(0, 2 * np.pi, k[2])
    parts.append(np.c_[0.05 * np.cos(th) - 0.1, 0.05 * np.sin(th) + 0.3, rng.uniform(0, 0.15, k[2])])
    # a sphere (a ball) of radius 8 cm
    v = rng.normal(size=(k[3], 3))
    parts.append(0.08 * v / np.linalg.norm(v, axis=1, keepdims=True) + (0.0, -0.25, 0.08))
    return np.concatenate(parts)


def timed_ms(fn, repeats: int, sync) -> tuple:
    """(median, min) milliseconds of fn() over ``repeats`` runs after one warm-up run."""
    fn()
    sync()  # warm-up: compile, allocate
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - t) * 1e3)
    return statistics.median(times), min(times)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", default="cpu", choices=["cpu", "cuda", "auto"])
    ap.add_argument("--fp", type=int, default=32, choices=[32, 64])
    ap.add_argument("--sizes", type=int, nargs="+", default=[6000, 50000])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--scale", type=float, default=35.0)
    ap.add_argument(
        "--cells-per-radius",
        type=int,
        default=None,
        help="PointGrid cells_per_radius (default: the module's CELLS_PER_RADIUS)",
    )
    args = ap.parse_args(argv)

    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    # Taichi prints its banner on stdout: send it to stderr so that stdout is pure JSON.
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        import taichi as ti
        from scipy.spatial import cKDTree

        from taichi_flow.engine import runtime
        from taichi_flow.engine import chamfer as grid_mod
        from taichi_flow.engine.chamfer import PointGrid, truncated_chamfer

        info = runtime.init(arch=args.arch, fp=args.fp)
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
    real, np_real = runtime.real(), runtime.np_real()
    tau = 2.0
    cpr = args.cells_per_radius or grid_mod.CELLS_PER_RADIUS
    out = {
        "arch": info["arch"],
        "fp": args.fp,
        "cpu_count": os.cpu_count(),
        "tau": tau,
        "scale": args.scale,
        "cells_per_radius": cpr,
        "repeats": args.repeats,
        "sizes": {},
    }
    rng = np.random.default_rng(0)
    for n in args.sizes:
        Y = tabletop_cloud(n, rng) * args.scale
        X = tabletop_cloud(n, rng) * args.scale  # same surfaces, other samples ...
        X += rng.normal(0, 0.003 * args.scale, X.shape)  # ... perturbed by ~3 mm
        Yn = ti.ndarray(real, Y.shape)
        Yn.from_numpy(Y.astype(np_real))
        Xn = ti.ndarray(real, X.shape)
        Xn.from_numpy(X.astype(np_real))
        G = ti.ndarray(real, X.shape)
        d2 = ti.ndarray(real, (n,))
        idx = ti.ndarray(ti.i32, (n,))
        ygrid, xgrid = PointGrid(tau, cpr), PointGrid(tau, cpr)
        ygrid.build(Yn)
        r = {"points": n}

        def measure(name, fn, repeats, sync):  # stores NAME_ms (median), NAME_min_ms
            r[name + "_ms"], r[name + "_min_ms"] = timed_ms(fn, repeats, sync)

        measure("build", lambda: ygrid.build(Yn), args.repeats, ti.sync)
        measure("nearest", lambda: ygrid.nearest(Xn, d2, idx), args.repeats, ti.sync)
        measure("chamfer", lambda: truncated_chamfer(Xn, xgrid, Yn, ygrid, None, tau), args.repeats, ti.sync)
        measure("chamfer_grad", lambda: truncated_chamfer(Xn, xgrid, Yn, ygrid, G, tau), args.repeats, ti.sync)
        r["chamfer"] = truncated_chamfer(Xn, xgrid, Yn, ygrid, None, tau)
        r["grid"] = ygrid.stats()
        ub = np.sqrt(tau)
        measure("scipy_build", lambda: cKDTree(Y), args.repeats, lambda: None)
        tree = cKDTree(Y)
        measure("scipy_query", lambda: tree.query(X, distance_upper_bound=ub), args.repeats, lambda: None)

        def scipy_chamfer():
            dxy, _ = cKDTree(Y).query(X, distance_upper_bound=ub)
            dyx, _ = cKDTree(X).query(Y, distance_upper_bound=ub)
            return np.where(np.isfinite(dxy), dxy**2, 0).mean() + np.where(np.isfinite(dyx), dyx**2, 0).mean()

        measure("scipy_chamfer", scipy_chamfer, args.repeats, lambda: None)
        r["scipy_chamfer"] = float(scipy_chamfer())
        out["sizes"][str(n)] = r
    print(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
