"""How well the flow confidence (taichi_flow/analysis/confidence.py) ranks the fitted vectors, on
run folders whose recording has ground truth: per run, the AUROC of the confidence for "this
vector is wrong" (end-point error above the preset's relaxed threshold: 1 cm tabletop, 10 cm
LiDAR; scored as 1 - confidence) and the sparsification curve (mean EPE of the most confident
50 / 80 / 100 % of the vectors) beside the oracle's (the vectors ordered by their true error).
Scored at the fitted points (sequence.npz's, flow.npz's rows) of every frame pair with ground
truth (gt/flow_%06d.npy at the point's pixel; a still scene with camera poses, open3d_rgbd: the
flow the camera's motion implies, ``scoring/camera_motion.py``).

Run folders from the quality suite (its scenes' names and splits, ``quality_suite.SCENES``):

    TAICHI_FLOW_THREADS=1 .venv/bin/python benchmarks/quality_suite.py \\
        --scenes tabletop-s0,fast-small-s1,garment-s2 --cache /tmp/conf --curve-every 0
    .venv/bin/python benchmarks/confidence.py /tmp/conf/qs-*/run            # the table
    .venv/bin/python benchmarks/confidence.py /tmp/conf/qs-*/run --fit      # fit the constants
                                                                            # on the tune runs

``--fit`` fits the logistic's constants on the runs of the ``tune`` split only and prints them
(to paste into the module's COEFFICIENTS) with the table they give. ``cost`` is the seconds the
confidence took over the fit's own seconds (history.json). Figures, never assertions.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))


def scene_split(rec_path: str) -> tuple:
    from quality_suite import SCENES

    path = os.path.normpath(rec_path or "?")
    name = os.path.basename(path)
    for scene, (split, opts) in SCENES.items():  # the real recordings: named by their folder (or its parent's)
        if opts in (name, os.path.basename(os.path.dirname(path))):
            return scene, split
    return name, (SCENES[name][0] if name in SCENES else "-")


def _av2_log(path):
    """The Argoverse 2 log folder at or under ``path``, or None."""
    if os.path.isdir(os.path.join(path, "sensors", "lidar")):
        return path
    if os.path.isdir(path):
        for d in sorted(os.listdir(path)):
            if os.path.isdir(os.path.join(path, d, "sensors", "lidar")):
                return os.path.join(path, d)
    return None


def _av2_errors(run, log_dir):
    """(rows ok (N0,) bool, error (N0,) m) of sweep 0's fitted points against the AV2 flow labels,
    both in the labels' convention (scoring/av2.py), valid non-ground points only."""
    from capture.readers.argoverse import load_av2_labels
    from taichi_flow.scoring.av2 import run_flow_to_label_convention

    labels = load_av2_labels(log_dir)
    keep = np.asarray(run.sequence.point_data["keep_index"][0])
    pred = run_flow_to_label_convention(run, labels, keep_index=keep)[keep]
    gt = np.asarray(labels["flow"], np.float64)[keep]
    ok = np.asarray(labels["valid"], bool)[keep] & ~np.asarray(labels["is_ground"], bool)[keep]
    ok &= np.isfinite(gt).all(1)
    return ok, np.linalg.norm(pred - gt, axis=1)


