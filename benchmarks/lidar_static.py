"""Static points on LiDAR: a second LiDAR-like pair with per-point ground truth, built from the
shared Argoverse 2 pair (../shared/data/av2_pair).

The AV2 pair's two real sweeps (read and preprocessed as a plain ``fit`` reads them: ego-motion
compensated, ground removed, cropped) keep their static structure; every point within
``CLEAR`` metres of a labelled dynamic point of sweep 0 is removed from both sweeps, and in their
place (and at a few more free places) rigid vehicles (boxes of car size, only the faces towards
the sensor sampled, afresh in each sweep, density falling with range) move 0.5-1.5 m per frame
with a small yaw: faster than the pair's own movers (mean 0.66 m), like a held-out pair with
vehicles at 5-15 m/s (``--fleet mixed``: cars, vans, 10 m trucks and cyclists, vehicles up to
1.5 m per frame, ``FLEET``). The truth: zero for the static points, the box's rigid motion for its
points. Scored on sweep 0's points: static EPE (mean, m), dynamic EPE, dynamic AccR (EPE < 0.1 m
or relative < 10 %, the AV2 relaxed accuracy).

    TAICHI_FLOW_THREADS=1 .venv/bin/python benchmarks/lidar_static.py --crop 30 [--seed 0]
        [--fleet cars|mixed] [--static-weight W] [--skew] [--deskew on|off] [--out JSON]

``--skew``: the points carry capture times (``time_offset``) as the AV2 rig's two spinning
LiDARs give them: the static points their real ``offset_ns``, each box point one of the two
LiDARs' times at its azimuth (``SKEW_PHASES``), the box sampled where it is at that time (the
truth: its motion over one frame interval from there). ``--deskew on``: the fit de-skews points
by the guide's motion (``taichi_flow/fitting/deskew.py``, off by default).

The row printed holds, besides the scores, each mover's kind, range, speed, EPE and AccR
(``movers``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
AV2 = os.path.join(os.path.dirname(ROOT), "shared", "data", "av2_pair")
CLEAR = 1.5  # metres around the real movers removed from both sweeps
CAR = np.array([4.5, 1.9, 1.5])  # box size, metres
# --fleet mixed: each mover's (size, speeds in m/frame) drawn from these, with their weights: a
# car, a van, a bus or truck (10 m), a cyclist; vehicles up to 1.5 m/frame (15 m/s at 10 Hz)
FLEET = {
    "car": (np.array([4.5, 1.9, 1.5]), (0.8, 1.5), 0.45),
    "van": (np.array([5.3, 2.1, 2.1]), (0.8, 1.5), 0.25),
    "truck": (np.array([10.0, 2.5, 3.2]), (0.6, 1.3), 0.15),
    "cyclist": (np.array([1.8, 0.6, 1.7]), (0.3, 0.7), 0.15),
}
# --skew: the capture time (s after the sweep's timestamp) of a point at azimuth a (degrees, x
# forward, y left) is (phase - a / 360 x 0.1 s) mod 0.1 s for each of the AV2 rig's two LiDARs
# (measured on the pair's offset_ns: both turn clockwise, half a turn apart)
SKEW_PHASES = (0.0332, 0.0831)
SKEW_PERIOD = 0.1


def _capture_times(p, rng):
    """(N,) seconds: each point's capture time by one of the two LiDARs, drawn at random."""
    az = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
    phase = np.asarray(SKEW_PHASES)[rng.integers(0, len(SKEW_PHASES), len(p))]
    return np.mod(phase - az / 360.0 * SKEW_PERIOD, SKEW_PERIOD)


