"""The quality suite: one configuration per preset, no per-recording tuning, on every
recording with ground truth at hand; one table and a JSON file.

Recordings (``SCENES``), each in the ``tune`` split (the defaults may be chosen on them) or the
``report`` split (never looked at while choosing):

- synthetic tabletop scenes of capture/synthetic.py at several seeds, and its stress scenes: a
  small object at 3.3 cm/frame (``pebble``), a garment-like sheet deforming up to 11 cm/frame
  (``sheet``), heavy depth noise with holes, a slow camera pan (5 mm/frame);
- its room scenes through the Kinect-class sensor model (capture/sensor_noise.py: correlated
  depth-dependent noise, flying pixels, projector shadows, dropout), tuned on one seed and
  reported on others: ``garment-real-2f`` (a textured shirt lifted by two hands, one forearm in
  front of it: two frames 1 s apart, ~23 cm of motion, up to ~36 cm, 640x480, 1.1-3.4 m), ``garment-5f``
  (the same lift over 5 frames) and ``body-depth-5f`` (a capsule body walking, ~13 cm/frame,
  depth only, 600x500, 2.3-3.9 m; scored also by the track end error after its 4 frames) and
  ``room-cam-5f`` (a still room filmed by a hand-held camera, 1-2.5 cm and 0.2-0.6 degrees a
  frame: floor, walls, boxes, a desk and a chair on thin legs, poles 2-6 cm thick, 1.5-3.4 m,
  640x480, 5 frames at 10 fps);
  scored at every pixel with ground truth (taichi_flow.scoring.evaluate.evaluate_rgbd: EPE static /
  dynamic, relative, AccS / AccR, per object, tracks);
- the shared Argoverse 2 pair (../shared/data/av2_pair; the official protocol, av2_metrics);
- the shared static RGB-D sequence with camera poses (../shared/data/open3d_rgbd; camera-motion
  EPE, taichi_flow/scoring/camera_motion.py).

Each fit runs the configuration under test until its own stopping rule ends it (or
``--max-seconds``); on the synthetic tune scenes the dynamic EPE at the fitted points is logged
every ``--curve-every`` steps, and the table's ``stop/best`` column is the stopped fit's EPE
over the best EPE on its curve (the goal: within 5 %).

    TAICHI_FLOW_THREADS=1 .venv/bin/python benchmarks/quality_suite.py --split all \\
        --json benchmarks/results/quality_suite.json

Options: --field auto|grid|mlp, --preset auto|fixed (fixed: the sensor's preset without the
motion estimate), --scenes NAME,... , --objective KEY=VALUE (ObjectiveConfig overrides, e.g. the
priors' weights). Figures, never assertions.

Each row also shows the tracks queried at frame 0 on the moving objects, scored at the last
fitted frame (``end``: mean / median error, % within 5 cm) and what each guide reported in the
run's history.json ``guide`` block (``guide``: its coverage of the points and its seconds). A
scene whose fit is refused (e.g. every point outside the preprocessing's depth range) is
listed with the refusal instead of figures.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
SHARED = os.environ.get("TAICHI_FLOW_SHARED", os.path.join(os.path.dirname(ROOT), "shared"))

FRAMES, W, H = 8, 320, 240
DEFAULT_OBJECTS = ("box", "ball", "cloth", "rod")
ROOM_SENSOR = {"axial_mm": 1.2}  # the room-cam scenes' sensor (capture.sensor_noise.SensorModel fields)

# name -> (split, renderer options); "real" scenes are read from ../shared/data
SCENES = {
    "tabletop-s0": ("tune", dict(seed=0)),
    "fast-small-s1": ("tune", dict(seed=1, objects=("box", "pebble"))),
    "garment-s2": ("tune", dict(seed=2, objects=("sheet",))),
    "tabletop-s5": ("report", dict(seed=5)),
    "fast-small-s6": ("report", dict(seed=6, objects=DEFAULT_OBJECTS + ("pebble",))),
    "garment-s7": ("report", dict(seed=7, objects=("sheet", "box"))),
    "noisy-holes-s8": ("report", dict(seed=8, noise=3.0, holes=0.15)),
    "pan-s9": ("report", dict(seed=9, pan=0.075)),
    # more seeds of the fast pebble: beside the box alone, and among the four default objects
    "fast-small-s16": ("report", dict(seed=16, objects=("box", "pebble"))),
    "fast-small-s17": ("report", dict(seed=17, objects=DEFAULT_OBJECTS + ("pebble",))),
    # like the real garment pair: two frames, the sheet already lifted, ~25 cm of motion
    "garment-2f-s12": ("report", dict(seed=12, objects=("sheet",), frames=2, fps=5.0, start=0.1)),
    # the room scenes (the scene's own frames, size and sensor="kinect"): tune on one seed,
    # report on the others
    "garment-real-2f-s21": ("tune", dict(scene="garment", seed=21)),
    "garment-real-2f-s22": ("report", dict(scene="garment", seed=22)),
    "garment-real-2f-s23": ("report", dict(scene="garment", seed=23)),
    "garment-5f-s24": ("tune", dict(scene="garment", seed=24, frames=5, fps=4.0)),
    "garment-5f-s25": ("report", dict(scene="garment", seed=25, frames=5, fps=4.0)),
    "body-depth-5f-s31": ("tune", dict(scene="body", seed=31)),
    "body-depth-5f-s32": ("report", dict(scene="body", seed=32)),
    "body-depth-5f-s33": ("report", dict(scene="body", seed=33)),
    # the walking body from three more points of its gait (start: the scene time of frame 0; the
    # seeds above all start at 0 and differ only in the sensor's noise): a swing foot moves 30-47 cm
    # a frame in the later pairs instead of the first
    "body-depth-5f-s51": ("report", dict(scene="body", seed=51, start=0.28)),
    "body-depth-5f-s52": ("report", dict(scene="body", seed=52, start=0.56)),
    "body-depth-5f-s53": ("report", dict(scene="body", seed=53, start=0.83)),
    # the 5-frame garment seen by a depth-only sensor (no color/): the deformation graph alone, as
    # on the body; report only (nothing was tuned on it)
    "garment-depth-5f-s26": ("report", dict(scene="garment", seed=26, frames=5, fps=4.0, color=False)),
    "garment-depth-5f-s27": ("report", dict(scene="garment", seed=27, frames=5, fps=4.0, color=False)),
    # a still room filmed by a hand-held camera (the flow is the camera's motion, ~1 cm/frame),
    # with thin structures (poles, table and chair legs 2-6 cm thick), its axial noise half the
    # sensor model's default (whose 2 cm at 3 m swamps the ~1 cm motion). All three are report
    # rows: as tune rows (s41, s42) the confidence's refit lowered open3d-rgbd's AUROC
    # (BENCHMARKS.md, "Flow confidence")
    "room-cam-5f-s41": ("report", dict(scene="room", seed=41, sensor_options=ROOM_SENSOR)),
    "room-cam-5f-s42": ("report", dict(scene="room", seed=42, sensor_options=ROOM_SENSOR)),
    "room-cam-5f-s43": ("report", dict(scene="room", seed=43, sensor_options=ROOM_SENSOR)),
    "av2-pair": ("report", "av2_pair"),
    "open3d-rgbd": ("report", "open3d_rgbd"),
}


def render_scene(name, cache):
    from capture import synthetic

    split, opts = SCENES[name]
    path = os.path.join(cache, name)
    if not os.path.isdir(path):
        base = {"frames": FRAMES, "width": W, "height": H} if opts.get("scene", "tabletop") == "tabletop" else {}
        synthetic.render(path, **{**base, **opts})
    return path


def track_end_errors(run, rec_path, within=0.05) -> dict:
    """Tracks queried at recording frame 0 on the moving objects (not objects.json's static
    ones), visible in the last fitted frame: their end error there (mean, median, fraction
    within ``within`` metres), the field's tracks against gt/tracks.npz. {} without tracks."""
    from capture.groundtruth import load_gt
    from taichi_flow.analysis.tracks import track

    gt = load_gt(rec_path)
    if gt.tracks is None:
        return {}
    fr = list(run.sequence.recording_frames)
    G = gt.tracks
    if fr[0] != 0:
        return {}
    static_ids = [k for k, n in gt.object_names().items() if n in set(gt.objects.get("static", []))]
    q = (np.asarray(G["query_frame"]) == 0) & ~np.isin(np.asarray(G["label"]), static_ids)
    q &= np.asarray(G["visible"])[fr[-1]]
    if not q.any():
        return {}
    pred = track(run.field, run.units, run.num_frames, np.asarray(G["points"])[0, q], 0, poses=run.poses)
    err = np.linalg.norm(pred[-1] - np.asarray(G["points"])[fr[-1], q], axis=1)
    err[~np.isfinite(err)] = np.inf
    return {
        "end_frames": int(fr[-1]),
        "end_mean": float(np.mean(err)),
        "end_median": float(np.median(err)),
        "end_within_5cm": float(np.mean(err < within)),
        "end_tracks": int(q.sum()),
    }


