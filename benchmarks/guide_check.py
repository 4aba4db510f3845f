#!/usr/bin/env python
"""How good is a guide by itself (the rigid guide, taichi_flow/fitting/guides/rigid.py; the appearance
guide, capture/appearance.py; or both, fit_loop.make_guide)? EPE of the guessed forward flow at
the fitted points (points without a guess count as zero flow; and at the guessed points alone)
against ground truth, on the quality suite's scenes, prepared exactly as a plain fit prepares
them (auto preprocessing, the preset's cap). With ``--fit``, the plain fit with that guide too,
scored at the same points (the fit must add to its guide, never undo it). A folder without
ground truth gets the guide's coverage and guess magnitudes, never a score. Figures only.

    python benchmarks/guide_check.py --scenes fast-small-s1,garment-s2,av2-pair [--opt KEY=VALUE]
    python benchmarks/guide_check.py --scenes garment-2f-s12 --guide rigid+appearance --fit
    python benchmarks/guide_check.py --scenes lidar-static-s0,lidar-static-s1   # lidar_static.py's pairs
    python benchmarks/guide_check.py --scenes lidar-static-mixed-s2   # its --fleet mixed

Ablations: ``--opt relay=false`` (no second pass with priors), ``--opt cycle=false``,
``--opt split=false``, ``--opt relay_split=0`` (no split where a relayed prior disagrees),
``--opt plane=true`` (point-to-plane refinement).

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
    from taichi_flow.app import pipeline
    from taichi_flow.fitting import presets
    from taichi_flow.fitting.loop import FitConfig, cap_points, make_units, model_frames, resolve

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
        from capture.readers.argoverse import load_av2_labels
        from taichi_flow.scoring.av2 import rigid_transform

        labels = load_av2_labels(
            path
            if os.path.isdir(os.path.join(path, "sensors"))
            else os.path.join(path, [d for d in os.listdir(path) if os.path.isdir(os.path.join(path, d, "sensors"))][0])
        )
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


def guide_of(kind, seq, cfg, units, frames, over):
    """The guide ``kind`` (a FitConfig.guide value) of the prepared frames, its seconds and a label."""
    from taichi_flow.fitting.guides import rigid as rigid_guide
    from taichi_flow.fitting.loop import make_guide

    t0 = time.perf_counter()
    if kind == "rigid":  # the rigid guide with --opt overrides
        o = rigid_guide.options_for(frames, cfg.preset, units.scale, **over)
        g = rigid_guide.rigid_guide(frames, o)
        label = (
            f"clusters {len(g.clusters)} | eps {o.eps:.3f} corr {o.corr:.3f} snap {o.snap:.3f} "
            f"min_cluster {o.min_cluster} (model units)"
        )
        return g, time.perf_counter() - t0, label
    from taichi_flow.fitting import presets

    g, info = make_guide(frames, cfg.preset, units.scale, kinds=presets.guide_parts(kind), seq=seq, units=units)
    app = seq.meta.get("appearance") or {}
    label = " ".join(f"{k} cov {info[k]['coverage']:.2f} {info[k]['seconds']:.1f}s" for k in info["guides"])
    if app:
        label += f" | colour flow while reading {app['seconds']:.1f}s ({app['preset']})"
    return g, time.perf_counter() - t0, label


def fitted_forward(seq, cfg, kind):
    """A plain fit of seq with guide ``kind``: per frame t < T-1 the fitted forward flow (N_t, 3)
    metres at the same fitted points, and the fit's seconds."""
    from dataclasses import replace
    from taichi_flow.fitting.loop import fit
    from taichi_flow.units import time_feature

    t0 = time.perf_counter()
    res = fit(seq, replace(cfg, guide=kind, progress=False))
    sec = time.perf_counter() - t0
    T = len(res.sequence)
    out = [
        res.field.evaluate(
            res.units.to_model(res.sequence.points[i]), time_feature(i, T, res.units.frame_positions), +1.0
        )
        / res.units.scale
        for i in range(T - 1)
    ]
    return out, sec, res


def lidar_static_line(name, kind, over):
    """The guide alone on benchmarks/lidar_static.py's pair (``lidar-static-sN``: seed N;
    ``lidar-static-mixed-sN``: its ``--fleet mixed``), capped as a plain fit caps it: static EPE,
    dynamic EPE and AccR of the guessed forward flow, and each mover's EPE."""
    import lidar_static

    from taichi_flow.fitting.loop import FitConfig, cap_points, make_units, model_frames, resolve

    fleet = "mixed" if name.startswith("lidar-static-mixed-") else "cars"
    seq, gt, dyn, info = lidar_static.build(int(name.rsplit("-s", 1)[1]), fleet=fleet)
    seq.point_data["truth_index"] = [np.arange(n) for n in seq.num_points]
    cfg = resolve(FitConfig(progress=False, arch="cpu"), seq)
    s = cap_points(seq, cfg.points_cap, cfg.seed)
    units = make_units(s, cfg)
    g, sec, label = guide_of(kind, s, cfg, units, model_frames(s, units, cfg.use_poses), over)
    k = s.point_data["truth_index"][0]
    sub = {**info, "mover_index": info["mover_index"][k]}
    r = lidar_static.score(g.forward[0] / units.scale * (g.wf[0] > 0)[:, None], gt[k], dyn[k], sub)
    movers = " ".join(f"{m['kind']}@{m['range_m']:.0f}m/{m['speed']:.2f} {m['epe']:.3f}" for m in r.get("movers", []))
    return (
        f"{name:16} [{'tune' if name.endswith('-s0') else 'report'}] {kind} guide static EPE "
        f"{r['static_epe'] * 100:.2f} cm, dynamic EPE {r['dynamic_epe']:.3f} m, AccR {r['dynamic_acc_r']:.3f}, "
        f"static moving {r['static_moving_frac']:.3f}; coverage {g.coverage():.2f} {sec:.1f}s | "
        f"movers (kind@range/speed m per frame EPE m): {movers} | {label}"
    )


