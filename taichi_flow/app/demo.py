"""``taichi-flow demo``: the README's main command, end to end on an embedded default.

Renders a synthetic tabletop recording (with exact ground truth) into RUN-recording, fits it with
the plain ``taichi-flow fit``'s defaults (``--preset auto --field auto``: the grid field, stopped
when it converges, within a time budget) on the best available arch, writes flow.npz,
tracks.npz, metrics.json and recording.rrd into RUN, and prints the metrics beside the untrained
field's.
"""

from __future__ import annotations

import json
import os
import shutil
import time

from taichi_flow.store.folder import FILES

DEMO = dict(width=320, height=240, fps=15.0, seed=0)
DEMO_POINTS = 2000  # points per frame for the CPU budget


def run_demo(
    out: str = "runs/demo",
    seconds: float = 150.0,
    arch: str = "auto",
    frames: int = 10,
    quiet: bool = False,
    overwrite: bool = False,
    max_steps: int | None = None,
) -> dict:
    from capture import synthetic
    from taichi_flow.app import pipeline
    from taichi_flow.app.jobs import FitJob, run_of
    from taichi_flow.engine import runtime
    from taichi_flow.scoring.evaluate import evaluate_run
    from taichi_flow.engine.fields import make_field
    from taichi_flow.fitting.loop import FitConfig, FitError, describe
    from taichi_flow.scoring.metrics import format_table

    t0 = time.perf_counter()
    rec_path = os.path.join(os.path.dirname(os.path.abspath(out)), os.path.basename(out) + "-recording")
    # nothing is deleted unless --overwrite was given and the folder is provably the demo's own
    # (its marker or config.json names this demo's recording, and it holds only the demo's files)
    replace = [p for p in (out, rec_path) if os.path.lexists(p) and (not os.path.isdir(p) or os.listdir(p))]
    for p in replace:
        if not overwrite:
            raise FitError(
                f"{p}: exists and is not empty; pass --overwrite to replace a previous demo, or choose another --out"
            )
        why = _not_ours(p, rec_path, is_recording=p == rec_path)
        if why:
            raise FitError(f"{p}: not replaced, {why}; move it away or choose another --out")
    for p in replace:
        if not quiet:
            print(f"replacing the previous demo's {p}")
        shutil.rmtree(p)
    say = (lambda *a: None) if quiet else print
    say(f"[1/4] rendering a {frames}-frame {DEMO['width']}x{DEMO['height']} synthetic tabletop recording -> {rec_path}")
    synthetic.render(rec_path, frames=frames, **DEMO)
    _mark(rec_path, rec_path)
    # the plain `taichi-flow fit`'s job and defaults: --preset auto --field auto (an RGB-D recording:
    # the table plane removed, the motion estimated, the suite's winning field; docs in presets.py)
    job = FitJob(
        input=rec_path,
        config=FitConfig(
            preset="auto",
            field="auto",
            max_seconds=seconds,
            max_steps=max_steps,
            max_points=DEMO_POINTS,
            arch=arch,
            progress=not quiet,
        ),
        out=out,
        quiet=quiet,
        messages=False,  # the demo's own lines below
    )
    seq, rec = job.read_input()  # the recording, opened once
    say(f"      {seq}")
    rt = runtime.init(arch)
    cfg = job.resolve(seq)
    say(f"      {describe(cfg)}")
    say(f"[2/4] fitting on {rt['arch']} until it converges, at most {seconds:.0f} s ({DEMO_POINTS} points per frame)")
    res = job.fit(seq, cfg)
    _mark(out, rec_path)
    say(f"      {res.steps} steps, {res.history['seconds_per_step']:.3f} s/step, stopped by {res.stop_reason}")
    say("[3/4] flow, tracks, metrics, Rerun recording")
    run = run_of(res)  # the fitted field, in memory
    written, metrics = pipeline.write_results(run, rec, gt_path=rec.path)
    untrained_run = _untrained(run, make_field, cfg)
    base = evaluate_run(untrained_run, rec_path, with_tracks=True, recording=rec)
    summary = {
        "fitted": _headline(metrics),
        "untrained": _headline(base),
        "fit_seconds": res.seconds,
        "steps": res.steps,
        "arch": rt["arch"],
        "total_seconds": time.perf_counter() - t0,
    }
    pipeline.save_json(os.path.join(out, "demo_summary.json"), summary)
    if not quiet:
        print(format_table(metrics))
        print(
            "[4/4] fitted vs untrained field (EPE and track error in mm; rel_dynamic, track_apd and "
            "track_within_2cm_last are fractions):"
        )
        for k in summary["fitted"]:
            print(
                f"      {k:28s} {_with_unit(k, summary['fitted'][k]):>10}   "
                f"(untrained {_with_unit(k, summary['untrained'][k])})"
            )
        if run.field.kind == "grid":
            print(
                "      The untrained grid field is zero flow, which is (nearly) exact on static points: it wins\n"
                "      epe_static, and epe, which the static points dominate, by construction; the fitted epe_static\n"
                "      is the flow the fit wrongly gives static surfaces (README: What it does not do yet)."
            )
        print(f"done in {summary['total_seconds']:.0f} s. Run folder: {out}")
        for p in written:
            print(f"  {p}")
        print(f"  recording: {rec_path}\nOpen the viewer with: taichi-flow view {out}")
    return summary