def guide_summary(history) -> dict:
    """{guide name: {coverage, seconds, ...}} from history.json's ``guide`` block, whatever
    guides it holds: with a ``guides`` list (chained guides) each listed guide's own block, and
    the chain's totals as ``all``; a flat block without one (the rigid guide alone: coverage,
    seconds, clusters) is ``rigid``; flat keys such as ``nonrigid_coverage`` are guides too."""
    g = (history or {}).get("guide")
    if not isinstance(g, dict):
        return {}
    keep = ("coverage", "seconds", "clusters", "moving")

    def nums(d):
        return {
            k: v
            for k, v in d.items()
            if (k in keep or k.endswith(("_coverage", "_seconds")))
            and isinstance(v, (int, float))
            and not isinstance(v, bool)
        }

    out = {}
    listed = g.get("guides") if isinstance(g.get("guides"), list) else None
    for k, v in g.items():
        if isinstance(v, dict) and k != "warm_start" and (listed is None or k in listed) and nums(v):
            out[k] = nums(v)
    flat = {k: v for k, v in g.items() if k in keep and isinstance(v, (int, float)) and not isinstance(v, bool)}
    if flat:
        name = "all" if listed is not None else str(g.get("kind", g.get("name", "rigid")))
        out = {name: flat, **{k: v for k, v in out.items() if k != name}} if name not in out else out
    for k, v in g.items():  # flat keys such as appearance_coverage, nonrigid_seconds
        if isinstance(v, (int, float)) and not isinstance(v, bool) and k.endswith(("_coverage", "_seconds")):
            name, _, what = k.rpartition("_")
            out.setdefault(name, {})[what] = v
    return out


