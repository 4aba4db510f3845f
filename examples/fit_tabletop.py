#!/usr/bin/env python
"""Fit a tabletop recording, get its flow and tracks, and look at it.

    python examples/fit_tabletop.py RECORDING RUN [--field auto|grid|mlp] [--seconds 120] [--max-steps N]
    taichi-flow view RUN          # opens RUN/recording.rrd in the Rerun viewer

RECORDING is any layout capture.open reads (try `taichi-flow synth /tmp/rec` first).
"""

import argparse

import numpy as np

import capture
import taichi_flow
from taichi_flow.viz.recording import write_recording

ap = argparse.ArgumentParser()
ap.add_argument("recording")
ap.add_argument("run")
ap.add_argument(
    "--field",
    choices=("auto", "grid", "mlp"),
    default="auto",
    help="auto (the grid, as `taichi-flow fit`: minutes) or mlp (the authors' method: hours on a CPU)",
)
ap.add_argument("--seconds", type=float, default=120.0, help="time budget of the fit in seconds (it may stop sooner)")
ap.add_argument("--max-steps", type=int, default=None, help="step budget of the fit (default: none)")
ap.add_argument("--points", type=int, default=2000, help="points per frame (default 2000)")
a = ap.parse_args()

rec = capture.open(a.recording)
seq = rec.to_sequence(remove_plane=True)  # metres; the table plane removed, as `taichi-flow fit` does for RGB-D
print(seq)
# FitConfig() is what `taichi-flow fit` runs (preset, field and rigid guide chosen from the data)
res = taichi_flow.fit(
    seq, taichi_flow.FitConfig(field=a.field, max_seconds=a.seconds, max_steps=a.max_steps, max_points=a.points)
)
print(f"{res.steps} steps, {res.history['seconds_per_step']:.3f} s/step, stopped by {res.stop_reason}")
res.save(a.run)  # a run folder, as `taichi-flow fit --out RUN` writes it

run = taichi_flow.load_run(a.run)
T = run.num_frames
flow = {}
for i in range(T - 1):  # forward flow of each frame's fitted points, metres per frame
    flow[f"points_{i:06d}"], flow[f"flow_{i:06d}"] = run.sequence.points[i], run.flow(i)
np.savez(f"{a.run}/flow.npz", **flow)
speed = np.linalg.norm(flow["flow_000000"], axis=1)
print(f"frame 0: {np.mean(speed >= 0.005):.0%} of points move >= 5 mm/frame")

queries = run.sequence.points[0][:: max(1, len(run.sequence.points[0]) // 200)]
tracks = run.track(queries, from_frame=0)  # (T, Q, 3) metres, frame i's row in frame i's coordinates
np.savez(
    f"{a.run}/tracks.npz",
    points=tracks,
    visible=np.ones(tracks.shape[:2], bool),
    query_frame=np.zeros(len(queries), np.int32),
)
print(f"{len(queries)} tracks; median travel {np.median(np.linalg.norm(tracks[-1] - tracks[0], axis=1)) * 1000:.1f} mm")
print(
    "wrote",
    write_recording(
        f"{a.run}/recording.rrd",
        run.sequence,
        flow=flow,
        tracks={"points": tracks, "visible": np.ones(tracks.shape[:2], bool)},
        history=run.history,
        recording=rec,
    ),
)