MARKER = ".taichi-flow-demo"  # {"made_by": "taichi-flow demo", "recording": absolute path}
RUN_FILES = set(FILES) | {"demo_summary.json", MARKER}
RECORDING_FILES = {"color", "depth", "gt", "camera_intrinsic.json", "meta.json", "timestamps.txt", MARKER}


def _mark(folder: str, rec_path: str) -> None:
    """Leave the marker that proves a later ``demo --overwrite`` that ``folder`` is the demo's."""
    from capture.files import atomic_write_text

    atomic_write_text(
        os.path.join(folder, MARKER),
        json.dumps({"made_by": "taichi-flow demo", "recording": os.path.abspath(rec_path)}),
    )


def _not_ours(path: str, rec_path: str, *, is_recording: bool) -> str | None:
    """None when ``path`` is provably a folder this demo made for ``rec_path`` (and may be
    replaced), else why not. Proof: the demo's marker naming ``rec_path`` (a run folder killed
    before its marker: config.json's source is ``rec_path``), and nothing in it but the files the
    demo writes."""
    if os.path.islink(path) or not os.path.isdir(path):
        return "it is not a folder"
    owner = None
    try:
        with open(os.path.join(path, MARKER)) as f:
            owner = json.load(f).get("recording")
    except (OSError, ValueError, AttributeError):
        if not is_recording:
            try:
                with open(os.path.join(path, "config.json")) as f:
                    owner = json.load(f).get("source")
            except (OSError, ValueError, AttributeError):
                owner = None
    if owner is None or os.path.abspath(str(owner)) != os.path.abspath(rec_path):
        return "it was not made by this demo (no demo marker naming " + rec_path + ")"
    known = RECORDING_FILES if is_recording else RUN_FILES
    extra = sorted(n for n in os.listdir(path) if n not in known and not n.startswith(".tmp-"))  # a killed write's temp
    if extra:
        return f"it holds files the demo did not write ({', '.join(extra[:3])})"
    return None


def _untrained(run, make_field, cfg):
    """The run with its field as the fit started it: the MLP's seeded initialisation, or the grid
    field's zero flow (the same layout, every displacement zero)."""
    import copy
    import numpy as np

    r = copy.copy(run)
    if run.field.kind == "grid":
        r.field = make_field(run.field.config(), seed=cfg.seed, state=run.field.state())
        r.field.load_params(np.zeros_like(run.field.state()["params"]))
    else:
        r.field = make_field(cfg.field_config(), seed=cfg.seed)
    return r


def _with_unit(key: str, v: float) -> str:
    """A headline figure as printed: EPEs and track errors (metres) in mm, fractions as they are."""
    if key.startswith("epe") or key == "track_median_error":
        return f"{v * 1000:.2f} mm"
    return f"{v:.4f}"


def _headline(m: dict) -> dict:
    f = m["flow"]
    out = {k: float(f[k]) for k in ("epe", "epe_dynamic", "epe_static", "rel_dynamic") if k in f}
    if "tracks" in m:
        out.update(
            {
                k: float(m["tracks"][k])
                for k in ("track_apd", "track_median_error", "track_within_2cm_last")
                if k in m["tracks"]
            }
        )
    return out
