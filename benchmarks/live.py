"""Live flow on a played recording (``taichi_flow.Stream`` behind ``taichi-flow live --play``): per
frame the latency from arrival to its flow (median, 95th percentile), the frames dropped, the
process's memory over time, and the live flow's dynamic EPE against the recording's ground truth
beside an offline plain fit of the same frames (``taichi_flow.fit``, scored on the same pairs at
the same pixels).

    .venv/bin/python benchmarks/live.py --frames 300 --width 320 --height 240 --fps 15
    .venv/bin/python benchmarks/live.py --rec REC --fps 15 --offline-steps 600 --json out.json

Without ``--rec`` a synthetic tabletop recording (``capture.synthetic``) is rendered once into
/tmp and reused. Prints one BENCHMARKS.md table row, with the machine's load (``uptime``), the
date and the commit.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def recording(a) -> str:
    if a.rec:
        return a.rec
    path = f"/tmp/taichi-flow-bench-live-{a.frames}f-{a.width}x{a.height}"
    if not os.path.isdir(path):
        from capture import synthetic

        synthetic.render(path, frames=a.frames, width=a.width, height=a.height, fps=a.fps)
    return path


def seed_levels(v: str):
    """--seed-level's value: None ('off'), a level, or a tuple of them."""
    if v == "off":
        return None
    levels = tuple(int(x) for x in v.split(","))
    return levels[0] if len(levels) == 1 else levels


def live(rec_path, a):
    """Play ``rec_path`` at a.fps into a Stream; per-frame figures and the scorer's inputs."""
    import capture
    from capture.groundtruth import load_gt
    from taichi_flow.app.live import PlaySource
    from taichi_flow.fitting.loop import FitConfig
    from taichi_flow.fitting.stream import Stream
    from taichi_flow.scoring.metrics import FlowScorer

    src = PlaySource(rec_path, a.fps, a.frames)
    gt = load_gt(rec_path)
    stream = Stream(
        window=a.window,
        budget=a.budget,
        min_steps=a.min_steps,
        config=FitConfig(progress=False, max_points=a.max_points),
        lr=a.lr,
        intrinsics=src.intrinsics,
        tracks=a.tracks,
        queue=a.queue,
        guide=None if a.guide == "auto" else a.guide,
        max_update=a.max_update or None,
        **({} if a.seed_level == "auto" else {"seed_level": seed_levels(a.seed_level)}),
    )
    warm = stream.warmup()  # Taichi started and the kernels compiled: the memory from here on
    scorer = FlowScorer(fps=gt.fps, objects=gt.objects)
    lat, rss, scored = [], [(0.0, rss_mb())], []
    t0, c0 = time.perf_counter(), time.process_time()
    pushed = iter(range(src.count))
    if not a.sync:
        src.start(stream.offer)
    while True:
        if a.sync:  # --batch frames offered as soon as the last update is done: no clock, nothing dropped
            ks = [k for k in (next(pushed, None) for _ in range(a.batch)) if k is not None]
            if not ks:
                break
            for k in ks:
                stream.offer(src.rec[k])
        res = stream.update()
        for r in res:
            lat.append(r.latency)
            if r.prev_index + 1 == r.index and r.prev_pixels is not None and not a.no_score:
                g, lab = gt.sample(r.prev_index, r.prev_pixels)
                scorer.add(r.prev_flow, g, lab, r.prev_index)
                scored.append(r.prev_index)
        if res:
            rss.append((time.perf_counter() - t0, rss_mb()))
        if src.error is not None:
            raise src.error
        if not res and not a.sync:
            if src.done.is_set() and stream.waiting() == 0:
                break
            time.sleep(0.005)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    src.stop()
    stream.close()
    n = len(capture.open(rec_path)) if a.frames is None else min(a.frames, len(capture.open(rec_path)))
    dyn = scorer.result()["epe_dynamic"] if scored else float("nan")
    return {
        "frames": n,
        "refined": stream.frames,
        "dropped": stream.dropped + src.dropped,
        "updates": stream.updates,
        "steps": stream.steps,
        "latency_s": lat,
        "rss_mb": rss,
        "seconds": seconds,
        "cpu_seconds": cpu,
        "warmup_s": warm,
        "epe_dynamic": dyn,
        "scored_pairs": scored,
        "points": a.max_points,
        "info": stream.info,
    }