def collect(run_dir: str, rec_path: str | None = None, coefficients=None) -> dict:
    """One run folder's per-vector features, confidence and true error (frames with ground truth)."""
    import capture
    from capture.groundtruth import load_gt
    from taichi_flow.analysis import confidence as C
    from taichi_flow.runs.run import load_run

    run = load_run(run_dir)
    rec_path = run.find_recording(rec_path, required=True)
    preset = (run.config.get("fit") or {}).get("preset")
    tau = C.relaxed_threshold(preset)
    radius = C.truncation_radius(run.config, run.units)
    seq = run.sequence
    av2 = _av2_log(rec_path)
    rec = None if av2 else capture.open(rec_path, **(seq.meta.get("open_options") or {}))
    fr = seq.recording_frames
    rgbd = rec is not None and seq.intrinsics is not None and seq.pixels is not None
    depths = (lambda i: rec[fr[i]].depth) if rgbd else None
    t0 = time.perf_counter()
    flows = [run.flow(i) for i in range(run.num_frames - 1)]
    t_flow = time.perf_counter() - t0
    t0 = time.perf_counter()
    confs, sigs = C.sequence_confidence(
        run.field,
        run.units,
        seq,
        tau=tau,
        radius=radius,
        poses=run.poses if run.poses is not None else False,
        flows=flows,
        depths=depths,
        coefficients=C.COEFFICIENTS if coefficients is None else coefficients,
        with_signals=True,
    )
    t_conf = time.perf_counter() - t0
    X, err, conf = [], [], []
    if av2:  # the labels are for sweep 0 -> 1
        ok, e = _av2_errors(run, av2)
        X, err, conf = [C.features(sigs[0], tau)[ok]], [e[ok]], [confs[0][ok]]
    from capture.groundtruth import has_gt

    gt = None if av2 or not has_gt(rec_path) else load_gt(rec_path)
    if gt is None and not av2 and getattr(rec, "poses", None) is not None:  # a still scene: the camera's motion
        from taichi_flow.scoring.camera_motion import camera_motion_flow

        for i in range(run.num_frames - 1):
            g = camera_motion_flow(rec.poses, fr[i], seq.points[i].astype(np.float64), fr[i + 1])
            X.append(C.features(sigs[i], tau))
            err.append(np.linalg.norm(flows[i] - g, axis=1))
            conf.append(confs[i])
    elif gt is None and not av2:
        raise ValueError(f"{rec_path}: no ground truth (gt/, AV2 labels or camera poses)")
    for i in range(0 if gt is not None else run.num_frames, run.num_frames - 1):
        if fr[i + 1] != fr[i] + 1:
            continue
        g = gt.flow(fr[i])[seq.pixels[i][:, 0], seq.pixels[i][:, 1]]
        ok = np.isfinite(g).all(1)
        X.append(C.features(sigs[i], tau)[ok])
        err.append(np.linalg.norm(flows[i][ok] - g[ok], axis=1))
        conf.append(confs[i][ok])
    h = run.history or {}
    fit_s = float(h.get("seconds") or sum(h.get("epoch_seconds") or [0.0]))
    name, split = scene_split(rec_path)
    return {
        "scene": name,
        "split": split,
        "run": run_dir,
        "tau": tau,
        "X": np.concatenate(X),
        "err": np.concatenate(err),
        "conf": np.concatenate(conf),
        "conf_seconds": t_conf,
        "flow_seconds": t_flow,
        "fit_seconds": fit_s,
    }


def row(d: dict, coefficients=None) -> dict:
    from taichi_flow.analysis import confidence as C

    conf = d["conf"] if coefficients is None else C.logistic(d["X"], coefficients)
    wrong = d["err"] > d["tau"]
    sp = C.sparsification(d["err"], conf)
    return {
        "scene": d["scene"],
        "split": d["split"],
        "vectors": int(len(d["err"])),
        "wrong": float(wrong.mean()),
        "auroc": C.auroc(1.0 - conf, wrong),
        "epe": dict(zip(("50", "80", "100"), sp["kept"])),
        "oracle": dict(zip(("50", "80", "100"), sp["oracle"])),
        "confident": float(np.mean(conf > C.CONFIDENT)),
        "cost": d["conf_seconds"] / d["fit_seconds"] if d["fit_seconds"] else float("nan"),
        "conf_seconds": d["conf_seconds"],
        "fit_seconds": d["fit_seconds"],
    }