def _yaw(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _box_points(centre, heading, rng, density=20000.0, size=CAR):
    """Points on the faces of a box (``size``, default car-sized) facing the sensor at the
    origin (LiDAR sees those), ``density`` / range^2 points per m^2 (a rough 64-beam falloff), a
    few cm of range noise."""
    CAR = np.asarray(size, float)
    R = _yaw(heading)
    half = CAR / 2
    pts = []
    for ax in range(3):
        for sgn in (-1.0, 1.0):
            n_local = np.zeros(3)
            n_local[ax] = sgn
            n = R @ n_local
            fc = centre + R @ (n_local * half)
            if n @ (fc - 0.0) >= 0 and ax != 2:  # faces away from the sensor (the top is seen)
                continue
            o = [k for k in range(3) if k != ax]
            area = CAR[o[0]] * CAR[o[1]]
            r = np.linalg.norm(fc)
            m = max(int(density * area / max(r, 3.0) ** 2), 8)
            u = rng.uniform(-0.5, 0.5, (m, 2)) * CAR[o]
            loc = np.zeros((m, 3))
            loc[:, ax] = sgn * half[ax]
            loc[:, o[0]], loc[:, o[1]] = u[:, 0], u[:, 1]
            pts.append(centre + loc @ R.T)
    p = np.concatenate(pts)
    d = p / np.linalg.norm(p, axis=1, keepdims=True)
    return p + d * rng.normal(0, 0.02, (len(p), 1))


def build(seed: int = 0, crop: float = 30.0, n_cars: int = 6, speeds=(0.5, 1.5), fleet: str = "cars", skew=False):
    """(Sequence of two frames, truth flow of frame 0 (N0, 3), dynamic mask (N0,), info).
    ``fleet``: "cars" (car-sized boxes at ``speeds``) or "mixed" (``FLEET``'s kinds and speeds).
    ``skew``: points with capture times (module notes), drawn from a generator of their own, so
    the scene is the same as without."""
    from scipy.spatial import cKDTree

    from capture.readers.argoverse import load_av2_labels
    from capture.sequence import Sequence
    from taichi_flow.app import pipeline
    from taichi_flow.fitting import presets

    seq, _ = pipeline.open_input(AV2, **presets.auto_preprocess(False))
    log = os.path.join(AV2, sorted(os.listdir(AV2))[0])
    lab = load_av2_labels(log)
    keep = seq.point_data["keep_index"][0]
    p0, p1 = (np.asarray(p, np.float64) for p in seq.points)
    dyn0 = lab["dynamic"][keep]
    movers = p0[dyn0]
    rng = np.random.default_rng(seed)
    frames, times = [], []
    for i, p in enumerate((p0, p1)):
        near = (
            cKDTree(movers).query(p, distance_upper_bound=CLEAR)[0] < np.inf if len(movers) else np.zeros(len(p), bool)
        )
        keep = ~near & (np.abs(p[:, 0]) <= crop) & (np.abs(p[:, 1]) <= crop)
        frames.append(p[keep])
        if skew:
            times.append(np.asarray(seq.point_data["time_offset"][i], np.float64)[keep])
    tree0, tree1 = cKDTree(frames[0]), cKDTree(frames[1])
    zg = float(np.percentile(movers[:, 2], 2)) if len(movers) else float(np.percentile(p0[:, 2], 2))
    # places: the real movers' clusters first, then free places (no static point within the box
    # and its path in either sweep)
    cars, tries = [], 0
    while len(cars) < n_cars and tries < 5000:
        tries += 1
        c = rng.uniform(-crop + 4, crop - 4, 2)
        if np.hypot(*c) < 6:
            continue
        heading = rng.uniform(-np.pi, np.pi)
        speed = rng.uniform(*speeds)
        yaw = rng.uniform(-0.04, 0.04)
        kind, size, clear, apart = "car", CAR, 3.2, 8.0
        if fleet == "mixed":
            names = list(FLEET)
            kind = names[rng.choice(len(names), p=[FLEET[n][2] for n in names])]
            size, (lo, hi) = FLEET[kind][0], FLEET[kind][1]
            speed = lo + (speed - speeds[0]) / (speeds[1] - speeds[0]) * (hi - lo)
            clear, apart = float(np.linalg.norm(size[:2])) / 2 + 0.8, 6.0 + float(size[0]) / 2
        centre = np.array([c[0], c[1], zg + 0.45 + size[2] / 2])
        step = _yaw(heading) @ np.array([speed, 0.0, 0.0])
        ok = all(np.linalg.norm(centre[:2] - k["centre"][:2]) > apart for k in cars)
        for f in (0.0, 0.5, 1.0):
            q = centre + f * step
            ok &= not tree0.query_ball_point(q, clear) and not tree1.query_ball_point(q, clear)
        if ok:
            cars.append(
                {
                    "centre": centre,
                    "heading": heading,
                    "step": step,
                    "yaw": yaw,
                    "speed": speed,
                    "kind": kind,
                    "size": size,
                }
            )
    pts0, pts1, gt, dyn = [frames[0]], [frames[1]], [np.zeros_like(frames[0])], [np.zeros(len(frames[0]), bool)]
    mover = [np.full(len(frames[0]), -1)]
    skew_rng = np.random.default_rng([seed, 1])
    for k in cars:
        a = _box_points(k["centre"], k["heading"], rng, size=k["size"])
        R = _yaw(k["yaw"])
        moved_centre = k["centre"] + k["step"]
        b = _box_points(moved_centre, k["heading"] + k["yaw"], rng, size=k["size"])
        c0 = np.broadcast_to(k["centre"], a.shape)
        if skew:  # each point where the box is when it is captured (the yaw over that time left out)
            ta, tb = _capture_times(a, skew_rng), _capture_times(b, skew_rng)
            a = a + np.outer(ta / SKEW_PERIOD, k["step"])
            b = b + np.outer(tb / SKEW_PERIOD, k["step"])
            c0 = k["centre"] + np.outer(ta / SKEW_PERIOD, k["step"])
            times += [ta, tb]
        pts0.append(a)
        pts1.append(b)
        gt.append((a - c0) @ R.T + c0 + k["step"] - a)
        dyn.append(np.ones(len(a), bool))
        mover.append(np.full(len(a), len(mover) - 1))
    pd = {}
    if skew:  # times: static 0, static 1, then each box's (frame 0, frame 1)
        pd["time_offset"] = [np.concatenate(times[0:1] + times[2::2]), np.concatenate(times[1:2] + times[3::2])]
    seq2 = Sequence(
        points=[np.concatenate(pts0).astype(np.float32), np.concatenate(pts1).astype(np.float32)],
        times=np.array([0.0, 0.1]),
        point_data={k: [np.asarray(t, np.float32) for t in v] for k, v in pd.items()},
        meta={"preset": "lidar", "fps": 10.0},
    )
    info = {
        "static_points": int(len(frames[0])),
        "cars": len(cars),
        "car_points": int(sum(len(g) for g in gt[1:])),
        "speeds_m_per_frame": [round(k["speed"], 2) for k in cars],
        "kinds": [k["kind"] for k in cars],
        "ranges_m": [round(float(np.linalg.norm(k["centre"][:2])), 1) for k in cars],
        "fleet": fleet,
        "skew": bool(skew),
        "crop_m": crop,
        "seed": seed,
        "mover_index": np.concatenate(mover),  # (N0,): the mover a point of sweep 0 belongs to, -1 static
    }
    return seq2, np.concatenate(gt), np.concatenate(dyn), info


def score(pred, gt, dyn, info=None) -> dict:
    """The scores of ``pred`` (N0, 3); with ``info`` (build's), each mover's too (``movers``)."""
    e = np.linalg.norm(pred - gt, axis=1)
    rel = e / np.maximum(np.linalg.norm(gt, axis=1), 1e-9)
    acc_r = (e < 0.1) | (rel < 0.1)
    movers = []
    if info is not None and "mover_index" in info:
        idx = info["mover_index"]
        for k in range(info["cars"]):
            m = idx == k
            movers.append(
                {
                    "kind": info["kinds"][k],
                    "range_m": info["ranges_m"][k],
                    "speed": info["speeds_m_per_frame"][k],
                    "points": int(m.sum()),
                    "epe": round(float(e[m].mean()), 4),
                    "acc_r": round(float(acc_r[m].mean()), 3),
                }
            )
    return {
        **({"movers": movers} if movers else {}),
        "static_epe": float(e[~dyn].mean()),
        "static_p95": float(np.percentile(e[~dyn], 95)),
        "dynamic_epe": float(e[dyn].mean()),
        "dynamic_acc_r": float(acc_r[dyn].mean()),
        "static_moving_frac": float((np.linalg.norm(pred[~dyn], axis=1) > 0.05).mean()),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--crop", type=float, default=30.0)
    ap.add_argument("--cars", type=int, default=6)
    ap.add_argument(
        "--fleet", choices=("cars", "mixed"), default="cars", help="car-sized boxes, or cars, vans, trucks and cyclists"
    )
    ap.add_argument("--static-weight", type=float, default=None, help="ObjectiveConfig.static_weight")
    ap.add_argument("--static-margin", type=float, default=None, help="ObjectiveConfig.static_margin (m)")
    ap.add_argument("--still", type=float, default=None, help="the rigid guide's static decision (rigid_guide.STILL)")
    ap.add_argument("--skew", action="store_true", help="points with the AV2 rig's capture times (module notes)")
    ap.add_argument("--deskew", choices=("on", "off"), default="off", help="de-skew by capture times (deskew.ENABLED)")
    ap.add_argument("--max-seconds", type=float, default=None)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    sys.path.insert(0, ROOT)
    from taichi_flow.fitting.loop import FitConfig, fit, resolve
    from taichi_flow.units import time_feature

    if a.still is not None:
        from taichi_flow.fitting.guides import rigid as rigid_guide

        rigid_guide.STILL["lidar"] = a.still
    from taichi_flow.fitting import deskew

    deskew.ENABLED = a.deskew == "on"
    seq, gt, dyn, info = build(a.seed, a.crop, a.cars, fleet=a.fleet, skew=a.skew)
    cfg = FitConfig(progress=False, arch="cpu", max_seconds=a.max_seconds)
    cfg = resolve(cfg, seq)
    if a.static_weight is not None:
        from dataclasses import replace

        cfg = replace(cfg, objective=replace(cfg.objective, static_weight=a.static_weight))
    if a.static_margin is not None:
        from dataclasses import replace

        cfg = replace(cfg, objective=replace(cfg.objective, static_margin=a.static_margin))
    t0, c0 = time.perf_counter(), time.process_time()
    res = fit(seq, cfg)
    secs, cpu = time.perf_counter() - t0, time.process_time() - c0
    u = res.units
    pred = res.field.evaluate(u.to_model(res.sequence.points[0]), time_feature(0, 2), +1.0) / u.scale
    g = res.history.get("guide") or {}
    row = {
        **{k: v for k, v in info.items() if k != "mover_index"},
        **score(pred, gt, dyn, info),
        "steps": res.steps,
        "stop": res.stop_reason,
        "seconds": secs,
        "cpu_seconds": cpu,  # this process's CPU time in the fit (all its threads)
        "radii_m": res.config.radii,
        "guide_coverage": g.get("coverage"),
        "static_weight": res.config.objective.static_weight,
    }
    g0 = res.history.get("guide") or {}
    row["static_held"] = g0.get("static_held")
    row["still"] = __import__("taichi_flow.fitting.guides.rigid", fromlist=["STILL"]).STILL.get("lidar")
    row["guide_moving"] = g0.get("moving")
    row["deskew"] = g0.get("deskew")
    print(json.dumps(row))
    if a.out:
        with open(a.out, "w") as f:
            json.dump(row, f)
        np.savez(a.out.rsplit(".", 1)[0] + ".npz", pred=pred, gt=gt, dyn=dyn, points=res.sequence.points[0])
    return row


if __name__ == "__main__":
    main()
