#!/usr/bin/env python
"""What does the non-rigid guide (taichi_flow/fitting/guides/nonrigid.py) cost by itself? On
recordings prepared exactly as a plain fit prepares them (benchmarks/guide_check.py's
``prepared``; with colour, the appearance guide's guesses as its prior, as ``make_guide`` gives
them), the guide's process CPU seconds (user + sys) and wall seconds, each run in a fresh
process; with ``--against`` another checkout's guide too, the two alternated, and the largest
difference between their guesses (model units) and the fraction of weights that differ.
Figures only.

    python benchmarks/nonrigid_time.py --scenes garment-real-2f-s21,body-depth-5f-s31 \\
        [--against ../baseline-worktree] [--repeat 2]

A scene is a quality-suite name (benchmarks/quality_suite.py SCENES) or a recording's folder.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def prepare(name, cache, out):
    """The scene's fitted frames (model units), preset, scale and the guide before the non-rigid one."""
    sys.path.insert(0, ROOT)
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import guide_check as gc
    from taichi_flow.fitting import presets
    from taichi_flow.fitting.loop import make_guide

    _, _, seq, cfg, units, frames = gc.prepared(name, cache)
    kinds = presets.guide_parts(cfg.guide)
    if "nonrigid" not in kinds:
        raise SystemExit(f"{name}: the plain fit's guide is {cfg.guide!r}, without the non-rigid guide")
    i = list(kinds).index("nonrigid")
    prior = None
    if i > 0:
        prior, _ = make_guide(frames, cfg.preset, units.scale, kinds=kinds[:i], seq=seq, units=units)
    with open(out, "wb") as f:
        pickle.dump((frames, cfg.preset, units.scale, prior), f)
    return cfg.guide, [len(p) for p in frames]


def run(pkl, root, out):
    """One timed guide from ``root``'s checkout: prints a JSON line, saves its guesses to ``out``."""
    sys.path.insert(0, root)
    import numpy as np

    from taichi_flow.fitting.guides import nonrigid as ng

    with open(pkl, "rb") as f:
        frames, preset, scale, prior = pickle.load(f)
    o = ng.options_for(frames, preset, scale)
    rep: dict = {}
    c0, t0 = time.process_time(), time.perf_counter()
    g = ng.nonrigid_guide(frames, o, prior=prior, report=rep)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    np.savez(out, *g.forward, *g.backward, *g.wf, *g.wb)
    steps = sum(d["steps"] for d in rep["directions"])
    print(json.dumps({"cpu": cpu, "wall": wall, "steps": steps, "file": ng.__file__}))


def compare(a, b):
    import numpy as np

    x, y = np.load(a), np.load(b)
    n = len(x.files) // 4
    dflow = max(float(np.abs(x[k] - y[k]).max()) for k in x.files[: 2 * n])
    dw = max(float(np.mean(x[k] != y[k])) for k in x.files[2 * n :])
    return dflow, dw


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", default="garment-real-2f-s21,body-depth-5f-s31")
    ap.add_argument("--against", default=None, help="another checkout's root: its guide alternated with this one's")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--cache", default=os.path.join(tempfile.gettempdir(), "taichi-flow-quality"))
    ap.add_argument("--run", nargs=3, metavar=("PKL", "ROOT", "OUT"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.run:
        return run(*a.run)
    roots = [("this", ROOT)] + ([("against", os.path.abspath(a.against))] if a.against else [])
    print("| scene | guide | points | checkout | run | CPU s | wall s | steps | load (1 min) |")
    print("|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for name in a.scenes.split(","):
            pkl = os.path.join(tmp, "frames.pkl")
            guide, sizes = prepare(name, a.cache, pkl)
            for r in range(a.repeat):
                for label, root in roots:
                    load = os.getloadavg()[0]
                    res = subprocess.run(
                        [
                            sys.executable,
                            os.path.abspath(__file__),
                            "--run",
                            pkl,
                            root,
                            os.path.join(tmp, label + ".npz"),
                        ],
                        capture_output=True,
                        text=True,
                        check=True,
                    )
                    d = json.loads(res.stdout.strip().splitlines()[-1])
                    print(
                        f"| {os.path.basename(name.rstrip('/'))} | {guide} | {sizes} | {label} | {r + 1} "
                        f"| {d['cpu']:.2f} | {d['wall']:.2f} | {d['steps']} | {load:.2f} |",
                        flush=True,
                    )
            if len(roots) > 1:
                dflow, dw = compare(os.path.join(tmp, "this.npz"), os.path.join(tmp, "against.npz"))
                print(
                    f"|  {name}: guesses differ by at most {dflow:.3g} model units, weights at {dw:.3g} of the points |"
                )


if __name__ == "__main__":
    main()