def format_table(rows) -> str:
    head = (
        f"{'scene':20} {'split':6} {'vectors':>7} {'wrong':>6} {'AUROC':>6} "
        f"{'EPE50':>6} {'EPE80':>6} {'EPE100':>6} {'orc50':>6} {'orc80':>6} {'conf>0.5':>8} {'cost':>6}"
    )
    lines = [head + "   (EPE in mm)", "-" * len(head)]
    for r in rows:
        e, o = r["epe"], r["oracle"]
        lines.append(
            f"{r['scene']:20} {r['split']:6} {r['vectors']:7d} {100 * r['wrong']:5.1f}% {r['auroc']:6.3f} "
            f"{1000 * e['50']:6.2f} {1000 * e['80']:6.2f} {1000 * e['100']:6.2f} {1000 * o['50']:6.2f} "
            f"{1000 * o['80']:6.2f} {100 * r['confident']:7.1f}% {100 * r['cost']:5.1f}%"
        )
    return "\n".join(lines)


def format_markdown(rows) -> str:
    """The rows as BENCHMARKS.md's table (EPE in mm)."""
    lines = [
        "| scene | split | vectors | wrong | AUROC | EPE 50 % | EPE 80 % | EPE 100 % | oracle 50 / 80 % | conf > 0.5 | cost |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        e, o = r["epe"], r["oracle"]
        au = "–" if r["auroc"] != r["auroc"] else f"{r['auroc']:.3f}"
        lines.append(
            f"| {r['scene']} | {r['split']} | {r['vectors']:,} | {100 * r['wrong']:.1f} % | {au} | "
            f"{1000 * e['50']:.2f} | {1000 * e['80']:.2f} | {1000 * e['100']:.2f} | "
            f"{1000 * o['50']:.2f} / {1000 * o['80']:.2f} | {100 * r['confident']:.0f} % | {100 * r['cost']:.1f} % |"
        )
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", help="run folders (their recordings must have gt/)")
    p.add_argument("--fit", action="store_true", help="fit the constants on the tune runs and print them")
    p.add_argument("--json", help="write the rows here")
    p.add_argument("--markdown", action="store_true", help="also print the table as Markdown")
    a = p.parse_args(argv)
    data = []
    for r in a.runs:
        try:
            data.append(collect(r))
        except Exception as e:  # a run without ground truth: listed, not scored
            print(f"{r}: skipped ({type(e).__name__}: {e})", file=sys.stderr)
    coef = None
    if a.fit:
        from taichi_flow.analysis import confidence as C

        tune = [d for d in data if d["split"] == "tune"]
        if not tune:
            sys.exit("--fit: no run of a tune scene given")
        # every tune vector weighs the same (fit_coefficients balances the two classes)
        X = np.concatenate([d["X"] for d in tune])
        y = np.concatenate([d["err"] > d["tau"] for d in tune])
        coef = C.fit_coefficients(X, y)
        print("COEFFICIENTS = (" + ", ".join(f"{v:.4g}" for v in coef) + ")")
        print("fitted on: " + ", ".join(sorted({d["scene"] for d in tune})))
    rows = [row(d, coef) for d in data]
    rows.sort(key=lambda r: (r["split"] != "tune", r["scene"]))
    for split in ("tune", "report"):  # every vector of a split's RGB-D scenes together
        part = [d for d in data if d["split"] == split and d["tau"] == 0.01]
        if len(part) > 1:
            pooled = {
                "scene": f"{split}, pooled",
                "split": split,
                "tau": 0.01,
                **{k: np.concatenate([d[k] for d in part]) for k in ("X", "err", "conf")},
                **{k: sum(d[k] for d in part) for k in ("conf_seconds", "fit_seconds")},
            }
            rows.append(row(pooled, coef))
    print(format_table(rows))
    if a.markdown:
        print(format_markdown(rows))
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"rows": rows, "coefficients": None if coef is None else list(map(float, coef))}, f, indent=1)


if __name__ == "__main__":
    main()
