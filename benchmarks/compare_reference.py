#!/usr/bin/env python
"""taichi-flow against the PyTorch reference, side by side, in one run.

Both fit the same synthetic tabletop recording at the same sampled points (the reference's own
sampling: valid pixels < 1.6 m, --points per frame, rng(0)), and are scored with the same
definitions (the reference's `evaluate`: EPE in metres of one forward step per frame at those
points; dynamic = GT moving >= 2 mm/frame; rel_dynamic = mean EPE/|GT|). Prints a table and
writes JSON: seconds per step; dynamic / static / relative dynamic EPE after equal numbers of
steps and after equal wall-clock budgets; the time each needs to reach the reference's best
dynamic EPE. Seconds include the periodic evaluations on both sides (as the reference counts).

  python benchmarks/compare_reference.py --reference-python /tmp/ref/bin/python \\
      --steps 250,1000 --budgets 120,600 --points 6000 --out bench.json

A long reference fit (hours) can be run once, on its own, and reused: ``--reference-log`` reads
its records instead of running it; with ``--reference-python`` a short timing run restates its
seconds as step x (seconds per step measured in this invocation), evaluations excluded:

  python ../shared/reference/eulerflow_torch.py REC --points 3000 --steps 5000 --eval-every 100 \\
      > ref_long.log
  python benchmarks/compare_reference.py --recording REC --points 3000 --reference-log ref_long.log \\
      --reference-python /tmp/ref/bin/python --variants grid --steps 250,1000 --budgets 60,300
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, HERE)
from bench_step import REFERENCE, reference_points  # noqa: E402

VARIANTS = {
    # the authors' objective and optimiser: Adam lr 8e-5 constant
    "faithful": dict(field="mlp"),
    # an improved schedule (an option): a larger learning rate with warm-up and cosine decay
    "fast": dict(field="mlp", lr=1e-3, lr_schedule="warmup-cosine", lr_warmup=50, lr_min=5e-5),
    # the sparse-grid field with the same objective and loop
    "grid": dict(field="grid"),
}


def gt_at_points(path, pixels):
    F, L = [], []
    for i, px in enumerate(pixels):
        flow = np.load(os.path.join(path, "gt", f"flow_{i:06d}.npy"))
        lab = np.load(os.path.join(path, "gt", f"label_{i:06d}.npy"))
        F.append(flow[px[:, 0], px[:, 1]].astype(np.float32))
        L.append(lab[px[:, 0], px[:, 1]])
    return F, L


def evaluate(field, units, P, F, N, dyn_thresh=0.002):
    """The reference's `evaluate`, restated over a taichi-flow field."""
    from taichi_flow.units import time_feature

    errs, spd = [], []
    for t in range(N - 1):
        pred = field.evaluate(units.to_model(P[t]), time_feature(t, N), +1.0) / units.scale
        gt = F[t]
        ok = np.isfinite(gt).all(1)
        errs.append(np.linalg.norm(pred[ok] - gt[ok], axis=1))
        spd.append(np.linalg.norm(gt[ok], axis=1))
    e, s = np.concatenate(errs), np.concatenate(spd)
    dyn = s >= dyn_thresh
    return {
        "epe": float(e.mean()),
        "epe_dynamic": float(e[dyn].mean()),
        "epe_static": float(e[~dyn].mean()),
        "rel_dynamic": float((e[dyn] / s[dyn]).mean()),
    }


def run_ours(P, pixels, F, variant, max_seconds, eval_every, depth, arch, seed=0, min_steps=0):
    from taichi_flow.engine import runtime
    from taichi_flow.fitting.loop import FitConfig, fit
    from capture.sequence import Sequence
    from taichi_flow.units import Units

    runtime.init(arch, 32)
    N = len(P)
    seq = Sequence(points=P, times=np.arange(N) / 15.0, pixels=pixels)
    units = Units(scale=35.0)
    # runs until both min_steps and max_seconds are covered; a decaying schedule spans min_steps
    cfg = FitConfig(
        preset="tabletop",
        depth=depth,
        arch=arch,
        seed=seed,
        progress=False,
        epochs=10**6,
        patience=10**6,
        schedule_steps=max(min_steps, 1),
        **VARIANTS[variant],
    )
    log = []

    def cb(step, field, info):
        if step % eval_every == 0:
            log.append(
                dict(
                    step=step, seconds=time.perf_counter() - start, cost=info["cost"], **evaluate(field, units, P, F, N)
                )
            )
            print(json.dumps({"ours": variant, **log[-1]}), flush=True)
        return step >= min_steps and time.perf_counter() - start >= (max_seconds or 0)

    from taichi_flow.engine.fields import make_field

    init = make_field(cfg.field_config(), seed=seed, frames=[units.to_model(p) for p in P])
    log.append(dict(step=0, seconds=0.0, **evaluate(init, units, P, F, N)))
    # compile the kernels first (Taichi JIT; cached on disk afterwards): timed separately
    t_c = time.perf_counter()
    fit(
        seq,
        FitConfig(
            preset="tabletop", depth=depth, arch=arch, seed=seed, progress=False, max_steps=1, **VARIANTS[variant]
        ),
    )
    log[0]["compile_seconds"] = time.perf_counter() - t_c
    start = time.perf_counter()
    res = fit(seq, cfg, callback=cb)
    if log[-1]["step"] != res.steps:
        log.append(dict(step=res.steps, seconds=time.perf_counter() - start, **evaluate(res.field, units, P, F, N)))
    return log


