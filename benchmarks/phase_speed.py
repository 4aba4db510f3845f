#!/usr/bin/env python
"""Before/after figures for the cuts of a plain fit's big phases, each A and B timed interleaved
in one run (the machine may be shared: medians over repetitions).

    python benchmarks/phase_speed.py cache --reps 3 --work /tmp/phase_speed
    python benchmarks/phase_speed.py appearance --reps 5 --work /tmp/phase_speed
    python benchmarks/phase_speed.py warmstart --reps 2 --steps 150,75 --work /tmp/phase_speed

``cache``: a first plain ``fit`` in a fresh Taichi offline cache (TI_OFFLINE_CACHE_FILE_PATH) as
a new machine has it, against the same fit after ``make warm-cache`` (what ``make setup`` runs)
filled a fresh cache (each fit in a cache of its own): its phases from history.json (compile + first step, warm start, guide) and
the whole command, on a 5-frame 640x480 synthetic tabletop (--max-steps 3) and a 2-frame
20k-point point-cloud pair (the LiDAR preset, --max-steps 3).

``appearance``: the appearance guide (capture/appearance.py) on a rendered garment pair and a
6-frame tabletop (``--scenes``; also the 30-frame tabletop): seconds per frame pair of ``Builder`` with ``workers=1`` (one pair after the
other) and the default (pairs over the cores), and the guesses' EPE against the ground truth
flow at the fitted points (benchmarks/guide_check.py's scoring, guessed points alone).

``warmstart``: the plain fit of a 6-frame 640x480 tabletop (or ``--scene garment-2f``) with the warm start's regression at
``--steps`` lengths (default 150, today's, and 75): warm-start seconds, the fit's EPE.
Figures only.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.join(ROOT, ".venv", "bin")
sys.path.insert(0, ROOT)


def _run(cmd, env=None, check=True):
    t0 = time.perf_counter()
    r = subprocess.run(cmd, env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    if check and r.returncode:
        raise SystemExit(f"{' '.join(map(str, cmd))} failed ({r.returncode}):\n{r.stdout[-2000:]}")
    return time.perf_counter() - t0, r.stdout


def _lidar_pair(path, n=20000, seed=0):
    os.makedirs(path)
    r = np.random.default_rng(seed)
    for t in range(2):
        g = np.c_[r.uniform(-20, 20, (n * 3 // 4, 2)), r.normal(0, 0.02, n * 3 // 4)]
        box = r.uniform(-1, 1, (n - len(g), 3)) * [2, 1, 0.75] + [0.9 * t, 0, 1]
        np.save(os.path.join(path, f"{t:06d}.npy"), np.r_[g, box].astype(np.float32))


def cache(args):
    work = args.work
    os.makedirs(work, exist_ok=True)
    recs = {"tabletop-5f-640x480": os.path.join(work, "tabletop5"), "lidar-pair-20k": os.path.join(work, "lidar20k")}
    if not os.path.isdir(recs["tabletop-5f-640x480"]):
        _run([os.path.join(BIN, "taichi-flow"), "-q", "synth", recs["tabletop-5f-640x480"], "--frames", "5"])
    if not os.path.isdir(recs["lidar-pair-20k"]):
        _lidar_pair(recs["lidar-pair-20k"])
    rows = {}
    for rep in range(args.reps):
        for mode in ("cold", "warmed") if rep % 2 == 0 else ("warmed", "cold"):
            for name, rec in recs.items():  # each fit in a cache of its own: no fit warms another's
                cdir = os.path.join(work, f"cache-{mode}-{rep}")
                shutil.rmtree(cdir, ignore_errors=True)
                env = dict(os.environ, TI_OFFLINE_CACHE_FILE_PATH=cdir)
                if mode == "warmed":
                    s, out = _run(["make", "-s", "warm-cache"], env=env)
                    if "warning" in out:
                        raise SystemExit(out)
                    rows.setdefault(("warm-cache", "make warm-cache"), []).append({"whole": s})
                run = os.path.join(work, "run")
                shutil.rmtree(run, ignore_errors=True)
                s, _ = _run(
                    [os.path.join(BIN, "taichi-flow"), "-q", "fit", rec, "--out", run, "--max-steps", "3", "--no-rrd"],
                    env=env,
                )
                ph = json.load(open(os.path.join(run, "history.json")))["phases"]
                rows.setdefault((name, mode), []).append(
                    {
                        "whole": s,
                        "first_step": ph.get("first_step", 0.0),
                        "warm_start": ph.get("warm_start", 0.0),
                        "guide": ph.get("guide", 0.0),
                    }
                )
                shutil.rmtree(cdir, ignore_errors=True)
            print(f"rep {rep} {mode} done", flush=True)
    print(f"\nmedians of {args.reps} (seconds; each rep: cold and warmed interleaved)")
    print("| recording | cache | whole command | compile + first step | warm start | guide |")
    print("|---|---|---|---|---|---|")
    for (name, mode), rs in rows.items():
        med = {k: statistics.median(r[k] for r in rs) for k in rs[0]}
        print(
            f"| {name} | {mode} | {med['whole']:.1f} | {med.get('first_step', float('nan')):.1f} | "
            f"{med.get('warm_start', float('nan')):.1f} | {med.get('guide', float('nan')):.1f} |"
        )
    print("raw:", json.dumps({f"{a}/{b}": v for (a, b), v in rows.items()}))


def appearance(args):
    from capture.appearance import AppearanceOptions
    import capture
    from taichi_flow.fitting import presets

    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import guide_check as gc

    work = args.work
    os.makedirs(work, exist_ok=True)
    scenes = {"garment-2f": ["--scene", "garment"], "tabletop-6f": ["--frames", "6"], "tabletop-30f": []}
    rows = {}
    for name in args.scenes.split(","):
        opts = scenes[name]
        path = os.path.join(work, name)
        if not os.path.isdir(path):
            _run([os.path.join(BIN, "taichi-flow"), "-q", "synth", path, *opts])
        for rep in range(args.reps):
            for workers in (1, None) if rep % 2 == 0 else (None, 1):
                aopts = AppearanceOptions(workers=workers) if workers is not None else AppearanceOptions()
                t0 = time.perf_counter()
                # as a plain fit reads an RGB-D recording (pipeline.open_input: auto preprocessing, the
                # tabletop preset's cap of 6,000 points per frame), with these guide options
                seq = capture.open(path).to_sequence(
                    seed=0,
                    max_points=presets.get("tabletop").max_points,
                    appearance=aopts,
                    **presets.auto_preprocess(True),
                )
                whole = time.perf_counter() - t0
                app = seq.meta["appearance"]
                gts = gc.gt_forward(path, {}, seq)[0]
                gtf = np.concatenate(gts)
                guess = np.concatenate(seq.point_data["guide_fw"][:-1])
                w = np.concatenate(seq.point_data["guide_fw_w"][:-1])
                ok = np.isfinite(gtf).all(1)
                e = np.linalg.norm(guess[ok] - gtf[ok], axis=1)
                w = w[ok]
                key = (name, "serial (workers=1)" if workers == 1 else "pairs over the cores (default)")
                rows.setdefault(key, []).append(
                    {
                        "read": whole,
                        "guide": app["seconds"],
                        "pairs": app["pairs"],
                        "epe_guessed": float(e[w > 0].mean()),
                        "coverage": float((w > 0).mean()),
                    }
                )
    print(f"\nmedians of {args.reps} (seconds; serial and parallel interleaved), os.cpu_count() = {os.cpu_count()}")
    print(
        "| recording | appearance guide | pairs | guide s (wall) | s per pair | read + preprocess s | EPE of guessed points mm | coverage |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for (name, how), rs in rows.items():
        med = {k: statistics.median(r[k] for r in rs) for k in rs[0]}
        print(
            f"| {name} | {how} | {int(med['pairs'])} | {med['guide']:.2f} | {med['guide'] / max(med['pairs'], 1):.2f} | "
            f"{med['read']:.2f} | {1000 * med['epe_guessed']:.2f} | {100 * med['coverage']:.1f} % |"
        )
    print("raw:", json.dumps({f"{a}/{b}": v for (a, b), v in rows.items()}))


_PATCHED_FIT = """import functools, sys
import taichi_flow.engine.warm_start as w
w.regress_on_guide = functools.partial(w.regress_on_guide, steps=int(sys.argv[1]))
from taichi_flow.app.cli import main
sys.exit(main(sys.argv[2:]))
"""


def warmstart(args):
    """The plain fit with the warm start's regression cut to fewer steps (engine/warm_start.py
    STEPS), interleaved with today's: its seconds, and the converged fit's EPE."""
    work = args.work
    os.makedirs(work, exist_ok=True)
    scenes = {"tabletop-6f": ["--frames", "6"], "garment-2f": ["--scene", "garment"]}
    path = os.path.join(work, args.scene)
    if not os.path.isdir(path):
        _run([os.path.join(BIN, "taichi-flow"), "-q", "synth", path, *scenes[args.scene]])
    steps = [int(x) for x in args.steps.split(",")]
    rows = {}
    for rep in range(args.reps):
        for n in steps if rep % 2 == 0 else steps[::-1]:
            run = os.path.join(work, f"ws-run-{args.scene}")
            shutil.rmtree(run, ignore_errors=True)
            s, _ = _run(
                [os.path.join(BIN, "python"), "-c", _PATCHED_FIT, str(n), "-q", "fit", path, "--out", run, "--no-rrd"]
            )
            h = json.load(open(os.path.join(run, "history.json")))
            m = json.load(open(os.path.join(run, "metrics.json")))["flow"]
            ws = h["guide"]["warm_start"]
            rows.setdefault(n, []).append(
                {
                    "whole": s,
                    "warm_start": h["phases"]["warm_start"],
                    "steps": h["phases"]["steps"]["count"],
                    "ws_cost": ws["cost_last"],
                    "epe": m["epe"],
                    "epe_dynamic": m["epe_dynamic"],
                }
            )
            print(n, rows[n][-1], flush=True)
    print(f"\nmedians of {args.reps} (plain fit of {path}, each warm-start length interleaved)")
    print(
        "| warm-start steps | warm start s | whole command s | fit steps | regression's last cost | EPE mm | dynamic EPE mm |"
    )
    print("|---|---|---|---|---|---|---|")
    for n, rs in rows.items():
        med = {k: statistics.median(r[k] for r in rs) for k in rs[0]}
        print(
            f"| {n} | {med['warm_start']:.1f} | {med['whole']:.1f} | {med['steps']:.0f} | {med['ws_cost']:.4g} | "
            f"{1000 * med['epe']:.2f} | {1000 * med['epe_dynamic']:.2f} |"
        )
    print("raw:", json.dumps(rows))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("what", choices=("cache", "appearance", "warmstart"))
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--work", default="/tmp/phase_speed")
    ap.add_argument("--steps", default="150,75", help="warmstart: the regression's step counts compared")
    ap.add_argument(
        "--scenes", default="garment-2f,tabletop-6f", help="appearance: of garment-2f, tabletop-6f, tabletop-30f"
    )
    ap.add_argument(
        "--scene", default="tabletop-6f", choices=("tabletop-6f", "garment-2f"), help="warmstart: the recording"
    )
    args = ap.parse_args()
    {"cache": cache, "appearance": appearance, "warmstart": warmstart}[args.what](args)


if __name__ == "__main__":
    main()
