#!/usr/bin/env python
"""Which body parts carry a body scene's track error? The rendered walking body
(``taichi-flow synth REC --scene body``, capture/synthetic.py: rigid capsules for the torso,
head, arms and legs) scored per part: each ground-truth track (gt/tracks.npz, queried at frame 0)
is given the part whose rigid motion explains its trajectory best (the part's motion from the
renderer's own vertices, Kabsch per frame); then the track end error of a fitted run, per part
and per frame, and the share of the mean each part carries.

    python benchmarks/body_parts.py score RUN REC [--worst N]
    python benchmarks/body_parts.py fit REC RUN [--revisit 1.0] [FIT OPTIONS]

``--worst N``: the N tracks with the largest end error, each with its error and its true step
length per frame and whether it was visible (a fast foot guessed short at the first pair shows
there as a large first error beside a long first step). ``fit`` runs the plain ``taichi-flow fit REC --out RUN --no-rrd`` with the non-rigid guide's
``NonrigidOptions.revisit`` set (1.0: no pair fitted again; the default: the guide's own).
Figures only.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def part_motions(rec):
    """{part: slice of the body's vertices}, and the vertices (V, 3) per frame in camera metres."""
    from capture import synthetic

    meta = json.load(open(os.path.join(rec, "meta.json")))["synthetic"]
    if meta.get("scene") != "body":
        raise SystemExit(f"{rec}: not a body scene (meta.json synthetic.scene = {meta.get('scene')!r})")
    R, C = np.array(meta["camera_R_wc"]), np.array(meta["camera_center_m"])
    body = synthetic._make_body()
    sl = next(c.cell_contents for c in body.motion.__closure__ if isinstance(c.cell_contents, dict))
    V = [body.at(meta["start_s"] + i / meta["fps"]) for i in range(meta["frames"])]
    return {k: v[0] for k, v in sl.items()}, [(v - C) @ R.T for v in V]


def _kabsch(A, B):
    ma, mb = A.mean(0), B.mean(0)
    U, _, Vt = np.linalg.svd((A - ma).T @ (B - mb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    return Vt.T @ D @ U.T, ma, mb


def track_parts(rec, P):
    """The part of each track (points P (T, Q, 3) camera metres): the least mean distance between
    its trajectory and the part's rigid motion of its frame-0 point (plus a tenth of its distance
    to the part's frame-0 vertices, which breaks ties between parts at rest together)."""
    from scipy.spatial import cKDTree

    parts, V = part_motions(rec)
    names, cost = list(parts), []
    for n in names:
        s = parts[n]
        e = np.zeros(P.shape[1])
        for i in range(1, len(V)):
            R, ma, mb = _kabsch(V[0][s], V[i][s])
            e += np.linalg.norm((P[0] - ma) @ R.T + mb - P[i], axis=1)
        cost.append(e / (len(V) - 1) + 0.1 * cKDTree(V[0][s]).query(P[0])[0])
    return np.array(names)[np.argmin(cost, 0)]


def _cm(v):
    return " ".join(f"{100 * float(x):.1f}" for x in v)


def score(run_dir, rec, worst=0):
    from capture.groundtruth import load_gt
    from taichi_flow.analysis.tracks import track
    from taichi_flow.runs.run import load_run

    run, gt = load_run(run_dir), load_gt(rec)
    G, fr = gt.tracks, list(run.sequence.recording_frames)
    static = [k for k, n in gt.object_names().items() if n in set(gt.objects.get("static", []))]
    q = (np.asarray(G["query_frame"]) == 0) & ~np.isin(np.asarray(G["label"]), static)
    q &= np.asarray(G["visible"])[fr[-1]]
    P = np.asarray(G["points"])[fr][:, q]
    pred = track(run.field, run.units, run.num_frames, P[0], 0, poses=run.poses)
    err = np.linalg.norm(pred - P, axis=2)  # (T, tracks)
    names = track_parts(rec, P)
    end = err[-1]
    print(
        f"{run_dir}: {q.sum()} tracks, after {fr[-1]} frames mean {end.mean() * 100:.1f} cm, median "
        f"{np.median(end) * 100:.1f} cm, {np.mean(end < 0.05) * 100:.0f} % within 5 cm; per frame mean "
        f"{_cm(err.mean(1))} cm"
    )
    print(f"{'part':9} {'tracks':>6} {'mean':>6} {'median':>6} {'share':>6}  per frame mean (cm)")
    for n in sorted(set(names)):
        m = names == n
        print(
            f"{n:9} {m.sum():6d} {end[m].mean() * 100:6.1f} {np.median(end[m]) * 100:6.1f} "
            f"{end[m].sum() / end.sum() * 100:5.1f}%  {_cm(err[:, m].mean(1))}"
        )
    if worst > 0:
        step = np.linalg.norm(np.diff(P, axis=0), axis=2)
        vis = np.asarray(G["visible"])[fr][:, q]
        print(f"the {min(worst, len(end))} worst tracks: part, end error; per frame error | true step (cm); visible")
        for i in np.argsort(-end)[:worst]:
            print(
                f"{names[i]:9} {end[i] * 100:6.1f}  {_cm(err[:, i])} | {_cm(step[:, i])}; "
                f"{''.join('1' if v else '0' for v in vis[:, i])}"
            )


def fit(rec, run_dir, revisit, rest):
    import dataclasses

    from taichi_flow.app.cli import main as cli
    from taichi_flow.fitting.guides import nonrigid

    if revisit is not None:
        own = nonrigid.options_for
        nonrigid.options_for = lambda *a, **k: dataclasses.replace(own(*a, **k), revisit=revisit)
    return cli(["fit", rec, "--out", run_dir, "--no-rrd", *rest])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("score")
    s.add_argument("run")
    s.add_argument("rec")
    s.add_argument("--worst", type=int, default=0, help="print the N tracks with the largest end error")
    f = sub.add_parser("fit")
    f.add_argument("rec")
    f.add_argument("run")
    f.add_argument("--revisit", type=float, default=None)
    a, rest = p.parse_known_args(argv)  # fit: the rest are taichi-flow fit's options
    if rest and a.cmd != "fit":
        p.error(f"unrecognized arguments: {' '.join(rest)}")
    if a.cmd == "score":
        score(a.run, a.rec, a.worst)
        return 0
    return fit(a.rec, a.run, a.revisit, [r for r in rest if r != "--"])


if __name__ == "__main__":
    sys.exit(main())