def _guide_text(gs) -> str:
    parts = []
    for name, d in gs.items():
        t = [f"{100 * d['coverage']:.1f}%"] if "coverage" in d else []
        t += [f"{d['seconds']:.1f}s"] if "seconds" in d else []
        t += [f"(+{d['flow_seconds']:.1f}s reading)"] if "flow_seconds" in d else []
        t += [f"{int(d['clusters'])}cl"] if "clusters" in d else []
        parts.append(f"{name} " + " ".join(t))
    return "guide " + ", ".join(parts) if parts else ""


def _gt_at_points(rec_path, seq):
    """Per fitted frame: GT flow (N, 3) m at each fitted point's pixel, from gt/ (exact)."""
    out = []
    for i in range(len(seq) - 1):
        g = np.load(os.path.join(rec_path, "gt", f"flow_{i:06d}.npy"))
        out.append(g[seq.pixels[i][:, 0], seq.pixels[i][:, 1]])
    return out


def make_curve(rec_path, every):
    """A fit callback logging the dynamic EPE (>= 2 mm/frame, at the fitted points) every
    ``every`` steps; the list of (step, epe_m) is filled in place."""
    from taichi_flow.units import time_feature

    curve, cache = [], {}

    def cb(step, field, info, force=False):
        if step % every and not force:
            return False
        seq, units = cache["seq"], cache["units"]
        if "gt" not in cache:
            cache["gt"] = _gt_at_points(rec_path, seq)
        T, errs = len(seq), []
        for i, g in enumerate(cache["gt"]):
            pred = field.evaluate(units.to_model(seq.points[i]), time_feature(i, T), +1.0) / units.scale
            ok = np.isfinite(g).all(1) & (np.linalg.norm(g, axis=1) >= 0.002)
            errs.append(np.linalg.norm(pred[ok] - g[ok], axis=1))
        curve.append((step, float(np.concatenate(errs).mean())))
        return False

    return curve, cache, cb


