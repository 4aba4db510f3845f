#!/usr/bin/env python
"""How good is the rigid guide (taichi_flow/rigid_guide.py) by itself? EPE of the guessed forward
flow at the fitted points (points without a guess count as zero flow) against ground truth, on
the quality suite's scenes, prepared exactly as a plain fit prepares them (auto preprocessing,
the preset's cap). Figures only.

    python benchmarks/guide_check.py --scenes fast-small-s1,garment-s2,av2-pair [--opt KEY=VALUE]

Ablations: ``--opt relay=false`` (no second pass with priors), ``--opt cycle=false``,
``--opt split=false``, ``--opt plane=true`` (point-to-plane refinement).

Each line names the scene's split in quality_suite.SCENES ([tune] / [report]). The guide's
options were chosen on fast-small-s1, garment-s2, tabletop-s0 and av2-pair (the only LiDAR pair
with labels); tabletop-s5, garment-s7, fast-small-s6, noisy-holes-s8 and pan-s9 are held out.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
import quality_suite as qs  # noqa: E402


def prepared(name, cache):
    from taichi_flow import pipeline, presets
    from taichi_flow.engine.fit_loop import FitConfig, cap_points, make_units, model_frames, resolve
    if os.path.isdir(name):  # a rendered recording's folder (gt/ beside it)
        split, opts, path = "path", {}, name
    else:
        split, opts = qs.SCENES[name]
        real = isinstance(opts, str)
        path = os.path.join(qs.SHARED, "data", opts) if real else qs.render_scene(name, cache)
    is_rgbd = opts != "av2_pair"
    seq, rec = pipeline.open_input(path, **presets.auto_preprocess(is_rgbd))
    cfg = resolve(FitConfig(preset="auto", field="auto", progress=False), seq)
    s = cap_points(seq, cfg.points_cap, cfg.seed)
    units = make_units(s, cfg)
    return path, opts, s, cfg, units, model_frames(s, units, cfg.use_poses)


def gt_forward(path, opts, seq):
    """GT forward flow (N_0.., 3) metres at the fitted points of frames 0..T-2, labels, names."""
    if opts == "av2_pair":
        from capture.argoverse import load_av2_labels
        from taichi_flow.av2_metrics import rigid_transform
        labels = load_av2_labels(path if os.path.isdir(os.path.join(path, "sensors")) else
                                 os.path.join(path, [d for d in os.listdir(path)
                                                     if os.path.isdir(os.path.join(path, d, "sensors"))][0]))
        keep = seq.point_data["keep_index"][0]
        p0 = np.asarray(labels["points0"], np.float64)[keep]
        gt = np.asarray(labels["flow"], np.float64)[keep]
        E = np.asarray(seq.meta["ego_to_common"], np.float64)
        c0 = rigid_transform(E[0], p0)
        c1 = rigid_transform(E[1], p0 + gt)
        ok = np.asarray(labels["valid"], bool)[keep]
        lab = np.where(np.asarray(labels["dynamic"], bool)[keep], 1, 0)
        flow = c1 - c0
        flow[~ok] = np.nan
        return [flow], [lab], {"1": "dynamic"}, 0.05
    gts, labs = [], []
    for i in range(len(seq) - 1):
        px = seq.pixels[i]
        gts.append(np.load(os.path.join(path, "gt", f"flow_{i:06d}.npy"))[px[:, 0], px[:, 1]])
        labs.append(np.load(os.path.join(path, "gt", f"label_{i:06d}.npy"))[px[:, 0], px[:, 1]])
    names = json.load(open(os.path.join(path, "gt", "objects.json")))["names"]
    return gts, labs, names, 0.002


def main():
    from taichi_flow import rigid_guide
    p = argparse.ArgumentParser()
    p.add_argument("--scenes", default="fast-small-s1,garment-s2,tabletop-s0,av2-pair")
    p.add_argument("--opt", action="append", default=[], metavar="KEY=VALUE", help="guide options (metres)")
    p.add_argument("--cache", default=os.path.join("/tmp", "taichi-flow-quality"))
    a = p.parse_args()
    over = {k: json.loads(v) for k, _, v in (kv.partition("=") for kv in a.opt)}
    for name in a.scenes.split(","):
        path, opts, seq, cfg, units, frames = prepared(name, a.cache)
        o = rigid_guide.options_for(frames, cfg.preset, units.scale, **over)
        t0 = time.perf_counter()
        g = rigid_guide.rigid_guide(frames, o)
        sec = time.perf_counter() - t0
        gts, labs, names, dyn_thr = gt_forward(path, opts, seq)
        errs, speed, lab = [], [], []
        for i, gt in enumerate(gts):
            pred = g.forward[i] / units.scale * (g.wf[i][:, None] > 0)
            errs.append(np.linalg.norm(pred - gt, axis=1))
            speed.append(np.linalg.norm(gt, axis=1))
            lab.append(labs[i])
        e, s, l = map(np.concatenate, (errs, speed, lab))
        ok = np.isfinite(e)
        dyn, st = ok & (s >= dyn_thr), ok & (s < dyn_thr)
        zero_dyn = s[dyn].mean()
        unit, mul = ("m", 1.0) if opts == "av2_pair" else ("mm", 1000.0)
        per = " ".join(f"{n} {e[ok & (l == int(k)) & (s >= dyn_thr)].mean() * mul:.1f}"
                       for k, n in names.items() if (ok & (l == int(k)) & (s >= dyn_thr)).any())
        print(f"{name:16} [{qs.SCENES[name][0] if name in qs.SCENES else 'path'}] guide EPE dyn {e[dyn].mean() * mul:.3f} "
              f"st {e[st].mean() * mul:.3f} {unit} "
              f"(zero flow dyn {zero_dyn * mul:.3f}) coverage {g.coverage():.2f} moving {g.moving_fraction():.2f} "
              f"clusters {len(g.clusters)} {sec:.1f}s | {per} | eps {o.eps:.3f} corr {o.corr:.3f} snap {o.snap:.3f} "
              f"min_cluster {o.min_cluster} (model units)",
              flush=True)


if __name__ == "__main__":
    main()