def main():
    p = argparse.ArgumentParser()
    p.add_argument(
        "--scenes",
        default="fast-small-s1,garment-s2,tabletop-s0,av2-pair",
        help="quality-suite scene names, recording folders (with gt/ for scores) or lidar-static-sN "
        "(benchmarks/lidar_static.py's pair, seed N)",
    )
    p.add_argument(
        "--guide",
        default="rigid",
        help="a FitConfig.guide value (rigid, appearance, appearance+rigid, rigid+appearance)",
    )
    p.add_argument(
        "--fit",
        action="store_true",
        help="also fit with the guide (the plain fit) and score the fitted flow at the same points",
    )
    p.add_argument("--opt", action="append", default=[], metavar="KEY=VALUE", help="rigid guide options (metres)")
    p.add_argument("--cache", default=os.path.join("/tmp", "taichi-flow-quality"))
    a = p.parse_args()
    over = {k: json.loads(v) for k, _, v in (kv.partition("=") for kv in a.opt)}
    for name in a.scenes.split(","):
        if name.startswith("lidar-static-"):  # benchmarks/lidar_static.py's pair, seed N
            print(lidar_static_line(name, a.guide, over), flush=True)
            continue
        path, opts, seq, cfg, units, frames = prepared(name, a.cache)
        g, sec, label = guide_of(a.guide, seq, cfg, units, frames, over)
        from taichi_flow.fitting.loop import guide_coverage

        split = qs.SCENES[name][0] if name in qs.SCENES else "path"
        if not os.path.isdir(os.path.join(path, "gt")) and opts != "av2_pair":  # no ground truth: never a score
            mags = np.concatenate([np.linalg.norm(g.forward[i], axis=1)[g.wf[i] > 0] for i in range(len(frames) - 1)])
            mags = mags / units.scale
            print(
                f"{name:16} [{split}] {a.guide} guide (no ground truth): coverage {guide_coverage(g):.2f}, "
                f"|guess| median {np.median(mags) * 100:.1f} cm, 90th percentile {np.percentile(mags, 90) * 100:.1f} cm, "
                f"{sec:.1f}s | {label}",
                flush=True,
            )
            continue
        gts, labs, names, dyn_thr = gt_forward(path, opts, seq)
        fitted, fsec = fitted_forward(seq, cfg, a.guide)[:2] if a.fit else (None, None)
        errs, ferrs, speed, lab, has = [], [], [], [], []
        for i, gt in enumerate(gts):
            guessed = g.wf[i] > 0
            pred = g.forward[i] / units.scale * guessed[:, None]
            errs.append(np.linalg.norm(pred - gt, axis=1))
            if fitted is not None:
                ferrs.append(np.linalg.norm(fitted[i] - gt, axis=1))
            speed.append(np.linalg.norm(gt, axis=1))
            lab.append(labs[i])
            has.append(guessed)
        e, s, l, h = map(np.concatenate, (errs, speed, lab, has))
        ok = np.isfinite(e)
        dyn, st = ok & (s >= dyn_thr), ok & (s < dyn_thr)
        zero_dyn = s[dyn].mean()
        unit, mul = ("m", 1.0) if opts == "av2_pair" else ("mm", 1000.0)
        per = " ".join(
            f"{n} {e[ok & (l == int(k)) & (s >= dyn_thr)].mean() * mul:.1f}"
            for k, n in names.items()
            if (ok & (l == int(k)) & (s >= dyn_thr)).any()
        )
        mean = lambda v, m: v[m].mean() * mul if m.any() else float("nan")
        line = (
            f"{name:16} [{split}] {a.guide} guide EPE dyn {e[dyn].mean() * mul:.3f} st {e[st].mean() * mul:.3f} "
            f"{unit} (zero flow dyn {zero_dyn * mul:.3f}); guessed points: dyn {mean(e, dyn & h):.3f} "
            f"(coverage {(dyn & h).sum() / max(dyn.sum(), 1):.2f}) st {mean(e, st & h):.3f} "
            f"(coverage {(st & h).sum() / max(st.sum(), 1):.2f}); all: coverage {guide_coverage(g):.2f} "
            f"moving {g.moving_fraction():.2f} {sec:.1f}s | {per} | {label}"
        )
        if fitted is not None:
            f = np.concatenate(ferrs)
            line += (
                f"\n{'':16} fitted with it: EPE dyn {mean(f, dyn):.3f} st {mean(f, st):.3f} {unit}; "
                f"at the guessed points dyn {mean(f, dyn & h):.3f} (guess {mean(e, dyn & h):.3f}) "
                f"st {mean(f, st & h):.3f} (guess {mean(e, st & h):.3f}); {fsec:.0f}s"
            )
        print(line, flush=True)


if __name__ == "__main__":
    main()