def fit_config(args, sensor):
    from taichi_flow.fitting.loop import FitConfig
    from taichi_flow.engine.objective import ObjectiveConfig

    preset = "auto" if args.preset == "auto" else sensor
    obj = ObjectiveConfig(**args.objective_overrides)
    extra = {
        k: v
        for k, v in (
            ("guide_weight", args.guide_weight),
            ("guide_final_weight", args.guide_final),
            ("radii", args.radii),
        )
        if v is not None
    }
    return FitConfig(
        preset=preset,
        field=args.field,
        progress=False,
        max_seconds=args.max_seconds,
        objective=obj,
        seed=0,
        stop=args.stop,
        guide=args.guide,
        **extra,
    )


def run_scene(name, args, cache):
    from taichi_flow.app import pipeline
    from taichi_flow.fitting.loop import fit, resolve
    from taichi_flow.scoring.evaluate import evaluate_av2, evaluate_rgbd
    from taichi_flow.runs.run import load_run

    split, opts = SCENES[name]
    real = isinstance(opts, str)
    if real:
        path = os.path.join(SHARED, "data", opts)
        if not os.path.isdir(path):
            return {"scene": name, "split": split, "skipped": f"{path} not found"}
        seq, rec = pipeline.open_input(path, **_preprocess(args, opts == "open3d_rgbd"))
    else:
        path = render_scene(name, cache)
        seq, rec = pipeline.open_input(path, **_preprocess(args, True))
    sensor = "lidar" if opts == "av2_pair" else "tabletop"
    cfg = resolve(fit_config(args, sensor), seq)
    curve, cc, cb = ([], {}, None)
    if not real and split == "tune" and args.curve_every:
        curve, cc, cb = make_curve(path, args.curve_every)
    out = tempfile.mkdtemp(prefix=f"qs-{name}-", dir=cache)
    run_dir = os.path.join(out, "run")

    def callback(step, field, info):
        if cb is None:
            return False
        if "seq" not in cc:
            cc["seq"], cc["units"] = _fitted(run_dir, seq, cfg)
        return cb(step, field, info)

    t0 = time.perf_counter()
    res = fit(seq, cfg, out=run_dir, callback=callback if cb else None)
    seconds = time.perf_counter() - t0
    run = load_run(run_dir)
    guides = guide_summary(res.history)
    row = {
        "scene": name,
        "split": split,
        "preset": res.config.preset,
        "field": res.config.field,
        "steps": res.steps,
        "seconds": seconds,
        "stop": res.stop_reason,
        "auto": res.config.auto,
        "radii_m": res.config.radii,
        "stages": res.history.get("stages"),
        "points": int(np.mean(res.sequence.num_points)),
        "frames": len(res.sequence),
        "guides": guides,
    }
    if cb is not None:
        if not curve or curve[-1][0] != res.steps:  # the stopped fit's own EPE
            cb(res.steps, res.field, {}, force=True)
        row["curve"] = curve
        best = min(e for _, e in curve)
        row["stop_over_best"] = curve[-1][1] / best
    if opts == "av2_pair":
        m = evaluate_av2(run, path)
        row.update(
            epe_dynamic=m["official"]["epe_dynamic"],
            epe_static=m["official"]["epe_static"],
            dyn_norm=m["dynamic_normalized_epe"],
            threeway=m["threeway_epe"],
            acc_s=m["acc_strict"],
            acc_r=m["acc_relaxed"],
            unit="m",
            acc_r_dynamic=m["official"]["acc_relaxed_dynamic"],
            acc_s_dynamic=m["official"]["acc_strict_dynamic"],
        )
    elif opts == "open3d_rgbd":
        from taichi_flow.scoring.camera_motion import score_camera_motion

        m = score_camera_motion(run, rec.poses)["camera_motion"]
        row.update(camera_epe=m["epe"], zero_flow=m["zero_flow_epe"], rel=m["relative_epe"], unit="m")
    else:
        m = evaluate_rgbd(run, path)
        f = m["flow"]
        row.update(
            epe_dynamic=f["epe_dynamic"],
            epe_static=f["epe_static"],
            rel=f["rel_dynamic"],
            acc_s=f["acc_strict"],
            acc_r=f["acc_relaxed"],
            unit="m",
        )
        po = f.get("per_object") or {}
        row["per_object"] = {v["name"]: v.get("epe_moving", v.get("epe")) for v in po.values() if v.get("foreground")}
        if "tracks" in m:
            row["track_median"] = m["tracks"]["track_median_error"]
        row.update(track_end_errors(run, path))
    return row