def offline(rec_path, pairs, a):
    """The offline plain fit of the same frames (its default options, the same point cap), scored
    on the live run's pairs."""
    import capture
    from capture.groundtruth import load_gt
    from taichi_flow.analysis.query import flow_at
    from taichi_flow.fitting.loop import FitConfig, fit
    from taichi_flow.scoring.metrics import FlowScorer

    rec, gt = capture.open(rec_path), load_gt(rec_path)
    done = a.offline_run and os.path.exists(os.path.join(a.offline_run, "field.npz"))
    if done:  # a fit this benchmark saved before, of the same frames and cap
        from taichi_flow import load_run

        res = load_run(a.offline_run)
        with open(os.path.join(a.offline_run, "history.json")) as f:
            h = json.load(f)
        figures = {"steps": len(h["step_cost"]), "seconds": h["seconds"], "stop": h["stop_reason"]}
        field, units, seq = res.field, res.units, res.sequence
    else:
        kw = {} if a.frames is None else {"frames": slice(0, a.frames)}
        seq = rec.to_sequence(max_points=a.max_points, **kw)
        t0 = time.perf_counter()
        res = fit(seq, FitConfig(progress=False, max_points=a.max_points, max_steps=a.offline_steps))
        figures = {"steps": res.steps, "seconds": time.perf_counter() - t0, "stop": res.stop_reason}
        if a.offline_run:
            res.save(a.offline_run)
        field, units, seq = res.field, res.units, res.sequence
    sc = FlowScorer(fps=gt.fps, objects=gt.objects)
    T = len(seq)
    for j in pairs:
        f = flow_at(field, units, T, j, seq.points[j], direction=+1)
        g, lab = gt.sample(j, seq.pixels[j])
        sc.add(f, g, lab, j)
    return {"epe_dynamic": sc.result()["epe_dynamic"], "reused": bool(done), **figures}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rec", default=None, help="a recording with gt/ (default: render a synthetic one)")
    p.add_argument("--frames", type=int, default=None, help="frames to render / play (default: all, 300 rendered)")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--fps", type=float, default=15.0)
    p.add_argument("--window", type=int, default=5)
    p.add_argument("--budget", type=float, default=0.3)
    p.add_argument("--min-steps", type=int, default=1)
    p.add_argument("--max-points", type=int, default=3000)
    p.add_argument("--tracks", type=int, default=256)
    p.add_argument("--lr", type=float, default=None, help="the stream's Adam learning rate (default: Stream's)")
    p.add_argument("--queue", type=int, default=None, help="frames waiting at most (default: Stream's)")
    p.add_argument("--guide", choices=("auto", "appearance", "rigid", "off"), default="auto", help="the stream's guide")
    p.add_argument(
        "--seed-level",
        default="auto",
        help="the stream's seeding of the new pairs from the guide: 'auto' (Stream's), 'off', or levels '1' / '1,2'",
    )
    p.add_argument(
        "--max-update", type=float, default=0.6, help="seconds an update may take (Stream's max_update; 0: none)"
    )
    p.add_argument("--offline-steps", type=int, default=None, help="cap the offline fit's steps (default: none)")
    p.add_argument("--no-offline", action="store_true")
    p.add_argument(
        "--no-score",
        action="store_true",
        help="no scoring (its per-point errors grow with the frames): the memory alone",
    )
    p.add_argument("--offline-run", default=None, help="save the offline fit here, or score the one saved there")
    p.add_argument("--sync", action="store_true", help="push each frame when the last is refined (no clock, no drops)")
    p.add_argument("--batch", type=int, default=1, help="--sync: frames offered before each update")
    p.add_argument("--json", default=None, help="write every figure here")
    a = p.parse_args(argv)
    if a.rec is None and a.frames is None:
        a.frames = 300
    rec = recording(a)
    out = {"command": " ".join([os.path.basename(sys.executable), *sys.argv]), "recording": rec, "options": vars(a)}
    out["live"] = L = live(rec, a)
    if not (a.no_offline or a.no_score):
        out["offline"] = offline(rec, L["scored_pairs"], a)
    out["uptime"] = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    out["date"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    out["commit"] = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=os.path.dirname(__file__)
    ).stdout.strip()
    out["machine"] = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores"
    lat = np.asarray(L["latency_s"])
    rss = np.asarray([m for _, m in L["rss_mb"]])
    q = len(rss) // 4
    off = out.get("offline")
    ratio = f"{L['epe_dynamic'] / off['epe_dynamic']:.2f}" if off else "-"
    print(
        "| frames | fps | points | window, budget | median latency | p95 latency | dropped | RSS MB (start, 1/4, end) "
        "| live dyn EPE | offline dyn EPE (steps) | ratio |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    print(
        f"| {L['frames']} | {'sync' if a.sync else f'{a.fps:g}'} | {a.max_points} | {a.window}, {a.budget:g} s | {np.median(lat):.2f} s "
        f"| {np.percentile(lat, 95):.2f} s | {L['dropped']} ({100 * L['dropped'] / L['frames']:.0f} %) "
        f"| {rss[0]:.0f}, {rss[q]:.0f}, {rss[-1]:.0f} | {L['epe_dynamic'] * 1000:.1f} mm "
        f"| {(off['epe_dynamic'] * 1000) if off else float('nan'):.1f} mm ({off['steps'] if off else '-'}) | {ratio} |"
    )
    print(f"{out['machine']}; {out['uptime']}; {out['date']}; commit {out['commit']}")
    u, info = max(L["updates"], 1), L["info"]
    per = ", ".join(
        f"{k[:-8]} {1000 * info.get(k, 0.0) / u:.0f}"
        for k in ("prepare_seconds", "build_seconds", "step_seconds", "result_seconds")
    )
    if "guide_seconds" in info:  # the colour flow runs in a worker thread: its time, and what the update waited for it
        per += f" (guide {1000 * info['guide_seconds'] / u:.0f}, waited {1000 * info.get('guide_wait_seconds', 0.0) / u:.0f})"
    print(
        f"per update (ms): {per}; {L['refined'] / u:.1f} frames and {L['steps'] / u:.1f} steps an update, "
        f"{L['updates']} updates; process CPU {1000 * L['cpu_seconds'] / u:.0f} ms an update; "
        f"TAICHI_FLOW_THREADS={os.environ.get('TAICHI_FLOW_THREADS', '-')}; guide {info.get('guide')}, "
        f"seed {info.get('seed_level')}"
    )
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1, default=float)


if __name__ == "__main__":
    main()
