#!/usr/bin/env python
"""How good is the non-rigid guide (taichi_flow/fitting/guides/nonrigid.py) by itself? On NumPy-made
deforming surfaces with known per-point motion (tests/deforming_scenes.py: a lifted, curled,
twisted sheet; a swinging capsule-chain limb 3 m from the camera), with depth noise, flying
points and holes: the guess's EPE (forward and backward, flying points left out; a point without
a guess counts as zero flow), the coverage (mean weight, and the fraction with a weight > 0),
the track end error after T-1 frames (the forward guesses chained, each step's guess read at the
nearest point of the frame reached) and seconds; the rigid guide and zero flow beside it.

    python benchmarks/nonrigid_check.py --scenes sheet-s11,limb-s12 [--frames 5] [--motion 0.13]
        [--correspondences 0.05] [--opt KEY=VALUE] [--rigid]

Scenes are KIND-sSEED. Tuned on seeds 1-3; report on seeds >= 10.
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
sys.path.insert(0, os.path.join(ROOT, "tests"))
import deforming_scenes as ds  # noqa: E402
from taichi_flow.fitting.guides import nonrigid as ng  # noqa: E402
from taichi_flow.fitting.guides import rigid as rg  # noqa: E402
from taichi_flow.fitting.guides.rigid import Guide  # noqa: E402

SCALE = 35.0  # the tabletop preset's model units per metre


def _value(v):
    try:
        return json.loads(v)
    except json.JSONDecodeError:
        return v


def backward_truth(sc, t):
    return ds.position(sc, sc["rest"][t], t - 1) - sc["frames"][t] if t > 0 else np.zeros_like(sc["frames"][t])


def epe(sc, g: Guide, raw: bool = False, guessed: bool = False):
    """Mean EPE (m) over both directions (flying points left out), unguessed points at zero
    (``raw``: every point's guess, whatever its weight; ``guessed``: only the points with a guess)."""
    errs = []
    T = len(sc["frames"])
    for t in range(T):
        ok = ~sc["flying"][t]
        if t + 1 < T:
            G = np.where((g.wf[t][:, None] > 0) | raw, g.forward[t], 0.0) / SCALE
            errs.append(np.linalg.norm(G - sc["flow"][t], axis=1)[ok & ((g.wf[t] > 0) | (not guessed))])
        if t > 0:
            G = np.where((g.wb[t][:, None] > 0) | raw, g.backward[t], 0.0) / SCALE
            errs.append(np.linalg.norm(G - backward_truth(sc, t), axis=1)[ok & ((g.wb[t] > 0) | (not guessed))])
    e = np.concatenate(errs)
    return float(e.mean()) if len(e) else float("nan")


def track_error(sc, g: Guide, raw: bool = True):
    """Mean distance (m) after T-1 frames between the chained forward guesses (``raw``: whatever
    their weight; else a point without a guess stands still) and the truth, from frame 0's
    non-flying points."""
    from scipy.spatial import cKDTree

    T = len(sc["frames"])
    ok = ~sc["flying"][0]
    x = sc["frames"][0][ok] * SCALE
    for t in range(T - 1):
        j = cKDTree(sc["frames"][t] * SCALE).query(x)[1]
        x = x + np.where((g.wf[t][j, None] > 0) | raw, g.forward[t][j], 0.0)
    truth = ds.position(sc, sc["rest"][0][ok], T - 1)
    return float(np.linalg.norm(x / SCALE - truth, axis=1).mean())


def sparse_prior(sc, frac, seed):
    """True flows at a seeded fraction of the points (both directions), weight 1 (model units)."""
    rng = np.random.default_rng(seed)
    T = len(sc["frames"])
    fw, bw, wf, wb = [], [], [], []
    for t in range(T):
        n = len(sc["frames"][t])
        m = rng.random(n) < frac
        fw.append(sc["flow"][t] * SCALE)
        bw.append(backward_truth(sc, t) * SCALE)
        wf.append((m & (t + 1 < T)).astype(np.float32))
        wb.append((m & (t > 0)).astype(np.float32))
    return Guide(fw, bw, wf, wb, [])


def fit_scene(sc, name, guide, max_seconds=None):
    """The plain fit (preset auto, field auto) of the scene as a depth-only RGB-D-like Sequence
    (a pinhole K, no colour) with ``guide``: track end error after T-1 frames from frame 0's
    non-flying points, mean EPE of the forward flows, seconds, and the guide's own figures."""
    from capture.sequence import Sequence
    from taichi_flow.fitting.loop import FitConfig, fit
    from taichi_flow.analysis.tracks import track

    T = len(sc["frames"])
    K = np.array([[525.0, 0, 300.0], [0, 525.0, 250.0], [0, 0, 1]])
    seq = Sequence(
        points=[p.astype(np.float32) for p in sc["frames"]],
        times=np.arange(T) / 10.0,
        intrinsics=K,
        image_size=(500, 600),
        source=name,
    )
    cfg = FitConfig(preset="auto", field="auto", guide=guide, progress=False, max_seconds=max_seconds)
    t0 = time.perf_counter()
    r = fit(seq, cfg)
    sec = time.perf_counter() - t0
    ok = ~sc["flying"][0]
    tr = track(r.field, r.units, T, sc["frames"][0][ok].astype(np.float32), 0)
    truth = ds.position(sc, sc["rest"][0][ok], T - 1)
    te = np.linalg.norm(np.asarray(tr[T - 1], np.float64) - truth, axis=1)
    from taichi_flow.analysis.query import flow_at

    e = []
    for t in range(T - 1):
        f = flow_at(r.field, r.units, T, t, sc["frames"][t].astype(np.float32), direction=+1)
        e.append(np.linalg.norm(np.asarray(f, np.float64) - sc["flow"][t], axis=1)[~sc["flying"][t]])
    gi = r.history.get("guide", {})
    return dict(
        scene=name,
        guide=guide,
        track_end_m=round(float(te.mean()), 4),
        track_median_m=round(float(np.median(te)), 4),
        track_within_5cm=round(float((te < 0.05).mean()), 3),
        epe_m=round(float(np.concatenate(e).mean()), 4),
        seconds=round(sec, 1),
        steps=r.steps,
        stop=r.stop_reason,
        guide_seconds=round(float(gi.get("seconds", 0.0)), 2),
        guide_coverage=round(float(gi.get("coverage", 0.0)), 3),
        warm_start_seconds=round(float(gi.get("warm_start", {}).get("seconds", 0.0)), 2),
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", default="sheet-s11,limb-s12")
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--motion", type=float, default=0.13)
    ap.add_argument("--points", type=int, default=6000)
    ap.add_argument("--correspondences", type=float, default=0.0, help="fraction of points given their true flow")
    ap.add_argument("--opt", action="append", default=[], help="a NonrigidOptions field KEY=VALUE (lengths in m)")
    ap.add_argument("--rigid", action="store_true", help="run the rigid guide too")
    ap.add_argument(
        "--fit",
        default="",
        help="comma-separated --guide values: the plain fit (--preset auto) of "
        "each scene with that guide instead, its track end error after T-1 frames and EPE",
    )
    ap.add_argument("--max-seconds", type=float, default=None, help="the fit's wall-clock cap")
    a = ap.parse_args(argv)
    if a.fit:
        for name in a.scenes.split(","):
            kind, seed = name.split("-s")
            sc = ds.make(kind, T=a.frames, n=a.points, seed=int(seed), motion=a.motion)
            for guide in a.fit.split(","):
                print(json.dumps(fit_scene(sc, name, guide, a.max_seconds)), flush=True)
        return
    over = {k: _value(v) for k, v in (s.split("=", 1) for s in a.opt)}
    for name in a.scenes.split(","):
        kind, seed = name.split("-s")
        sc = ds.make(kind, T=a.frames, n=a.points, seed=int(seed), motion=a.motion)
        frames = [p * SCALE for p in sc["frames"]]
        zero = Guide(
            [np.zeros_like(p) for p in frames],
            [np.zeros_like(p) for p in frames],
            [np.zeros(len(p)) for p in frames],
            [np.zeros(len(p)) for p in frames],
            [],
        )
        mean_motion = float(np.mean([np.linalg.norm(f, axis=1).mean() for f in sc["flow"][:-1]]))
        line = dict(
            scene=name,
            frames=a.frames,
            mean_motion_m=round(mean_motion, 4),
            zero_epe_m=round(epe(sc, zero), 4),
            zero_track_m=round(track_error(sc, zero), 4),
        )
        prior = sparse_prior(sc, a.correspondences, int(seed) + 1000) if a.correspondences > 0 else None
        t0 = time.perf_counter()
        rep = {}
        g = ng.nonrigid_guide(frames, ng.options_for(frames, "tabletop", SCALE, **over), prior=prior, report=rep)
        sec = time.perf_counter() - t0
        line.update(
            nonrigid_epe_m=round(epe(sc, g), 4),
            raw_epe_m=round(epe(sc, g, raw=True), 4),
            guessed_epe_m=round(epe(sc, g, guessed=True), 4),
            guessed_coverage=round(ng.coverage(g), 3),
            nonrigid_track_m=round(track_error(sc, g), 4),
            coverage=round(g.coverage(), 3),
            seconds=round(sec, 2),
            nodes=[d["nodes"] for d in rep["directions"]][:2],
            steps=sum(d["steps"] for d in rep["directions"]),
        )
        if a.rigid:
            t0 = time.perf_counter()
            r = rg.rigid_guide(frames, rg.options_for(frames, "tabletop", SCALE))
            line.update(
                rigid_epe_m=round(epe(sc, r), 4),
                rigid_track_m=round(track_error(sc, r), 4),
                rigid_coverage=round(r.coverage(), 3),
                rigid_seconds=round(time.perf_counter() - t0, 2),
            )
        print(json.dumps(line), flush=True)


if __name__ == "__main__":
    main()
