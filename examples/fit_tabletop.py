#!/usr/bin/env python
"""Fit a tabletop recording and look at it.

    python examples/fit_tabletop.py RECORDING RUN [--field grid|mlp] [--seconds 120] [--max-steps N]
    taichi-flow view RUN          # opens RUN/recording.rrd in the Rerun viewer

RECORDING is any layout capture.open reads (try `taichi-flow synth /tmp/rec` first).
"""
import argparse

import capture
import taichi_flow
from taichi_flow import pipeline
from taichi_flow.engine.fit_loop import FitConfig, fit

ap = argparse.ArgumentParser()
ap.add_argument("recording")
ap.add_argument("run")
ap.add_argument("--field", choices=("grid", "mlp"), default="grid",
                help="grid (the default field: minutes) or mlp (the authors' method: hours on a CPU)")
ap.add_argument("--seconds", type=float, default=120.0, help="time budget of the fit (it may stop sooner)")
ap.add_argument("--max-steps", type=int, default=None, help="step budget of the fit")
ap.add_argument("--points", type=int, default=2000, help="points per frame")
ap.add_argument("--depth", type=int, default=8, help="MLP depth (--field mlp)")
a = ap.parse_args()

rec = capture.open(a.recording)
seq = rec.to_sequence(voxel_size=0.005)  # metres; each point keeps its colour and source pixel
print(seq)
res = fit(seq, FitConfig(preset="tabletop", field=a.field, max_seconds=a.seconds, max_steps=a.max_steps,
                         max_points=a.points, depth=a.depth), out=a.run)
print(f"{res.steps} steps, {res.history['seconds_per_step']:.3f} s/step, best epoch {res.best_epoch}")

run = taichi_flow.load_run(a.run)
pipeline.write_flow_file(run, rec)  # RUN/flow.npz: forward and backward flow per frame, metres
pts, qf, label = pipeline.default_track_queries(run, rec)
pipeline.write_tracks_file(run, pts, qf, label=label, recording=rec)  # RUN/tracks.npz
print("wrote", pipeline.write_rrd(run, rec))
