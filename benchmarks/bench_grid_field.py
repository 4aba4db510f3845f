#!/usr/bin/env python
"""Grid field vs MLP field, in one run, on the same synthetic recording and the same points:

1. per-step cost (ms) of the same faithful objective (5-frame window, Adam step included), the
   two fields taking turns (see per_step_ms) so that both see the same machine state;
2. dynamic EPE (m, points moving >= 2 mm/frame, the renderer's exact GT) against wall-clock
   seconds of fitting, for both fields; the seconds the grid needs to reach the MLP's best EPE.

Prints one JSON object. Defaults: a 10-frame synthetic recording, 6,000 points per frame.

  python benchmarks/bench_grid_field.py --mlp-steps 60 --grid-steps 200 --eval-every 20
  python benchmarks/bench_grid_field.py --skip-mlp --grid-options '{"margin": 1}'   # option sweeps
"""

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))


def dynamic_epe(field, units, seq, rec_path, gt_cache):
    """Mean EPE (m) of one forward step on points moving >= 2 mm/frame."""
    from taichi_flow.units import time_feature

    T = len(seq)
    errs = []
    for i in range(T - 1):
        g = gt_cache[i]
        pred = field.evaluate(units.to_model(seq.points[i]), time_feature(i, T), +1.0) / units.scale
        ok = np.isfinite(g).all(1) & (np.linalg.norm(g, axis=1) >= 0.002)
        errs.append(np.linalg.norm(pred[ok] - g[ok], axis=1))
    return float(np.concatenate(errs).mean())


class _Stepper:
    """One field's objective and optimiser, stepping as the fit loop steps."""

    def __init__(self, field_config, frames_np, lr):
        from taichi_flow.engine import kernels
        from taichi_flow.engine.fields import make_field
        from taichi_flow.engine.fitter import Fitter

        self.field = make_field(field_config, seed=0, frames=frames_np)
        self.fitter = Fitter(self.field, [kernels.from_numpy(p) for p in frames_np], lr=lr)
        self.obj = self.fitter.objective
        self.nw = self.fitter.num_windows
        self.s = 0
        self.times = []

    def step(self, timed=True):
        import taichi as ti

        t0 = time.perf_counter()
        self.fitter.step(self.s % self.nw)
        ti.sync()
        if timed:
            self.times.append(time.perf_counter() - t0)
        self.s += 1

    def summary(self) -> dict:
        import taichi as ti

        ts = np.array(self.times)
        out = {
            "ms_per_step": float(ts.mean()) * 1e3,
            "median_ms_per_step": float(np.median(ts)) * 1e3,
            "min_ms_per_step": float(ts.min()) * 1e3,
            "steps": len(ts),
            "params": self.field.num_params,
        }
        self.obj.profile = {}
        t1 = time.perf_counter()
        for _ in range(3):
            self.step(timed=False)
        ti.sync()
        out["chamfer_share"] = self.obj.profile.get("chamfer", 0.0) / (time.perf_counter() - t1)
        if hasattr(self.field, "memory_bytes"):
            out["field_bytes"] = self.field.memory_bytes()
            out["vertices"] = self.field.num_vertices
        return out


def per_step_ms(configs, frames_np, rounds, lrs, runs=(3, 1)):
    """ms per optimiser step (mean, median, min) of the objective with each field config, in
    ``rounds`` rounds that take turns (grid, MLP, grid, MLP, ...) so that every field sees the
    same machine state. In each round a field makes one untimed step (the other field's step
    has evicted its data from the caches; a fit runs one field only) and then ``runs[i]`` timed
    steps, except a field with runs 1, timed as it comes (the MLP: compute-bound, and a
    second step would double the benchmark's time). After one warm-up step per window (at
    least 2) each."""
    steppers = [_Stepper(c, frames_np, lr) for c, lr in zip(configs, lrs)]
    for st in steppers:
        for _ in range(max(2, st.nw)):  # compilation, buffers, the cached batch plans
            st.step(timed=False)
    for _ in range(rounds):
        for st, k in zip(steppers, runs):
            if k > 1:
                st.step(timed=False)
            for _ in range(k):
                st.step()
    return [st.summary() for st in steppers]


