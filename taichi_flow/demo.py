"""``taichi-flow demo``: the README's main command, end to end on an embedded default.

Renders a synthetic tabletop recording (with exact ground truth) into RUN/recording, fits the
EulerFlow field on the best available arch within a time budget, writes flow.npz, tracks.npz,
metrics.json and recording.rrd into RUN, and prints the metrics beside the untrained field's.
"""
from __future__ import annotations

import json
import os
import shutil
import time

DEMO = dict(width=320, height=240, fps=15.0, seed=0)
DEMO_POINTS = 2000  # points per frame for the CPU budget


def run_demo(out: str = "runs/demo", seconds: float = 150.0, arch: str = "auto", frames: int = 10,
             quiet: bool = False, overwrite: bool = False) -> dict:
    import capture
    from capture import synthetic
    from taichi_flow.run import load_run
    from taichi_flow import pipeline
    from taichi_flow.engine import runtime
    from taichi_flow.evaluate import evaluate_run
    from taichi_flow.engine.fields import make_field
    from taichi_flow.engine.fit_loop import FitConfig, FitError, fit
    from taichi_flow.metrics import format_table

    t0 = time.perf_counter()
    if os.path.exists(out) and os.listdir(out):
        if not overwrite:
            raise FitError(f"{out}: exists and is not empty; pass --overwrite or choose another --out")
        if not os.path.exists(os.path.join(out, "config.json")):
            raise FitError(f"{out}: is not a run folder; --overwrite only replaces a previous run")
        if not quiet:
            print(f"replacing the previous demo run in {out}")
        shutil.rmtree(out)
    rec_path = os.path.join(os.path.dirname(os.path.abspath(out)), os.path.basename(out) + "-recording")
    if os.path.exists(rec_path):
        if not _is_synthetic_recording(rec_path):
            raise FitError(f"{rec_path}: exists and is not a synthetic recording the demo made; move it away")
        shutil.rmtree(rec_path)
    say = (lambda *a: None) if quiet else print
    say(f"[1/4] rendering a {frames}-frame {DEMO['width']}x{DEMO['height']} synthetic tabletop recording -> {rec_path}")
    synthetic.render(rec_path, frames=frames, **DEMO)
    rec = capture.open(rec_path)
    seq = rec.to_sequence()
    say(f"      {seq}")
    rt = runtime.init(arch)
    cfg = FitConfig(preset="tabletop", max_seconds=seconds, max_points=DEMO_POINTS, arch=arch, progress=not quiet)
    say(f"[2/4] fitting on {rt['arch']} for at most {seconds:.0f} s ({DEMO_POINTS} points per frame)")
    res = fit(seq, cfg, out=out)
    say(f"      {res.steps} steps, {res.history['seconds_per_step']:.3f} s/step, stopped by {res.stop_reason}")
    say("[3/4] flow, tracks, metrics, Rerun recording")
    run = load_run(out)
    written, metrics = pipeline.write_results(run, rec, gt_path=rec.path)
    untrained_run = _untrained(run, make_field, cfg)
    base = evaluate_run(untrained_run, rec_path, with_tracks=True)
    summary = {"fitted": _headline(metrics), "untrained": _headline(base), "fit_seconds": res.seconds,
               "steps": res.steps, "arch": rt["arch"], "total_seconds": time.perf_counter() - t0}
    pipeline.save_json(os.path.join(out, "demo_summary.json"), summary)
    if not quiet:
        print(format_table(metrics))
        print("[4/4] fitted vs untrained field:")
        for k in summary["fitted"]:
            print(f"      {k:28s} {summary['fitted'][k]:10.4f}   (untrained {summary['untrained'][k]:.4f})")
        print(f"done in {summary['total_seconds']:.0f} s. Run folder: {out}")
        for p in written:
            print(f"  {p}")
        print(f"  recording: {rec_path}\nOpen the viewer with: taichi-flow view {out}")
    return summary


def _is_synthetic_recording(path: str) -> bool:
    try:
        return "synthetic" in json.load(open(os.path.join(path, "meta.json")))
    except (OSError, ValueError):
        return False


def _untrained(run, make_field, cfg):
    import copy
    r = copy.copy(run)
    r.field = make_field(cfg.field_config(), seed=cfg.seed)
    return r


def _headline(m: dict) -> dict:
    f = m["flow"]
    out = {k: float(f[k]) for k in ("epe", "epe_dynamic", "epe_static", "rel_dynamic") if k in f}
    if "tracks" in m:
        out.update({k: float(m["tracks"][k]) for k in ("track_apd", "track_median_error", "track_within_2cm_last")
                    if k in m["tracks"]})
    return out
