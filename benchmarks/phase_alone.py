#!/usr/bin/env python
"""What do the rigid guide and the warm start cost by themselves? On a recording prepared exactly
as a plain fit prepares it (the plain fit's preprocessing, point cap and units), one phase timed
alone: process CPU seconds (user + sys, every thread: the figure that survives a loaded machine)
and wall seconds.

- ``--phase rigid``: the rigid guide (``guides.rigid.rigid_guide`` with ``options_for``), each run
  in a fresh process; with ``--against CHECKOUT`` another checkout's guide too, the two
  alternated, and whether their guesses, weights and keep factors are equal to the bit.
- ``--phase warm``: the warm start (``engine.warm_start.regress_on_guide``) on the plain fit's
  field and guide, in one process: the grid field's solver (conjugate gradients to its plateau)
  and the 150 Adam steps it replaced (``--solvers cg,adam``), alternated; the first round
  compiles and is printed apart.

    python benchmarks/phase_alone.py --phase rigid --scenes REC[,REC...] [--against CHECKOUT] [--repeat 2]
    python benchmarks/phase_alone.py --phase warm --scenes REC[,REC...] [--repeat 2]

REC: a recording's folder (RGB-D, or point-cloud frames: LiDAR) or a quality-suite scene name
(benchmarks/quality_suite.py SCENES, rendered on first use under ``--cache``). Figures only.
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


def prepare(name, cache):
    """(seq, cfg, units, frames) of ``name`` as a plain fit prepares them."""
    sys.path.insert(0, ROOT)
    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import capture
    from taichi_flow.app import pipeline
    from taichi_flow.fitting import presets
    from taichi_flow.fitting.loop import FitConfig, cap_points, make_units, model_frames, resolve

    if os.path.isdir(name):
        is_rgbd = bool(getattr(capture.open(name), "is_rgbd", False))
        seq, _ = pipeline.open_input(name, **presets.auto_preprocess(is_rgbd))
    else:
        import guide_check as gc

        _, _, seq, cfg, units, frames = gc.prepared(name, cache)
        return seq, cfg, units, frames
    cfg = resolve(FitConfig(preset="auto", field="auto", progress=False), seq)
    s = cap_points(seq, cfg.points_cap, cfg.seed)
    units = make_units(s, cfg)
    return s, cfg, units, model_frames(s, units, cfg.use_poses)


def rigid_run(pkl, root, out):
    """One timed rigid guide from ``root``'s checkout: a JSON line; its guesses saved to ``out``."""
    sys.path.insert(0, root)
    import numpy as np

    from taichi_flow.fitting.guides import rigid

    with open(pkl, "rb") as f:
        _, cfg, units, frames = pickle.load(f)
    o = rigid.options_for(frames, cfg.preset, units.scale)
    c0, t0 = time.process_time(), time.perf_counter()
    g = rigid.rigid_guide(frames, o)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    keep = [np.asarray(k) for k in (g.kf or []) + (g.kb or [])]
    np.savez(out, *g.forward, *g.backward, *g.wf, *g.wb, *keep)
    print(json.dumps({"cpu": cpu, "wall": wall, "coverage": g.coverage(), "clusters": len(g.clusters)}))


def equal(a, b) -> bool:
    import numpy as np

    x, y = np.load(a), np.load(b)
    return x.files == y.files and all(np.array_equal(x[k], y[k]) for k in x.files)


def phase_rigid(a, tmp):
    roots = [("this", ROOT)] + ([("against", os.path.abspath(a.against))] if a.against else [])
    print("| recording | points per frame | checkout | run | CPU s | wall s | coverage | clusters | load (1 min) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name in a.scenes.split(","):
        pkl = os.path.join(tmp, "frames.pkl")
        seq, cfg, units, frames = prepare(name, a.cache)
        with open(pkl, "wb") as f:
            pickle.dump((None, cfg, units, frames), f)
        sizes = f"{len(frames)} x {int(sum(map(len, frames)) / len(frames))}"
        for r in range(a.repeat):
            for label, root in roots:
                load = os.getloadavg()[0]
                cmd = [sys.executable, os.path.abspath(__file__), "--rigid-run", pkl, root, os.path.join(tmp, label)]
                res = subprocess.run(cmd, capture_output=True, text=True, check=True)
                d = json.loads(res.stdout.strip().splitlines()[-1])
                print(
                    f"| {os.path.basename(name.rstrip('/'))} | {sizes} | {label} | {r + 1} | {d['cpu']:.2f} "
                    f"| {d['wall']:.2f} | {d['coverage']:.5f} | {d['clusters']} | {load:.2f} |",
                    flush=True,
                )
        if len(roots) > 1:
            same = equal(os.path.join(tmp, "this.npz"), os.path.join(tmp, "against.npz"))
            print(f"|  {name}: the two guides are {'equal to the bit' if same else 'DIFFERENT'} |")


def phase_warm(a):
    sys.path.insert(0, ROOT)
    from capture.preprocess import cap_indices
    from taichi_flow.engine import warm_start
    from taichi_flow.fitting import loop
    from taichi_flow.fitting import progress as _prog

    print("| recording | field | solver | round | iterations | CPU s | wall s | last cost | load (1 min) |")
    print("|---|---|---|---|---|---|---|---|---|")
    linear, runtime = warm_start.is_linear, None
    for name in a.scenes.split(","):
        seq, cfg, units, frames = prepare(name, a.cache)
        ph = _prog.Phases(False)
        cfg = loop._resolve_for_fit(cfg, seq, ph)
        runtime = runtime or loop._init_runtime(cfg)
        field = loop._build_field(cfg, seq, units, frames)
        guide, _, frames, seq = loop._guide_and_warm_start(cfg, seq, units, field, frames, ph, regress=False)
        idx = [cap_indices(len(p), warm_start.points_per_frame(len(frames)), 0, t) for t, p in enumerate(frames)]
        for r in range(a.repeat + 1):
            for solver in a.solvers.split(","):
                warm_start.is_linear = linear if solver == "cg" else (lambda f: False)
                field = loop._build_field(cfg, seq, units, frames)
                load = os.getloadavg()[0]
                c0, t0 = time.process_time(), time.perf_counter()
                res = warm_start.regress_on_guide(
                    field, frames, guide, indices=idx, lr=cfg.lr, frame_positions=units.frame_positions
                )
                wall, cpu = time.perf_counter() - t0, time.process_time() - c0
                print(
                    f"| {os.path.basename(name.rstrip('/'))} | {cfg.field} | {res.get('solver', solver)} "
                    f"| {'compile' if r == 0 else r} | {res['steps']} | {cpu:.2f} | {wall:.2f} "
                    f"| {res['cost_last']:.6g} | {load:.2f} |",
                    flush=True,
                )
        warm_start.is_linear = linear


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--phase", choices=("rigid", "warm"), required=False)
    ap.add_argument("--scenes", default="tabletop-s5")
    ap.add_argument("--against", default=None, help="rigid: another checkout's root, alternated with this one")
    ap.add_argument("--solvers", default="cg,adam", help="warm: the solvers alternated (cg: the grid field's)")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--cache", default=os.path.join(tempfile.gettempdir(), "taichi-flow-quality"))
    ap.add_argument("--rigid-run", nargs=3, metavar=("PKL", "ROOT", "OUT"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.rigid_run:
        return rigid_run(*a.rigid_run)
    if a.phase is None:
        ap.error("--phase rigid or --phase warm")
    if a.phase == "warm":
        return phase_warm(a)
    with tempfile.TemporaryDirectory() as tmp:
        phase_rigid(a, tmp)


if __name__ == "__main__":
    main()