def epe_curve(seq, rec, gt_cache, fit_kwargs, steps, eval_every):
    """[(fit seconds excluding evaluation, step, dynamic EPE)] over a fit of ``steps`` steps."""
    from taichi_flow.fitting.loop import FitConfig, fit
    from taichi_flow.units import Units

    curve = []
    clock = {"t0": time.perf_counter(), "eval": 0.0}
    units = Units(scale=35.0)

    def cb(step, field, info):
        if step % eval_every == 0 or step == steps:
            t = time.perf_counter()
            fit_seconds = t - clock["t0"] - clock["eval"]  # set-up included, evaluations excluded
            e = dynamic_epe(field, units, seq, rec, gt_cache)
            clock["eval"] += time.perf_counter() - t
            curve.append((fit_seconds, step, e))

    cfg = FitConfig(preset="tabletop", max_steps=steps, progress=False, arch="cpu", **fit_kwargs)
    clock["t0"] = time.perf_counter()
    fit(seq, cfg, callback=cb)
    return curve


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recording", default=None, help="a synthetic recording with gt/ (default: render 10 frames)")
    ap.add_argument("--points", type=int, default=6000)
    ap.add_argument("--timing-steps", type=int, default=10)
    ap.add_argument("--mlp-steps", type=int, default=200)
    ap.add_argument("--grid-steps", type=int, default=400)
    ap.add_argument("--eval-every", type=int, default=20)
    ap.add_argument("--depth", type=int, default=8)
    ap.add_argument("--mlp-lr", type=float, default=8e-5)
    ap.add_argument(
        "--grid-lr",
        type=float,
        default=8e-5,
        help="the loop's default; the field's gain (62.5) makes it 5e-3 model units per step",
    )
    ap.add_argument("--grid-options", default="{}", help="JSON field_options of the grid field")
    ap.add_argument("--skip-curves", action="store_true")
    ap.add_argument("--skip-mlp", action="store_true", help="grid field only (for sweeps of its options)")
    a = ap.parse_args()

    import capture
    from taichi_flow.engine import runtime
    from taichi_flow.fitting.loop import cap_points, model_frames
    from taichi_flow.units import Units

    rec = a.recording
    if rec is None:
        from capture import synthetic

        rec = os.path.join(tempfile.mkdtemp(prefix="bench-grid-"), "rec")
        synthetic.render(rec, frames=10, seed=0)
    runtime.init("cpu", 32)
    seq = cap_points(capture.open(rec).to_sequence(), a.points, 0)
    frames_np = model_frames(seq, Units(scale=35.0), False)
    gt_cache = [
        np.load(os.path.join(rec, "gt", f"flow_{i:06d}.npy"))[seq.pixels[i][:, 0], seq.pixels[i][:, 1]]
        for i in range(len(seq) - 1)
    ]
    grid_opts = json.loads(a.grid_options)
    mlp_cfg = {"kind": "mlp", "depth": a.depth, "width": 128}
    grid_cfg = {"kind": "grid", **grid_opts}
    out = {"recording": rec, "frames": len(seq), "points_per_frame": seq.num_points, "grid_options": grid_opts}
    if a.skip_mlp:
        (out["grid_step"],) = per_step_ms([grid_cfg], frames_np, a.timing_steps, [a.grid_lr])
    else:
        out["grid_step"], out["mlp_step"] = per_step_ms(
            [grid_cfg, mlp_cfg], frames_np, a.timing_steps, [a.grid_lr, a.mlp_lr]
        )
        out["per_step_speedup"] = out["mlp_step"]["ms_per_step"] / out["grid_step"]["ms_per_step"]
        out["per_step_speedup_median"] = out["mlp_step"]["median_ms_per_step"] / out["grid_step"]["median_ms_per_step"]
    if not a.skip_curves:

        class Zero:
            def evaluate(self, x, t, d):
                return np.zeros_like(np.asarray(x, np.float64))

        out["zero_flow_epe"] = dynamic_epe(Zero(), Units(scale=35.0), seq, rec, gt_cache)
        grid = epe_curve(
            seq,
            rec,
            gt_cache,
            {"field": "grid", "lr": a.grid_lr, "field_options": grid_opts},
            a.grid_steps,
            a.eval_every,
        )
        out["grid_curve"] = grid
        best_grid = min(grid, key=lambda r: r[2])
        out["grid_best"] = {"seconds": best_grid[0], "step": best_grid[1], "epe": best_grid[2]}
        if not a.skip_mlp:
            mlp = epe_curve(
                seq, rec, gt_cache, {"field": "mlp", "depth": a.depth, "lr": a.mlp_lr}, a.mlp_steps, a.eval_every
            )
            out["mlp_curve"] = mlp
            best_mlp = min(mlp, key=lambda r: r[2])
            out["mlp_best"] = {"seconds": best_mlp[0], "step": best_mlp[1], "epe": best_mlp[2]}
            # the MLP's best of THIS run (a long faithful fit needs --mlp-steps in the thousands)
            reach = [r for r in grid if r[2] <= best_mlp[2]]
            out["grid_seconds_to_mlp_best"] = reach[0][0] if reach else None
            out["time_ratio_to_mlp_best"] = best_mlp[0] / reach[0][0] if reach else None
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