def run_reference(python, rec, points, max_steps, eval_every, depth):
    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "ref.json")
        subprocess.run(
            [
                python,
                REFERENCE,
                rec,
                "--points",
                str(points),
                "--steps",
                str(max_steps),
                "--eval-every",
                str(eval_every),
                "--depth",
                str(depth),
                "--out",
                out,
            ],
            check=True,
            stdout=subprocess.DEVNULL,
        )
        return json.load(open(out))


def _bad_input(msg):
    print(f"compare_reference: {msg}", file=sys.stderr)
    sys.exit(2)


def load_reference_log(path):
    """The per-evaluation records of an earlier reference run: its --out file (a JSON list) or
    its stdout (one JSON object per line; a run stopped early still has its lines)."""
    try:
        text = open(path).read()
    except OSError as e:
        _bad_input(f"cannot read --reference-log {path}: {e.strerror}")
    try:
        log = json.loads(text)
    except json.JSONDecodeError:
        try:
            log = [json.loads(line) for line in text.splitlines() if line.strip().startswith("{")]
        except json.JSONDecodeError as e:
            _bad_input(f"{path} is neither a JSON list nor JSON lines: {e}")
    if (
        not isinstance(log, list)
        or not log
        or not all(isinstance(r, dict) and "step" in r and "epe_dynamic" in r for r in log)
    ):
        _bad_input(f"{path} holds no reference records (step, epe_dynamic, ...)")
    return log


def at_step(log, s):
    c = [r for r in log if r["step"] <= s]
    return c[-1] if c and c[-1]["step"] == s else None


def at_time(log, sec):
    c = [r for r in log if r["seconds"] <= sec]
    return c[-1] if c else None


