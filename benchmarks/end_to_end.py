"""Where does a plain fit's time go? ``taichi-flow fit REC --out RUN`` run as a user runs it (a
subprocess, default options) on recordings this script makes or finds, the whole command timed,
and each phase read back from RUN/history.json's ``phases`` (docs/formats.md). Prints one
markdown table: recording, whole command seconds, its CPU seconds (user + sys: the figure that
survives a loaded machine), each phase, steps, converged?, and the plateau estimate's accuracy
at 10 % of the steps (history.json's ``estimates``).

Recordings:
- ``tabletop-30``: ``taichi-flow synth REC --frames 30`` (640x480, synthetic, ground truth);
- ``av2-pair``: the shared Argoverse 2 LiDAR pair (../shared/data/av2_pair), when present;
- ``lidar-74k``: a denser LiDAR pair with fast movers, when the AV2 pair is present: its two sweeps
  with the ground kept (about 71k points each) and six car-sized boxes moving 1.0-1.5 m per frame
  (``lidar_static.py``'s boxes), written as a point-cloud folder: like a held-out pair of 60-100k
  points with vehicles at 10-15 m/s;
- ``rgbd-pair``: a two-frame RGB-D pair (the shared garment pair, ../shared/data/garment_pair_nogt,
  when present, else ``synth --frames 2``);
- ``long-300``: ``synth --frames 300`` fitted with ``--chunk 60`` (skip it with ``--skip-long``).

    python benchmarks/end_to_end.py [--work DIR] [--skip-long] [--only NAME ...] [--arch cpu|cuda]
        [--baseline CHECKOUT]

``--baseline CHECKOUT``: a checkout of another commit (``git worktree add /tmp/base COMMIT``);
each recording is then fitted by it too, right before today's code, from the same recording
(its rows are marked ``@ base``), so the two are measured in one run on one machine.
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

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED = os.path.join(ROOT, "..", "shared", "data")
PHASES = (
    "open_preprocess",
    "motion_estimate",
    "prepare",
    "guide",
    "warm_start",
    "first_step",
    "steps",
    "flow",
    "tracks",
    "metrics",
    "cost_png",
    "rrd",
)
HEAD = {
    "open_preprocess": "read+pre",
    "motion_estimate": "motion",
    "prepare": "prepare",
    "guide": "guide",
    "warm_start": "warm start",
    "first_step": "compile+1st step",
    "steps": "steps",
    "flow": "flow",
    "tracks": "tracks",
    "metrics": "metrics",
    "cost_png": "cost.png",
    "rrd": ".rrd",
}


def tf(*args, root: str = ROOT, **kw):
    """``taichi-flow ARGS`` of the checkout ``root`` (its CLI module where it lives at that commit)."""
    module = (
        "taichi_flow.app.cli"
        if os.path.exists(os.path.join(root, "taichi_flow", "app", "cli.py"))
        else "taichi_flow.cli"
    )
    return subprocess.run(
        [sys.executable, "-m", module, *map(str, args)],
        cwd=root,
        text=True,
        # the checkout first, then what the caller's PYTHONPATH had (the device check's installed wheels)
        env={**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")]))},
        **kw,
    )


def lidar_pair(path: str, seed: int = 0, cars: int = 6, speeds=(1.0, 1.5)) -> str:
    """The ``lidar-74k`` point-cloud folder at ``path`` (module docstring), made once."""
    if os.path.exists(os.path.join(path, "frame_000001.npy")):
        return path
    import numpy as np
    from scipy.spatial import cKDTree

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import capture
    from lidar_static import CAR, _box_points, _yaw

    rec = capture.open(os.path.join(SHARED, "av2_pair"))
    p0, p1 = (np.asarray(p, np.float64) for p in rec.to_sequence(remove_ground=False).points)
    rng = np.random.default_rng(seed)
    trees = cKDTree(p0), cKDTree(p1)
    ground = float(np.percentile(p0[:, 2], 5))
    placed, tries = [], 0
    while len(placed) < cars and tries < 5000:  # free places: no point within the box and its path
        tries += 1
        c = rng.uniform(-40, 40, 2)
        heading, speed = rng.uniform(-np.pi, np.pi), rng.uniform(*speeds)
        centre = np.array([c[0], c[1], ground + 0.45 + CAR[2] / 2])
        step = _yaw(heading) @ np.array([speed, 0.0, 0.0])
        ok = np.hypot(*c) >= 6 and all(np.linalg.norm(centre[:2] - k[0][:2]) > 8 for k in placed)
        ok = ok and not any(t.query_ball_point(centre + f * step, 3.2) for t in trees for f in (0.0, 0.5, 1.0))
        if ok:
            placed.append((centre, heading, step))
    a = [p0] + [_box_points(c, h, rng) for c, h, _ in placed]
    b = [p1] + [_box_points(c + st, h, rng) for c, h, st in placed]
    os.makedirs(path, exist_ok=True)
    for i, pts in enumerate((a, b)):
        np.save(os.path.join(path, f"frame_{i:06d}.npy"), np.concatenate(pts).astype(np.float32))
    return path


def recordings(work: str, skip_long: bool) -> list:
    """[(name, path, extra fit args)], making the synthetic ones under ``work``."""
    out = []

    def synth(name, *args):
        path = os.path.join(work, name)
        if not os.path.exists(os.path.join(path, "meta.json")):
            shutil.rmtree(path, ignore_errors=True)
            r = tf("-q", "synth", path, *args, capture_output=True)
            if r.returncode:
                raise SystemExit(f"synth {name} failed: {r.stderr.strip()}")
        return path

    out.append(("tabletop-30", synth("tabletop-30", "--frames", 30), []))
    av2 = os.path.join(SHARED, "av2_pair")
    if os.path.isdir(av2):
        out.append(("av2-pair", av2, []))
        out.append(("lidar-74k", lidar_pair(os.path.join(work, "lidar-74k")), []))
    garment = os.path.join(SHARED, "garment_pair_nogt")
    out.append(("rgbd-pair", garment if os.path.isdir(garment) else synth("rgbd-pair", "--frames", 2), []))
    if not skip_long:
        out.append(("long-300", synth("long-300", "--frames", 300), ["--chunk", 60]))
    return out


def at_ten_percent(h: dict):
    """(expected total steps / real steps, expected total seconds / real steps seconds) of the
    first estimate at or past 10 % of the steps; None without estimates (chunked: chunk 0's)."""
    est = h.get("estimates") or []
    n, secs = len(h.get("step_cost") or []), h.get("seconds")
    if not est or not n or not secs:
        return None
    e = next((e for e in est if e[0] >= 0.1 * n), None)
    if e is None:
        return None
    return e[2] / n, e[3] / secs


def fit_one(name: str, path: str, extra: list, work: str, arch: str, root: str = ROOT, tag: str = "") -> dict:
    name = name + tag
    run = os.path.join(work, "runs", name)
    shutil.rmtree(run, ignore_errors=True)
    args = ["fit", path, "--out", run, *extra] + (["--arch", arch] if arch else [])
    t0, ru0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
    r = tf(*args, root=root, capture_output=True)
    wall = time.perf_counter() - t0
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (ru.ru_utime - ru0.ru_utime) + (ru.ru_stime - ru0.ru_stime)  # the command's user + sys
    with open(os.path.join(work, f"{name}.log"), "w") as f:
        f.write(r.stdout + "\n---- stderr ----\n" + r.stderr)
    if r.returncode:
        return {"name": name, "wall": wall, "cpu": cpu, "error": (r.stderr.strip().splitlines() or ["?"])[-1]}
    with open(os.path.join(run, "history.json")) as f:
        h = json.load(f)
    ph = h.get("phases") or {}
    if h.get("chunks") and os.path.exists(os.path.join(run, "chunk_000", "history.json")):
        with open(os.path.join(run, "chunk_000", "history.json")) as f:
            first = json.load(f)
    else:
        first = h
    return {
        "name": name,
        "wall": wall,
        "cpu": cpu,
        "phases": ph,
        "steps": len(h.get("step_cost") or []),
        "stop": h.get("stop_reason"),
        "ten": at_ten_percent(first),
        "chunks": len(h.get("chunks") or []) or None,
    }


def table(rows: list) -> str:
    cols = [p for p in PHASES if any(p in (r.get("phases") or {}) for r in rows)]
    head = (
        ["recording", "whole command s", "CPU s"]
        + [HEAD[c] + " s" for c in cols]
        + ["guide + warm start", "steps", "converged?", "estimate at 10 % (steps, s)"]
    )
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['name']} | {r['wall']:.1f} | failed: {r['error']} |")
            continue
        cells = [
            r["name"] + (f" ({r['chunks']} chunks)" if r.get("chunks") else ""),
            f"{r['wall']:.1f}",
            f"{r['cpu']:.1f}",
        ]
        for c in cols:
            v = r["phases"].get(c)
            cells.append("-" if v is None else (f"{v['seconds']:.1f}" if isinstance(v, dict) else f"{v:.1f}"))
        gw = sum(r["phases"].get(c) or 0.0 for c in ("guide", "warm_start"))
        cells.append(f"{100 * gw / r['wall']:.0f} %")
        cells.append(str(r["steps"]))
        cells.append("yes" if r["stop"] == "converged" else f"no ({r['stop']})")
        t = r.get("ten")
        cells.append("-" if t is None else f"{t[0]:.2f}x, {t[1]:.2f}x")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--work", default="/tmp/taichi-flow-end-to-end", help="recordings and runs go here")
    p.add_argument("--skip-long", action="store_true", help="leave out the 300-frame chunked recording")
    p.add_argument("--only", nargs="*", help="only these recordings (names as in the table)")
    p.add_argument("--arch", default=None, choices=("cpu", "cuda"), help="--arch of the fits (default: fit's)")
    p.add_argument("--baseline", default=None, help="a checkout of another commit, fitted beside today's code")
    a = p.parse_args(argv)
    os.makedirs(a.work, exist_ok=True)
    rows = []
    for name, path, extra in recordings(a.work, a.skip_long):
        if a.only and name not in a.only:
            continue
        print(
            f"{name}: taichi-flow fit {path} --out RUN {' '.join(map(str, extra))}".rstrip(),
            file=sys.stderr,
            flush=True,
        )
        for root in ([os.path.abspath(a.baseline)] if a.baseline else []) + [ROOT]:
            tag = f"{name} @ base" if root != ROOT else name
            rows.append(fit_one(name, path, extra, a.work, a.arch, root=root, tag="-base" if root != ROOT else ""))
            rows[-1]["name"] = tag
            print(f"  {tag}: {rows[-1]['wall']:.1f} s", file=sys.stderr, flush=True)
    print(table(rows))
    print(
        "\nestimate at 10 %: the fit's expected total steps and seconds at the first estimate past 10 % of its "
        "steps, over the real ones (1.00x = exact; a chunked fit: its first chunk's)"
    )


if __name__ == "__main__":
    main()
