#!/usr/bin/env python
"""What do the guides and the warm start cost by themselves? On a recording prepared exactly as a
plain fit prepares it (the plain fit's preprocessing, point cap and units), one phase timed alone:
process CPU seconds (user + sys, every thread: the figure that survives a loaded machine) and
wall seconds.

- ``--phase rigid``: the rigid guide (``guides.rigid.rigid_guide`` with ``options_for``);
- ``--phase nonrigid``: the non-rigid guide (``guides.nonrigid.nonrigid_guide`` with
  ``options_for``; with colour, the guides before it in the plain fit's choice, the appearance
  guide's guesses, as its prior, as ``make_guide`` gives them);
  each run in a fresh process; with ``--against CHECKOUT`` another checkout's guide too, the two
  alternated, and how far their guesses differ (equal to the bit, or the largest difference in
  model units and the fraction of weights that differ);
- ``--phase warm``: the warm start (``engine.warm_start.regress_on_guide``) on the plain fit's
  field and guide, in one process: the grid field's solver (conjugate gradients to its plateau)
  and the 150 Adam steps it replaced (``--solvers cg,adam``), alternated; the first round
  compiles and is printed apart.

    python benchmarks/phase_alone.py --phase rigid|nonrigid --scenes REC[,REC...] [--against CHECKOUT] [--repeat 2]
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


def guide_inputs(kind, name, cache):
    """What a ``kind`` guide run needs, pickled for the fresh process: (frames, preset, scale,
    prior), and a label of the recording (frames x mean points, the plain fit's guide)."""
    from taichi_flow.fitting import presets
    from taichi_flow.fitting.loop import make_guide

    seq, cfg, units, frames = prepare(name, cache)
    prior = None
    if kind == "nonrigid":
        kinds = presets.guide_parts(cfg.guide)
        if "nonrigid" not in kinds:
            raise SystemExit(f"{name}: the plain fit's guide is {cfg.guide!r}, without the non-rigid guide")
        i = list(kinds).index("nonrigid")
        if i > 0:
            prior, _ = make_guide(frames, cfg.preset, units.scale, kinds=kinds[:i], seq=seq, units=units)
    label = f"{len(frames)} x {int(sum(map(len, frames)) / len(frames))}, {cfg.guide}"
    return (frames, cfg.preset, units.scale, prior), label


def guide_run(kind, pkl, root, out):
    """One timed ``kind`` guide from ``root``'s checkout: a JSON line; its guesses, weights (and
    keep factors) saved to ``out``."""
    sys.path.insert(0, root)
    import numpy as np

    with open(pkl, "rb") as f:
        frames, preset, scale, prior = pickle.load(f)
    if kind == "rigid":
        from taichi_flow.fitting.guides import rigid as mod
    else:
        from taichi_flow.fitting.guides import nonrigid as mod
    o = mod.options_for(frames, preset, scale)
    rep: dict = {}
    c0, t0 = time.process_time(), time.perf_counter()
    g = mod.rigid_guide(frames, o) if kind == "rigid" else mod.nonrigid_guide(frames, o, prior=prior, report=rep)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    keep = [np.asarray(k) for k in (g.kf or []) + (g.kb or [])]
    np.savez(out, *g.forward, *g.backward, *g.wf, *g.wb, *keep)
    what = (
        f"coverage {g.coverage():.5f}, {len(g.clusters)} clusters"
        if kind == "rigid"
        else f"{sum(d['steps'] for d in rep['directions'])} Gauss-Newton steps"
    )
    print(json.dumps({"cpu": cpu, "wall": wall, "what": what}))


def compare(a, b, frames: int) -> str:
    """How two saved guides differ: equal to the bit, or the largest guess difference (model
    units) and the fraction of weights that differ."""
    import numpy as np

    x, y = np.load(a), np.load(b)
    if x.files == y.files and all(np.array_equal(x[k], y[k]) for k in x.files):
        return "equal to the bit"
    n = 2 * frames  # forward, backward; then wf, wb
    k = [f"arr_{i}" for i in range(4 * frames)]
    dflow = max(float(np.abs(x[f] - y[f]).max()) for f in k[:n])
    dw = max(float(np.mean(x[f] != y[f])) for f in k[n:])
    return f"guesses differ by at most {dflow:.3g} model units, weights at {dw:.3g} of the points"


def phase_guide(a, tmp):
    roots = [("this", ROOT)] + ([("against", os.path.abspath(a.against))] if a.against else [])
    print("| recording | frames x points, guide | checkout | run | CPU s | wall s | result | load (1 min) |")
    print("|---|---|---|---|---|---|---|---|")
    for name in a.scenes.split(","):
        pkl = os.path.join(tmp, "frames.pkl")
        inputs, label = guide_inputs(a.phase, name, a.cache)
        with open(pkl, "wb") as f:
            pickle.dump(inputs, f)
        for r in range(a.repeat):
            for tag, root in roots:
                load = os.getloadavg()[0]
                cmd = [
                    sys.executable,
                    os.path.abspath(__file__),
                    "--guide-run",
                    a.phase,
                    pkl,
                    root,
                    os.path.join(tmp, tag),
                ]
                res = subprocess.run(cmd, capture_output=True, text=True, check=True)
                d = json.loads(res.stdout.strip().splitlines()[-1])
                print(
                    f"| {os.path.basename(name.rstrip('/'))} | {label} | {tag} | {r + 1} | {d['cpu']:.2f} "
                    f"| {d['wall']:.2f} | {d['what']} | {load:.2f} |",
                    flush=True,
                )
        if len(roots) > 1:
            diff = compare(os.path.join(tmp, "this.npz"), os.path.join(tmp, "against.npz"), len(inputs[0]))
            print(f"|  {name}: the two guides: {diff} |")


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
    ap.add_argument("--phase", choices=("rigid", "nonrigid", "warm"), required=False)
    ap.add_argument("--scenes", default="tabletop-s5")
    ap.add_argument("--against", default=None, help="a guide: another checkout's root, alternated with this one")
    ap.add_argument("--solvers", default="cg,adam", help="warm: the solvers alternated (cg: the grid field's)")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--cache", default=os.path.join(tempfile.gettempdir(), "taichi-flow-quality"))
    ap.add_argument("--guide-run", nargs=4, metavar=("KIND", "PKL", "ROOT", "OUT"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.guide_run:
        return guide_run(*a.guide_run)
    if a.phase is None:
        ap.error("--phase rigid, nonrigid or warm")
    if a.phase == "warm":
        return phase_warm(a)
    with tempfile.TemporaryDirectory() as tmp:
        phase_guide(a, tmp)


if __name__ == "__main__":
    main()