def score_run(run_dir, rec_path) -> dict:
    """A table row for a run folder fitted elsewhere (e.g. by the plain CLI) on a synthetic
    recording: the same figures as run_scene's, the fit's steps, stop and seconds from its
    history.json."""
    from taichi_flow.scoring.evaluate import evaluate_rgbd
    from taichi_flow.runs.run import load_run

    run = load_run(run_dir)
    h = run.history or {}
    m = evaluate_rgbd(run, rec_path)
    f = m["flow"]
    po = f.get("per_object") or {}
    cfg = run.config or {}
    row = {
        "scene": os.path.basename(os.path.normpath(rec_path)),
        "split": "-",
        "preset": str((cfg.get("fit") or {}).get("preset", "?")),
        "field": str((cfg.get("field") or {}).get("kind", "?")),
        "steps": int(sum(h.get("epoch_steps") or [0])),
        "seconds": float(sum(h.get("epoch_seconds") or [0.0])),
        "stop": str(h.get("stop_reason", "?")),
        "guides": guide_summary(h),
        "epe_dynamic": f["epe_dynamic"],
        "epe_static": f["epe_static"],
        "rel": f["rel_dynamic"],
        "acc_s": f["acc_strict"],
        "acc_r": f["acc_relaxed"],
        "unit": "m",
        "per_object": {v["name"]: v.get("epe_moving", v.get("epe")) for v in po.values() if v.get("foreground")},
    }
    if "tracks" in m:
        row["track_median"] = m["tracks"]["track_median_error"]
    row.update(track_end_errors(run, rec_path))
    return row


def _preprocess(args, is_rgbd):
    """The preprocessing a plain CLI fit applies (--preset auto: presets.auto_preprocess)."""
    from taichi_flow.fitting import presets

    kw = presets.auto_preprocess(is_rgbd) if args.preset == "auto" else {}
    if args.remove_plane and is_rgbd:
        kw["remove_plane"] = True
    return kw


def _fitted(run_dir, seq, cfg):
    """The fitted points (after the point cap) and units, as the fit makes them."""
    from taichi_flow.fitting.loop import cap_points, make_units

    s = cap_points(seq, cfg.points_cap, cfg.seed)
    return s, make_units(s, cfg)


def _mm(v):
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v * 1000:.1f}"


