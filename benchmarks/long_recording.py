"""Long recordings: peak memory (RSS) and seconds per step against the
recording's length, phase by phase, for a whole ``taichi-flow fit`` (fit, flow, tracks, metrics,
cost.png, recording.rrd). Figures, never assertions; BENCHMARKS.md has the current ones.

    # one run, in process, phase by phase (one JSON line per phase on stdout):
    TAICHI_FLOW_THREADS=1 .venv/bin/python benchmarks/long_recording.py phases REC300 --out /tmp/run300 \
        --max-steps 60 [--chunk 60 --overlap 4] [--no-rrd] [--tracemalloc]
    # seconds per step of plain grid fits of cached Sequences, in one process:
    TAICHI_FLOW_THREADS=1 .venv/bin/python benchmarks/long_recording.py steps seq30.npz seq300.npz seq30.npz
    # the table (each configuration in its own process, so that peaks do not mix):
    TAICHI_FLOW_THREADS=1 .venv/bin/python benchmarks/long_recording.py table REC30 REC300 --max-steps 60

RSS is the process's resident set (psutil), "peak" the high-water mark so far (getrusage
ru_maxrss): a phase's peak is the peak at its end, so the phase that raised it is the first
whose peak is above the previous one's.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

GIB = 1024.0**3


def _rss() -> float:
    import psutil

    return psutil.Process().memory_info().rss / GIB


def _peak() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / GIB  # KiB on Linux


class Phases:
    def __init__(self, trace: bool):
        self.rows, self.t0, self.trace = [], time.perf_counter(), trace
        if trace:
            import tracemalloc

            tracemalloc.start(5)

    def mark(self, name: str, **extra):
        row = {
            "phase": name,
            "seconds": round(time.perf_counter() - self.t0, 2),
            "rss_gib": round(_rss(), 3),
            "peak_gib": round(_peak(), 3),
            **extra,
        }
        if self.trace:
            import tracemalloc

            cur, top = tracemalloc.get_traced_memory()
            row["py_cur_gib"], row["py_peak_gib"] = round(cur / GIB, 3), round(top / GIB, 3)
            snap = tracemalloc.take_snapshot().statistics("lineno")[:3]
            row["py_top"] = [
                f"{s.traceback[0].filename.split('/')[-1]}:{s.traceback[0].lineno} {s.size / GIB:.3f} GiB" for s in snap
            ]
            tracemalloc.reset_peak()
        print(json.dumps(row), flush=True)
        self.rows.append(row)
        self.t0 = time.perf_counter()


def cmd_phases(a):
    from taichi_flow.app import cli
    from taichi_flow.app import pipeline

    argv = ["fit", a.input, "--out", a.out, "--field", "grid", "--max-steps", str(a.max_steps), "-q"]
    if a.chunk:
        argv += ["--chunk", str(a.chunk), "--overlap", str(a.overlap)]
    ns = cli.build_parser().parse_args(argv)
    ph = Phases(a.tracemalloc)
    ph.mark("start")
    from taichi_flow.fitting.loop import fit

    cfg = cli._fit_config(ns)
    if a.seq_cache and os.path.exists(a.seq_cache):  # the same capped Sequence, without the preprocessing
        import capture
        from capture.sequence import Sequence

        seq, rec = Sequence.load(a.seq_cache), capture.open(a.input)
    else:
        seq, rec = pipeline.open_input(a.input, seed=0, fit_cap=None if a.uncapped else cli._early_cap(cfg))
        if a.seq_cache:
            seq.save(a.seq_cache)
    ph.mark("open_input+to_sequence", frames=len(seq), points=int(sum(seq.num_points)))
    if a.chunk:
        from taichi_flow.fitting import chunked

        res = chunked.fit_chunked(seq, cfg, chunk=a.chunk, overlap=a.overlap, out=a.out)
        steps, sps = res.steps, res.seconds_per_step
    else:
        res = fit(seq, cfg, out=a.out)
        steps, sps = res.steps, res.history["seconds_per_step"]
    del res
    ph.mark("fit", steps=steps, seconds_per_step=round(sps, 4))
    from taichi_flow.runs.run import load_run

    run = load_run(a.out)
    ph.mark("load_run")
    pipeline.write_flow_file(run, rec)
    ph.mark("flow.npz")
    pts, qf, lab = pipeline.default_track_queries(run, rec)
    pipeline.write_tracks_file(run, pts, qf, label=lab, recording=rec)
    ph.mark("tracks.npz", tracks=len(pts))
    print(json.dumps({"phase": "quality at the fitted points", **point_quality(run, rec.path)}), flush=True)
    if rec.has_gt and not a.no_metrics:
        m = pipeline.write_metrics_file(run, rec.path)
        ph.mark("metrics.json", dynamic_epe=m.get("dynamic_epe") if isinstance(m, dict) else None)
    if not a.no_rrd:
        pipeline.write_rrd(run, rec)
        ph.mark("recording.rrd")
    if a.chunk:
        print(json.dumps({"phase": "chunk fields loaded", "loads": run.field.loads}), flush=True)
    sizes = {
        n: round(os.path.getsize(os.path.join(a.out, n)) / 2**20, 1)
        for n in sorted(os.listdir(a.out))
        if os.path.isfile(os.path.join(a.out, n))
    }
    print(json.dumps({"phase": "end", "peak_gib": round(_peak(), 3), "files_mib": sizes}), flush=True)


def point_quality(run, rec_path) -> dict:
    """Quality per frame without full-resolution scoring (cheap for 300 frames): EPE of flow.npz
    at the fitted points against gt/ flow at their pixels, all points and moving ones (GT speed
    > 5 mm/frame), and the mean track error against gt/tracks.npz where visible."""
    from capture.groundtruth import load_gt

    gt = load_gt(rec_path)
    fr = run.sequence.recording_frames
    e_all, e_dyn = [], []
    with np.load(run.file("flow.npz")) as z:
        for i in range(run.num_frames - 1):
            if fr[i + 1] != fr[i] + 1:
                continue
            g, _ = gt.sample(fr[i], z[f"pixels_{i:06d}"])
            ok = np.isfinite(g).all(1)
            e = np.linalg.norm(z[f"flow_{i:06d}"][ok] - g[ok], axis=1)
            e_all.append(e)
            e_dyn.append(e[np.linalg.norm(g[ok], axis=1) > 0.005])
    out = {
        "epe_mm": round(1000 * float(np.concatenate(e_all).mean()), 2),
        "dynamic_epe_mm": round(1000 * float(np.concatenate(e_dyn).mean()), 2),
    }
    if gt.tracks is not None and os.path.exists(run.file("tracks.npz")):
        with np.load(run.file("tracks.npz")) as t:
            G = gt.tracks
            gp, vis = np.asarray(G["points"])[fr], np.asarray(G["visible"])[fr]
            if t["points"].shape == gp.shape:
                err = np.linalg.norm(t["points"] - gp, axis=2)[vis]
                out["track_error_mm"] = round(1000 * float(err.mean()), 2)
    return out


def cmd_table(a):
    rows = []
    for rec in a.inputs:
        for chunk in [None] + ([a.chunk] if a.chunk else []):
            out = os.path.join(a.work, os.path.basename(rec.rstrip("/")) + (f"_c{chunk}" if chunk else ""))
            shutil.rmtree(out, ignore_errors=True)
            cmd = [
                sys.executable,
                os.path.abspath(__file__),
                "phases",
                rec,
                "--out",
                out,
                "--max-steps",
                str(a.max_steps),
            ] + (["--chunk", str(chunk), "--overlap", str(a.overlap)] if chunk else [])
            p = subprocess.run(cmd, capture_output=True, text=True)
            lines = [json.loads(ln) for ln in p.stdout.splitlines() if ln.startswith("{")]
            if p.returncode:
                print(p.stderr[-2000:], file=sys.stderr)
            rows.append({"input": rec, "chunk": chunk, "phases": lines})
            print(json.dumps(rows[-1]), flush=True)


def cmd_steps(a):
    """Median seconds per optimiser step (after the first 5: JIT) of plain grid fits of the given
    cached Sequences, in one process, in the order given (repeat one to see the load's drift)."""
    import shutil as _sh
    import tempfile
    from capture.sequence import Sequence
    from taichi_flow.fitting.loop import FitConfig, fit

    for path in a.sequences:
        seq = Sequence.load(path)
        times = []

        def cb(step, field, info):
            times.append(time.perf_counter())
            return False

        out = tempfile.mkdtemp(prefix="steps-")
        t0 = time.perf_counter()
        fit(
            seq,
            FitConfig(preset="tabletop", field="grid", max_steps=a.max_steps, progress=False),
            out=None,
            callback=cb,
        )
        dt = np.diff(times)[5:]
        _sh.rmtree(out, ignore_errors=True)
        print(
            json.dumps(
                {
                    "sequence": path,
                    "frames": len(seq),
                    "steps": a.max_steps,
                    "median_s_per_step": round(float(np.median(dt)), 4),
                    "mean_s_per_step": round(float(dt.mean()), 4),
                    "setup_and_jit_s": round(times[0] - t0, 1),
                    "peak_gib": round(_peak(), 3),
                }
            ),
            flush=True,
        )


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("phases")
    s.add_argument("input")
    s.add_argument("--out", required=True)
    s.add_argument("--max-steps", type=int, default=60)
    s.add_argument("--chunk", type=int, default=None)
    s.add_argument("--overlap", type=int, default=4)
    s.add_argument("--no-rrd", action="store_true")
    s.add_argument("--tracemalloc", action="store_true")
    s.add_argument("--no-metrics", action="store_true", help="skip metrics.json (full-resolution scoring)")
    s.add_argument("--uncapped", action="store_true", help="read every point (the point cap applied by the fit)")
    s.add_argument("--seq-cache", default=None, help="save the Sequence here / load it from here")
    s = sub.add_parser("steps")
    s.add_argument("sequences", nargs="+", help="Sequence .npz files (phases --seq-cache)")
    s.add_argument("--max-steps", type=int, default=40)
    s = sub.add_parser("table")
    s.add_argument("inputs", nargs="+")
    s.add_argument("--max-steps", type=int, default=60)
    s.add_argument("--chunk", type=int, default=None)
    s.add_argument("--overlap", type=int, default=4)
    s.add_argument("--work", default="/tmp/long_recording")
    a = p.parse_args()
    {"phases": cmd_phases, "table": cmd_table, "steps": cmd_steps}[a.cmd](a)


if __name__ == "__main__":
    main()
