"""``taichi-flow``: demo | synth | fit | flow | track | eval | view.

Errors a user can fix (a bad path, a bad file, a bad argument) are printed as one line naming
the problem, with exit code 2, never a traceback.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time

import numpy as np

SCALE_HELP = ("model units per metre (default: the preset's, tabletop 35, lidar 1). The loss only "
              "sees motion under sqrt(2) model units per frame (4 cm at scale 35): a recording whose "
              "objects move more than that between frames needs a smaller scale")


class UserError(Exception):
    pass


def _user_errors():
    """Exception types that mean bad input rather than a bug."""
    from capture.sequence import SequenceError
    from taichi_flow.engine.fit_loop import FitError
    from taichi_flow.run import RunError
    types = [SequenceError, FitError, RunError, UserError, FileNotFoundError, FileExistsError]
    try:
        from capture.errors import CaptureError
        types.append(CaptureError)
    except ImportError:
        pass
    return tuple(types)


# ---- commands ----------------------------------------------------------------------------

def cmd_synth(a):
    from capture import synthetic
    t0 = time.perf_counter()
    objects = tuple(a.objects.split(",")) if a.objects else synthetic.OBJECTS
    path = synthetic.render(a.out, frames=a.frames, fps=a.fps, width=a.width, height=a.height, seed=a.seed,
                            noise=a.noise, objects=objects, overwrite=a.overwrite, progress=not a.quiet)
    print(f"wrote a {a.frames}-frame {a.width}x{a.height} synthetic recording to {path} "
          f"({time.perf_counter() - t0:.1f} s): color/, depth/, camera_intrinsic.json, meta.json, gt/")


DEFAULT_MAX_POINTS = {"tabletop": 6000, "lidar": None}  # per frame; what the reference samples


def _max_points(a):
    if a.max_points is None:
        return DEFAULT_MAX_POINTS[a.preset]
    return a.max_points or None  # 0 = every point


def _fit_config(a):
    from taichi_flow.engine.fit_loop import FitConfig
    from taichi_flow.engine.objective import ObjectiveConfig
    obj = ObjectiveConfig(cycle_weight=a.cycle_weight, advance_time=a.advance_time, rollout=a.rollout, window=a.window)
    opts = {}
    for kv in a.field_option or []:
        k, sep, v = kv.partition("=")
        if not sep or not k:
            raise UserError(f"--field-option expects KEY=VALUE, got {kv!r}")
        try:
            opts[k] = json.loads(v)
        except json.JSONDecodeError:
            opts[k] = v
    return FitConfig(preset=a.preset, scale=a.scale, field=a.field, depth=a.depth, epochs=a.epochs, field_options=opts, patience=a.patience,
                     max_steps=a.max_steps, max_seconds=a.max_seconds, max_points=_max_points(a), seed=a.seed,
                     arch=a.arch, lr=a.lr, lr_schedule=a.lr_schedule, objective=obj, use_poses=a.use_poses,
                     progress=not a.quiet)


def cmd_fit(a):
    from taichi_flow.run import load_run
    from taichi_flow import pipeline
    cfg = _fit_config(a)
    seq, rec = pipeline.open_input(a.input, preset=a.preset, voxel_size=a.voxel, seed=a.seed,
                                   remove_plane=a.remove_plane, depth_range=a.depth_range)
    from taichi_flow.engine.fit_loop import fit
    res = fit(seq, cfg, out=a.out, resume=a.resume)
    print(f"fit: {res.steps} steps in {res.seconds:.1f} s ({res.history['seconds_per_step']:.3f} s/step) on "
          f"{res.arch}; stopped by {res.stop_reason}; best epoch {res.best_epoch} (cost {res.best_cost:.5f})")
    if res.stop_reason in ("nan", "diverged"):
        print(f"taichi-flow: warning: {res.history.get('error')}", file=sys.stderr)
    if a.no_results:
        return
    run = load_run(a.out)
    from taichi_flow.metrics import format_table
    gt_path = a.gt or (rec.path if rec is not None and getattr(rec, "has_gt", False) else None)
    written, metrics = pipeline.write_results(run, rec, full_res=a.full_res, rrd=not a.no_rrd, gt_path=gt_path)
    if metrics and not a.quiet:
        print(format_table(metrics))
    print("wrote " + ", ".join(os.path.relpath(p) for p in [os.path.join(a.out, "field.npz"), *written]))


def _open_run_and_recording(path):
    from taichi_flow.run import load_run
    import capture
    run = load_run(path)
    rec = None
    if run.recording_path:
        try:
            rec = capture.open(run.recording_path)
        except Exception:  # noqa: BLE001 - the source may have moved; results without images still work
            rec = None
    return run, rec


def cmd_flow(a):
    from taichi_flow import pipeline
    run, rec = _open_run_and_recording(a.run)
    print("wrote " + pipeline.write_flow_file(run, rec, full_res=a.full_res))


def cmd_track(a):
    from taichi_flow import pipeline
    from taichi_flow import tracks as TR
    run, rec = _open_run_and_recording(a.run)
    F = a.from_frame
    if not 0 <= F < run.num_frames:
        raise UserError(f"--from-frame {F} is outside the run's frames 0..{run.num_frames - 1}")
    label = None
    needs_depth = a.pixels or a.mask or a.grid
    if needs_depth and (rec is None or rec.intrinsics is None):
        raise UserError("--pixels/--mask/--grid need the run's RGB-D recording (not found); give --points")
    off = int(run.sequence.meta.get("frame_offset", 0))
    if a.points:
        pts = _load_array(a.points, (None, 3))
    elif a.pixels:
        px = _load_array(a.pixels, (None, 2)).astype(np.int64)
        pts, _ = TR.points_from_pixels(rec[off + F].depth, rec.intrinsics.K, px)
    elif a.mask:
        import cv2
        m = cv2.imread(a.mask, cv2.IMREAD_UNCHANGED)
        if m is None:
            raise UserError(f"{a.mask}: not a readable image")
        if m.ndim == 3:
            m = m[..., 0]
        pts, _ = TR.points_from_mask(rec[off + F].depth, rec.intrinsics.K, m > 0, max_points=a.max_tracks, seed=a.seed)
    elif a.grid:
        pts, _ = TR.grid_points(rec[off + F].depth, rec.intrinsics.K, step=a.grid)
    else:
        pts, qf, label = pipeline.default_track_queries(run, rec, max_tracks=a.max_tracks, seed=a.seed)
        F = None
    qf = np.full(len(pts), F) if F is not None else qf
    out = a.out or run.file("tracks.npz")
    path = pipeline.write_tracks_file(run, pts, qf, label=label, recording=rec, substeps=a.substeps, out=out,
                                      ply_dir=a.ply)
    print(f"wrote {len(pts)} tracks over {run.num_frames} frames to {path}" + (f" and .ply frames to {a.ply}" if a.ply else ""))


def _load_array(path, shape):
    try:
        x = np.load(path)
    except Exception as e:  # noqa: BLE001
        raise UserError(f"{path}: not a readable .npy array ({e})") from None
    if x.ndim != 2 or x.shape[1] != shape[1] or len(x) == 0:
        raise UserError(f"{path}: expected an (N, {shape[1]}) array, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise UserError(f"{path}: contains NaN or infinite values")
    return x


def cmd_eval(a):
    from taichi_flow import pipeline
    from taichi_flow.metrics import format_table
    run, rec = _open_run_and_recording(a.run)
    gt = a.gt or run.recording_path
    if gt is None:
        raise UserError("no ground truth: pass --gt RECORDING (the run's source recording is not found)")
    m = pipeline.write_metrics_file(run, gt, static_scene=a.static_scene)
    print(format_table(m))
    print("wrote " + run.file("metrics.json"))


def cmd_view(a):
    from taichi_flow.viz import open_viewer
    path = a.run if a.run.endswith(".rrd") else os.path.join(a.run, "recording.rrd")
    if not os.path.exists(path):
        raise UserError(f"{path}: no such recording (run `taichi-flow fit` without --no-rrd first)")
    if a.serve or a.connect or a.url or a.save or a.stdout:
        # Rerun's standard sinks: forward the recording's contents there
        import rerun as rr
        rr.script_setup(a, "taichi-flow")
        rr.log_file_from_path(path)
        rr.script_teardown(a)
        if a.serve:
            print("serving the recording to a web viewer; Ctrl-C stops", file=sys.stderr)
            try:
                while True:
                    time.sleep(1)
            except KeyboardInterrupt:
                pass
        return
    if a.headless:
        print(path)
        return
    try:
        open_viewer(path)
    except RuntimeError as e:
        raise UserError(str(e)) from None
    print(f"opened {path} in the Rerun viewer")


def cmd_demo(a):
    from taichi_flow.demo import run_demo
    run_demo(out=a.out, seconds=a.seconds, arch=a.arch, frames=a.frames, quiet=a.quiet, overwrite=a.overwrite)


# ---- parser --------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="taichi-flow", description=(
        "Scene flow and long-horizon 3D point tracks for depth recordings: EulerFlow fitted in Taichi."))
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("demo", help="render a synthetic tabletop recording, fit it, score it, write a .rrd",
                       description="Renders a synthetic tabletop recording (runs/demo/recording/), fits the "
                       "EulerFlow field on the best available arch within a time budget, and writes flow.npz, "
                       "tracks.npz, metrics.json and recording.rrd into the run folder.")
    s.add_argument("--out", default="runs/demo", help="run folder (default runs/demo)")
    s.add_argument("--seconds", type=float, default=150.0, help="fit budget in seconds (default 150)")
    s.add_argument("--frames", type=int, default=10, help="frames to render (default 10)")
    s.add_argument("--arch", choices=("auto", "cpu", "cuda"), default="auto")
    s.add_argument("--overwrite", action="store_true", help="replace an existing demo run folder")
    s.set_defaults(func=cmd_demo)

    s = sub.add_parser("synth", help="render a synthetic tabletop recording with exact ground truth",
                       description="Writes OUT/color/*.png, OUT/depth/*.png (uint16 mm), camera_intrinsic.json, "
                       "meta.json, timestamps.txt and gt/ (flow, labels, tracks, objects.json).")
    s.add_argument("out", help="output folder (must not exist or be empty)")
    s.add_argument("--frames", type=int, default=30)
    s.add_argument("--fps", type=float, default=15.0)
    s.add_argument("--width", type=int, default=640)
    s.add_argument("--height", type=int, default=480)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--noise", type=float, default=1.0, help="depth-noise scale (0 = noiseless)")
    s.add_argument("--objects", default=None, help="comma-separated movers (default: box,ball,cloth,rod)")
    s.add_argument("--overwrite", action="store_true")
    s.set_defaults(func=cmd_synth)

    s = sub.add_parser("fit", help="fit the EulerFlow field to a recording",
                       description="Reads INPUT (an Open3D or TUM RGB-D folder, a RealSense .bag, an Azure Kinect "
                       ".mkv, a folder of .ply/.pcd/.npy/.npz point-cloud frames, an Argoverse 2 log, or a "
                       "sequence .npz) and writes the run folder RUN: config.json, field.npz, sequence.npz, "
                       "history.json, checkpoint.npz, flow.npz, tracks.npz, metrics.json (when the input has "
                       "ground truth) and recording.rrd.")
    s.add_argument("input")
    s.add_argument("--out", required=True, help="run folder to write (must not exist unless --resume)")
    s.add_argument("--preset", choices=("tabletop", "lidar"), default="tabletop")
    s.add_argument("--scale", type=float, default=None, help=SCALE_HELP)
    s.add_argument("--arch", choices=("auto", "cpu", "cuda"), default="auto")
    s.add_argument("--field", choices=("mlp", "grid"), default="mlp")
    s.add_argument("--depth", type=int, default=8, help="MLP depth (ReLU layers, default 8)")
    s.add_argument("--field-option", action="append", metavar="KEY=VALUE",
                   help="an option of the field kind, e.g. for --field grid: smooth=10, temporal=100, "
                   "cells=[2.8,1.4,0.7] (model units); repeatable")
    s.add_argument("--epochs", type=int, default=1000)
    s.add_argument("--patience", type=int, default=150, help="early stopping: epochs without improvement (default 150)")
    s.add_argument("--max-steps", type=int, default=None, help="stop after this many optimiser steps")
    s.add_argument("--max-seconds", type=float, default=None, help="stop after this much wall-clock time")
    s.add_argument("--max-points", type=int, default=None,
                   help="seeded cap on points per frame (default: 6000 for tabletop, none for lidar; 0 = no cap)")
    s.add_argument("--voxel", type=float, default=None, help="voxel size in metres for RGB-D input (0 = off)")
    s.add_argument("--remove-plane", action="store_true", help="remove the table plane (RANSAC)")
    s.add_argument("--depth-range", type=float, nargs=2, metavar=("MIN", "MAX"), default=None,
                   help="metres of depth kept for RGB-D input (default 0.1 1.6, for a tabletop camera)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--lr", type=float, default=8e-5)
    s.add_argument("--lr-schedule", choices=("constant", "cosine", "warmup-cosine", "step"), default="constant")
    s.add_argument("--cycle-weight", type=float, default=1.0)
    s.add_argument("--advance-time", action="store_true", help="textbook Euler in the k-step rollouts")
    s.add_argument("--rollout", type=int, default=3, help="length k of the long rollouts (default 3)")
    s.add_argument("--window", type=int, default=5, help="frames per optimiser step (default 5)")
    s.add_argument("--use-poses", action="store_true", help="fit in the common frame given by camera poses")
    s.add_argument("--resume", action="store_true", help="continue a killed fit from RUN/checkpoint.npz")
    s.add_argument("--full-res", action="store_true", help="also write flow images at every valid pixel")
    s.add_argument("--gt", default=None, help="recording with ground truth to score against (default: the input)")
    s.add_argument("--no-rrd", action="store_true", help="do not write recording.rrd")
    s.add_argument("--no-results", action="store_true", help="only fit (no flow/tracks/metrics/rrd)")
    s.set_defaults(func=cmd_fit)

    s = sub.add_parser("flow", help="write RUN/flow.npz (forward and backward flow per frame)",
                       description="Reads a run folder; writes RUN/flow.npz with points_i, pixels_i, flow_i, "
                       "flow_back_i (metres), and flow_image_i at every valid pixel with --full-res.")
    s.add_argument("run")
    s.add_argument("--full-res", action="store_true")
    s.set_defaults(func=cmd_flow)

    s = sub.add_parser("track", help="long-horizon point tracks from a fitted run",
                       description="Reads a run folder; tracks query points forward and backward in time by "
                       "Euler steps with time advancing and writes tracks.npz (points (T,Q,3) metres, visible "
                       "(T,Q), query_frame (Q,)), and one .ply per frame with --ply.")
    g = s.add_mutually_exclusive_group()
    g.add_argument("--points", help=".npy (Q, 3) metres in frame --from-frame's coordinates")
    g.add_argument("--pixels", help=".npy (Q, 2) (row, col) pixels of frame --from-frame")
    g.add_argument("--mask", help="mask image of the object to follow in frame --from-frame")
    g.add_argument("--grid", type=int, help="a grid sample of frame --from-frame every GRID pixels")
    s.add_argument("run")
    s.add_argument("--from-frame", type=int, default=0)
    s.add_argument("--substeps", type=int, choices=(1, 2, 4, 8), default=1)
    s.add_argument("--max-tracks", type=int, default=400)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", default=None, help="tracks file (default RUN/tracks.npz)")
    s.add_argument("--ply", default=None, help="folder for one .ply per frame")
    s.set_defaults(func=cmd_track)

    s = sub.add_parser("eval", help="score a run against ground truth, write RUN/metrics.json",
                       description="Flow metrics at every pixel with ground truth (EPE, accuracy, threeway EPE, "
                       "dynamic normalised EPE, per object) and track metrics, against a recording's gt/ folder "
                       "or Argoverse 2 labels.")
    s.add_argument("run")
    s.add_argument("--gt", default=None, help="recording with ground truth (default: the run's input)")
    s.add_argument("--static-scene", action="store_true",
                   help="the scene is static: score against the camera motion implied by the recording's poses")
    s.set_defaults(func=cmd_eval)

    s = sub.add_parser("view", help="open RUN/recording.rrd in the Rerun viewer",
                       description="Opens RUN/recording.rrd in the Rerun viewer (spawned), or sends it where "
                       "Rerun's standard flags say: --serve (a web viewer), --connect/--url (a running viewer), "
                       "--save FILE.rrd, --stdout.")
    s.add_argument("run", help="run folder or .rrd file")
    from taichi_flow.viz import add_rerun_args
    add_rerun_args(s)
    s.set_defaults(func=cmd_view)
    return p


def main(argv=None) -> int:
    logging.basicConfig(level=logging.INFO, format="taichi-flow: %(message)s")
    parser = build_parser()
    a = parser.parse_args(argv)
    try:
        a.func(a)
    except _user_errors() as e:
        print(f"taichi-flow: error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:  # option values our own checks reject
        print(f"taichi-flow: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("taichi-flow: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