def format_table(rows) -> str:
    head = (
        f"{'scene':20} {'split':6} {'preset/field':16} {'EPE dyn':>8} {'EPE st':>7} {'rel':>5} {'AccS':>5} "
        f"{'AccR':>5} {'track':>6} {'steps':>5} {'s':>5} {'stop':>9} {'stop/best':>9}  per object (mm)"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        if "skipped" in r:
            lines.append(f"{r['scene']:20} {r['split']:6} skipped: {r['skipped']}")
            continue
        pf = f"{r['preset']}/{r['field']}"
        if "camera_epe" in r:
            vals = f"{'cam ' + _mm(r['camera_epe']):>8} {'-':>7} {r['rel']:5.2f} {'-':>5} {'-':>5} {'-':>6}"
        elif r.get("unit") == "m" and "dyn_norm" in r:
            vals = (
                f"{r['epe_dynamic']:7.3f}m {r['epe_static']:6.3f}m {r['dyn_norm']:5.2f} {r['acc_s']:5.2f} "
                f"{r['acc_r']:5.2f} {'-':>6}"
            )
        else:
            vals = (
                f"{_mm(r['epe_dynamic']):>8} {_mm(r['epe_static']):>7} {r['rel']:5.2f} {r['acc_s']:5.2f} "
                f"{r['acc_r']:5.2f} {_mm(r.get('track_median')):>6}"
            )
        sb = f"{r['stop_over_best']:.3f}" if "stop_over_best" in r else "-"
        po = ", ".join(f"{k} {_mm(v)}" for k, v in (r.get("per_object") or {}).items())
        if "threeway" in r:
            po = (
                f"threeway {r['threeway']:.3f} m, dynamic AccS/AccR {r.get('acc_s_dynamic', float('nan')):.2f}"
                f"/{r.get('acc_r_dynamic', float('nan')):.2f}"
            )
        if "end_mean" in r:
            po += (
                f"; end@{r['end_frames']} {100 * r['end_mean']:.1f}/{100 * r['end_median']:.1f} cm "
                f"{100 * r['end_within_5cm']:.0f}%<5cm"
            )
        gt = _guide_text(r.get("guides") or {})
        if gt:
            po += "; " + gt
        lines.append(
            f"{r['scene']:20} {r['split']:6} {pf:16} {vals} {r['steps']:5d} {r['seconds']:5.0f} "
            f"{r['stop']:>9} {sb:>9}  {po}"
        )
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--split", choices=("tune", "report", "all"), default="tune")
    p.add_argument("--scenes", default=None, help="comma-separated scene names (default: the split's)")
    p.add_argument("--field", default="auto", choices=("auto", "grid", "mlp"))
    p.add_argument("--preset", default="auto", choices=("auto", "fixed"))
    p.add_argument("--stop", default="plateau", choices=("plateau", "epochs"))
    p.add_argument("--guide", default="auto", choices=("auto", "rigid", "off"))
    p.add_argument(
        "--radii",
        type=float,
        nargs="+",
        default=None,
        help="FitConfig.radii (metres, widest first) instead of the motion rule's",
    )
    p.add_argument("--guide-weight", type=float, default=None, help="FitConfig.guide_weight (default: its own)")
    p.add_argument("--guide-final", type=float, default=None, help="FitConfig.guide_final_weight")
    p.add_argument("--remove-plane", action="store_true", help="RGB-D scenes: remove the table plane")
    p.add_argument("--objective", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--max-seconds", type=float, default=240.0, help="per fit (default 240)")
    p.add_argument("--curve-every", type=int, default=25, help="EPE curve interval in steps (tune scenes)")
    p.add_argument("--cache", default=os.path.join(tempfile.gettempdir(), "taichi-flow-quality"))
    p.add_argument("--json", default=None, help="write the rows here")
    p.add_argument(
        "--score",
        nargs=2,
        metavar=("RUN", "REC"),
        default=None,
        help="fit nothing: score the run folder RUN (e.g. of a plain `taichi-flow fit REC --out RUN`) "
        "against the synthetic recording REC as a row of the table: EPE, per object, track end "
        "error, guides (its history.json)",
    )
    args = p.parse_args(argv)
    if args.score:
        row = score_run(*args.score)
        print(format_table([row]))
        print(json.dumps(row, indent=1, default=float))
        return
    args.objective_overrides = {k: json.loads(v) for k, _, v in (kv.partition("=") for kv in args.objective)}
    names = (
        args.scenes.split(",")
        if args.scenes
        else [n for n, (s, _) in SCENES.items() if args.split == "all" or s == args.split]
    )
    os.makedirs(args.cache, exist_ok=True)
    rows = []
    for n in names:
        try:
            rows.append(run_scene(n, args, args.cache))
        except Exception as e:  # a refused fit (e.g. nothing left after preprocessing) is a result too
            from taichi_flow.app.cli import _user_errors

            if not isinstance(e, _user_errors() + (ValueError,)):
                raise
            rows.append({"scene": n, "split": SCENES[n][0], "skipped": f"refused: {e}"})
        print(format_table(rows[-1:]).splitlines()[-1], flush=True)
    print()
    print(format_table(rows))
    if args.json:
        from capture.files import atomic_write_text

        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        atomic_write_text(
            args.json,
            json.dumps({"args": {k: v for k, v in vars(args).items()}, "rows": rows}, indent=1, default=float),
        )


if __name__ == "__main__":
    main()
