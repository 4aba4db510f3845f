#!/usr/bin/env python
"""EPE (mm; static = GT below 2 mm/frame, dynamic, per object) against the optimiser step for a
small fit of a synthetic recording, with objective / field / sampling options: the figures of
docs/history.md §11 (rigidity priors, static drift). Figures only.

    taichi-flow synth REC --frames 8 --fps 15 --width 320 --height 240 --objects box,ball --seed 1
    python benchmarks/prior_effects.py REC --steps 200 --every 50 --obj '{"cluster_weight": 10}'

--points: the random per-frame cap; --voxcap V: first a voxel down-sampling at V metres on one
lattice for all frames (what FitConfig(cap_sampling="lattice") does, with the size searched);
--pixcap F: keep a fixed random fraction F of PIXELS, the same in every frame; NOPLANE=1 removes
the table plane; PIXSEED seeds --pixcap.
"""

import argparse
import json
import os
import sys
import time
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import capture
from taichi_flow.fitting.loop import FitConfig, fit, cap_points
from taichi_flow.units import time_feature

ap = argparse.ArgumentParser()
ap.add_argument("rec")
ap.add_argument("--field", default="grid")
ap.add_argument("--steps", type=int, default=300)
ap.add_argument("--every", type=int, default=25)
ap.add_argument("--obj", default="{}")
ap.add_argument("--fopt", default="{}")
ap.add_argument("--points", type=int, default=2000)
ap.add_argument("--frames", type=int, default=0)
ap.add_argument("--scale", type=float, default=None)
ap.add_argument("--depth", type=int, default=8)
ap.add_argument("--pixcap", type=float, default=0, help="keep a fixed random pixel subset (same in every frame)")
ap.add_argument("--voxcap", type=float, default=0, help="voxel size (m) of a second voxel down-sampling")
ap.add_argument("--cap", choices=("random", "lattice"), default="random", help="cap_sampling of the --points cap")
ap.add_argument("--lr", type=float, default=None)
ap.add_argument("--out", default=None)
ap.add_argument("--tag", default="")
a = ap.parse_args()
rec = capture.open(a.rec)
seq = rec.to_sequence(voxel_size=0.005, remove_plane=bool(int(os.environ.get("NOPLANE", "0"))))
if a.frames:
    seq = seq[: a.frames]
if a.pixcap:
    from capture.sequence import Sequence

    keep_pix = np.random.default_rng(int(os.environ.get("PIXSEED", "7"))).random((4096, 4096)) < a.pixcap
    idx = [np.flatnonzero(keep_pix[px[:, 0], px[:, 1]]) for px in seq.pixels]
    sel = lambda lst: None if lst is None else [x[k] for x, k in zip(lst, idx)]
    seq = Sequence(
        points=sel(seq.points),
        times=seq.times,
        colors=sel(seq.colors),
        pixels=sel(seq.pixels),
        intrinsics=seq.intrinsics,
        image_size=seq.image_size,
        poses=seq.poses,
        source=seq.source,
        point_data={k: sel(v) for k, v in seq.point_data.items()},
        meta=dict(seq.meta),
    )
if a.voxcap:
    from capture.sequence import Sequence
    from capture.preprocess import voxel_downsample_indices

    idx = [voxel_downsample_indices(p, a.voxcap) for p in seq.points]
    sel = lambda lst: None if lst is None else [x[k] for x, k in zip(lst, idx)]
    seq = Sequence(
        points=sel(seq.points),
        times=seq.times,
        colors=sel(seq.colors),
        pixels=sel(seq.pixels),
        intrinsics=seq.intrinsics,
        image_size=seq.image_size,
        poses=seq.poses,
        source=seq.source,
        point_data={k: sel(v) for k, v in seq.point_data.items()},
        meta=dict(seq.meta),
    )
    print("voxcap points", seq.num_points)
seq = cap_points(seq, a.points, 0, lattice=a.cap == "lattice")
T = len(seq)
gtf, lab = [], []
for i in range(T - 1):
    px = seq.pixels[i]
    gtf.append(np.load(os.path.join(a.rec, "gt", f"flow_{i:06d}.npy"))[px[:, 0], px[:, 1]])
    lab.append(np.load(os.path.join(a.rec, "gt", f"label_{i:06d}.npy"))[px[:, 0], px[:, 1]])
names = json.load(open(os.path.join(a.rec, "gt", "objects.json")))["names"]
curve = []


def score(field, units):
    errs, gts, labs = [], [], []
    for i in range(T - 1):
        pred = field.evaluate(units.to_model(seq.points[i]), time_feature(i, T), +1.0) / units.scale
        errs.append(np.linalg.norm(pred - gtf[i], axis=1))
        gts.append(np.linalg.norm(gtf[i], axis=1))
        labs.append(lab[i])
    e, g, l = map(np.concatenate, (errs, gts, labs))
    ok = np.isfinite(e)
    r = {"static": float(e[ok & (g < 0.002)].mean() * 1000), "dynamic": float(e[ok & (g >= 0.002)].mean() * 1000)}
    for k, n in names.items():
        m = ok & (l == int(k))
        if m.any():
            r[n] = float(e[m].mean() * 1000)
    return r


kw = dict(
    preset="tabletop",
    field=a.field,
    max_steps=a.steps,
    max_points=0,
    epochs=100000,
    patience=100000,
    progress=False,
    objective=json.loads(a.obj),
    field_options=json.loads(a.fopt),
    depth=a.depth,
)
if a.scale:
    kw["scale"] = a.scale
if a.lr:
    kw["lr"] = a.lr
cfg = FitConfig(**kw)
from taichi_flow.fitting.loop import make_units  # noqa: E402

units = make_units(seq, cfg)
t0 = time.time()


def cb(step, field, info):
    if step % a.every == 0:
        r = score(field, units)
        r["step"] = step
        r["cost"] = info["cost"]
        r["s"] = time.time() - t0
        curve.append(r)


res = fit(seq, cfg, callback=cb)
fin = score(res.field, units)
fin["step"] = "best"
curve.append(fin)
print(a.tag, a.obj, a.fopt, "T=%d pts=%s" % (T, seq.num_points[:2]))
for r in curve:
    print(
        "  step %5s static %6.2f dyn %6.2f | " % (r["step"], r["static"], r["dynamic"])
        + " ".join(f"{n} {r[n]:.2f}" for n in names.values() if n in r)
    )
if a.out:
    json.dump({"args": vars(a), "curve": curve}, open(a.out, "w"))