def time_to(log, target):
    for r in log:
        if r["epe_dynamic"] <= target:
            return r["seconds"]
    return None


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recording", default=None, help="synthetic recording (default: render 10 frames 640x480)")
    ap.add_argument("--points", type=int, default=6000)
    ap.add_argument("--steps", default="250,1000", help="comma-separated step counts to compare at")
    ap.add_argument("--budgets", default="120,600", help="comma-separated wall-clock budgets (s)")
    ap.add_argument("--eval-every", type=int, default=50)
    ap.add_argument("--depth", type=int, default=8)
    ap.add_argument("--arch", default="cpu")
    ap.add_argument("--variants", default="faithful,fast,grid")
    ap.add_argument("--reference-python", default=None, help="python of a venv with torch (omit: ours only)")
    ap.add_argument(
        "--reference-log",
        default=None,
        help="records of an earlier reference run on the same recording and points (e.g. a long "
        "fit, its --out file or stdout), used instead of running it here; with "
        "--reference-python, a short timing run here gives its seconds per step and the "
        "log's seconds are restated as step x that (the log may come from a loaded machine)",
    )
    ap.add_argument("--reference-timing-steps", type=int, default=100)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    steps = [int(s) for s in a.steps.split(",")]
    budgets = [float(s) for s in a.budgets.split(",")]
    rec = a.recording
    if rec is None:
        from capture import synthetic

        rec = synthetic.render(os.path.join(tempfile.mkdtemp(prefix="cmp-"), "rec"), frames=10, seed=0)
    P, pixels = reference_points(rec, a.points)
    F, _ = gt_at_points(rec, pixels)
    max_steps, max_seconds = max(steps), max(budgets)
    logs = {}
    ref_note = None
    if a.reference_log:
        logs["reference"] = load_reference_log(a.reference_log)
        if a.reference_python:
            timing = run_reference(
                a.reference_python, rec, a.points, a.reference_timing_steps, a.reference_timing_steps, a.depth
            )
            spt = timing[-1]["seconds"] / timing[-1]["step"]
            logs["reference"] = [
                {**r, "logged_seconds": r["seconds"], "seconds": r["step"] * spt} for r in logs["reference"]
            ]
            ref_note = (
                f"reference records from {a.reference_log}; seconds = step x {spt:.4f} s/step "
                f"(a {a.reference_timing_steps}-step timing run in this invocation)"
            )
        else:
            ref_note = f"reference records from {a.reference_log}; seconds as logged there"
    elif a.reference_python:
        logs["reference"] = run_reference(a.reference_python, rec, a.points, max_steps, a.eval_every, a.depth)
        ref_spt = logs["reference"][-1]["seconds"] / logs["reference"][-1]["step"]
        if max_seconds / ref_spt > max_steps:  # the reference must also cover the longest budget
            more = int(max_seconds / ref_spt) + a.eval_every
            logs["reference"] = run_reference(a.reference_python, rec, a.points, more, a.eval_every, a.depth)
    for v in a.variants.split(","):
        # each of ours runs until the larger of the step count and the budget is covered
        logs[v] = run_ours(P, pixels, F, v, max_seconds, a.eval_every, a.depth, a.arch, min_steps=max_steps)
    table = {"recording": rec, "points_per_frame": a.points, "frames": len(P), "depth": a.depth, "runs": {}}
    if ref_note:
        table["reference_note"] = ref_note
    target = min(r["epe_dynamic"] for r in logs["reference"]) if "reference" in logs else None
    for name, log in logs.items():
        last = log[-1]
        row = {"seconds_per_step": last["seconds"] / max(last["step"], 1), "steps_run": last["step"], "initial": log[0]}
        for s in steps:
            row[f"at_{s}_steps"] = at_step(log, s)
        for b in budgets:
            row[f"at_{int(b)}_s"] = at_time(log, b)
        if target is not None:
            row["seconds_to_reference_best"] = time_to(log, target)
        best = min(log, key=lambda r: r["epe_dynamic"])
        row["best_epe_dynamic"] = best["epe_dynamic"]
        row["best_at_step"] = best["step"]
        table["runs"][name] = row
    if target is not None:
        table["reference_best_epe_dynamic"] = target
        tr = table["runs"]["reference"]["seconds_to_reference_best"]
        for v in a.variants.split(","):
            to = table["runs"][v]["seconds_to_reference_best"]
            table["runs"][v]["speedup_to_reference_best"] = (tr / to) if to else None
    table["logs"] = logs
    print_table(table, steps, budgets)
    if a.out:
        json.dump(table, open(a.out, "w"), indent=1)


def print_table(t, steps, budgets):
    fmt = lambda r, k: "-" if r is None else f"{r[k] * 1000:.2f}" if k != "rel_dynamic" else f"{r[k]:.3f}"
    print(f"\n{t['frames']} frames, {t['points_per_frame']} points/frame, depth {t['depth']}")
    print(f"{'run':10s} {'s/step':>8s} " + " ".join(f"{'dyn/stat/rel @' + str(s):>26s}" for s in steps))
    for name, r in t["runs"].items():
        cells = [
            f"{fmt(r[f'at_{s}_steps'], 'epe_dynamic')}/{fmt(r[f'at_{s}_steps'], 'epe_static')}/"
            f"{fmt(r[f'at_{s}_steps'], 'rel_dynamic')}"
            for s in steps
        ]
        print(f"{name:10s} {r['seconds_per_step']:8.3f} " + " ".join(f"{c:>26s}" for c in cells))
    print(f"{'run':10s} " + " ".join(f"{'dyn/stat/rel @' + str(int(b)) + 's':>26s}" for b in budgets) + "  to ref best")
    for name, r in t["runs"].items():
        cells = [
            f"{fmt(r[f'at_{int(b)}_s'], 'epe_dynamic')}/{fmt(r[f'at_{int(b)}_s'], 'epe_static')}/"
            f"{fmt(r[f'at_{int(b)}_s'], 'rel_dynamic')}"
            for b in budgets
        ]
        tt = r.get("seconds_to_reference_best")
        print(f"{name:10s} " + " ".join(f"{c:>26s}" for c in cells) + f"  {'-' if tt is None else f'{tt:.0f} s'}")
    print("(EPE in mm; rel = mean EPE/|GT| on dynamic points)")
    if "reference_best_epe_dynamic" in t:
        print(
            f"reference best dynamic EPE {t['reference_best_epe_dynamic'] * 1000:.2f} mm at step "
            f"{t['runs']['reference']['best_at_step']}"
        )
    if t.get("reference_note"):
        print(t["reference_note"])


if __name__ == "__main__":
    main()
