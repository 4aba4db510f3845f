#!/usr/bin/env python
"""The device check: one run that, on a machine with an NVIDIA GPU and no network,
checks and measures everything CUDA-specific, and writes every figure to OUT/device_check.json
with the logs beside it (at most 8 files: the device tool brings back no more).

  benchmarks/device_check.sh                      # on the GPU machine: install, then this script
  python benchmarks/device_check.py --arch cpu --quick --out /tmp/dc   # the same on the CPU

Phases (each with its own time cap inside a whole budget, default 540 s; a phase that runs out
of time or fails is recorded as such and the next one still runs):

1. ``env``: GPU name, driver and memory (nvidia-smi), Taichi's version and CUDA version, the
   runtime's arch, paths and threads.
2. ``tests``: pytest on the test files of the engine with ``--arch ARCH`` (tests/conftest.py;
   tests marked cpu_only skip and say why; tests on Open3D-rendered recordings skip where Open3D
   is not installed). On CUDA a second, short run of tests/test_launch.py and
   tests/test_gpu_paths.py with TAICHI_FLOW_FAST_LAUNCH_CUDA=1 checks ``launch.fast`` on the
   device (it steps aside on CUDA until that run passes: engine/launch.py).
3. ``bench``: ms per optimiser step of the faithful objective (5-frame window) for the MLP
   (depth 8, width 128) and the grid field at 6,000 and 50,000 points per frame, and the PyTorch
   reference's MLP step on the same recording and points per frame, on the same device.
4. ``fit``: a 150-frame recording at about 50,000 points per frame fitted with the grid field to
   the fit loop's stopping rule (patience; wall-clock cap), whole wall-clock time reported; the
   MLP over a fixed step budget, with its convergence extrapolated from its cost curve (a fit of
   c(s) = a + b s^-p; stated as an extrapolation in the JSON).
5. ``end_to_end``: the plain ``taichi-flow fit REC --out RUN --arch ARCH`` as a user runs it
   (``benchmarks/end_to_end.py``'s ``fit_one``: a subprocess, the whole command timed, each phase
   from its history.json) on a 30-frame 640x480 recording of the scene below, depth only. The
   rigid guide (and so the warm start) needs Open3D, which the device lacks and whose wheel is too
   big to carry: without Open3D the fit runs with ``--guide off`` and the JSON says so
   (``guide_off_reason``); the other phases (read, preprocess, motion estimate, compile, steps to
   the plateau stop, flow, tracks, metrics) are the plain fit's.

Data: no Open3D and no network on the device, so the recordings are made here, in NumPy: a
tilted table plane and spheres moving at constant velocity, seen by a 640x480 pinhole camera;
depth PNGs (mm), ``camera_intrinsic.json`` and exact ``gt/flow_*.npy`` / ``gt/label_*.npy``
(the reference's loader reads them), and the 150-frame fit's points sampled straight from the
same scene.

The reference: ``--reference PATH`` or env TAICHI_FLOW_REFERENCE, else the first of
``<repo>/.whl/eulerflow_torch.py`` (carried with the wheels) and ``<repo>/../shared/reference/
eulerflow_torch.py``; ``--reference-python`` (default this Python) must have torch. Without
either the reference figures are recorded as skipped.

Wheels for the device (Python 3.12, no network there; the device image already has numpy,
scipy, opencv-python-headless, tqdm, colorama, rich, pytest, pytest-xdist and PyTorch), made
here in the repository root and ignored by git::

  echo /.whl/ >> .git/info/exclude
  python3 -m pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \\
      --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \\
      --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 -d .whl taichi==1.7.4 dill
  python3 -m pip wheel --no-deps -w .whl .        # taichi-flow itself
  cp ../shared/reference/eulerflow_torch.py .whl/

(taichi 1.7.4's cp312 wheel is 56 MB: with the repository it stays under the device's 64 MiB
tree limit; the PyTorch reference uses the device's own CUDA torch, which cannot travel.) Then
``run(command="bash benchmarks/device_check.sh", carry=[".whl"], timeout_s=600)``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
import traceback

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
sys.path.insert(0, REPO)

# the test files of the engine (the kernels whose CUDA paths the check is about)
TEST_FILES = [
    "tests/test_gpu_paths.py",
    "tests/test_launch.py",
    "tests/test_optim.py",
    "tests/test_grid.py",
    "tests/test_field_grid.py",
    "tests/test_field_mlp.py",
    "tests/test_objective.py",
    "tests/test_runtime.py",
    "tests/test_reproducible.py",
    "tests/test_fit.py",
]
QUICK_TEST_FILES = ["tests/test_launch.py", "tests/test_optim.py"]
PHASE_NAMES = ("tests", "bench", "fit", "end_to_end")
FAST_LAUNCH_FILES = ["tests/test_launch.py", "tests/test_gpu_paths.py"]

FULL = dict(
    points=(6000, 50000),
    bench_frames=10,
    bench_steps=10,
    ref_steps=5,
    fit_frames=150,
    fit_points=50000,
    grid_seconds=180.0,
    mlp_steps=200,
    width=640,
    height=480,
    e2e_frames=30,
)
QUICK = dict(
    points=(600, 2000),
    bench_frames=6,
    bench_steps=3,
    ref_steps=2,
    fit_frames=12,
    fit_points=2000,
    grid_seconds=30.0,
    mlp_steps=8,
    width=160,
    height=120,
    e2e_frames=5,
)


# ---- the scene: a table plane and moving spheres, exact depth and flow ------------------------

SPHERES = [  # centre at frame 0 (m), velocity (m/frame), radius (m)
    (np.array([-0.15, 0.02, 1.00]), np.array([0.004, 0.000, 0.000]), 0.07),
    (np.array([0.12, -0.04, 1.05]), np.array([-0.002, 0.003, 0.000]), 0.06),
    (np.array([0.00, 0.10, 0.95]), np.array([0.000, -0.002, 0.002]), 0.05),
]


def intrinsics(width, height):
    f = 0.9 * width
    return np.array([[f, 0, width / 2 - 0.5], [0, f, height / 2 - 0.5], [0, 0, 1.0]])


def render(frame, width, height):
    """(depth (H, W) m, flow (H, W, 3) m/frame, label (H, W) i32) of the scene at ``frame``:
    per pixel the nearest hit of the plane z = 1.25 + 0.35 y and the spheres."""
    K = intrinsics(width, height)
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)  # z = 1
    depth = 1.25 / (1.0 - 0.35 * d[..., 1])  # the plane
    flow = np.zeros((height, width, 3), np.float32)
    label = np.zeros((height, width), np.int32)
    a = (d * d).sum(-1)
    for k, (c0, vel, r) in enumerate(SPHERES):
        c = c0 + frame * vel
        b = -2.0 * (d @ c)
        disc = b * b - 4 * a * (c @ c - r * r)
        hit = disc > 0
        s = np.where(hit, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
        near = hit & (s < depth)
        depth = np.where(near, s, depth)
        flow[near] = vel
        label[near] = k + 1
    return depth, flow, label


def write_recording(path, frames, width, height):
    """An RGB-D recording folder the reference's loader reads (depth/, camera_intrinsic.json, gt/)."""
    import cv2

    os.makedirs(os.path.join(path, "depth"), exist_ok=True)
    os.makedirs(os.path.join(path, "gt"), exist_ok=True)
    K = intrinsics(width, height)
    with open(os.path.join(path, "camera_intrinsic.json"), "w") as fh:
        json.dump({"width": width, "height": height, "intrinsic_matrix": K.T.reshape(-1).tolist()}, fh)
    for i in range(frames):
        depth, flow, label = render(i, width, height)
        cv2.imwrite(os.path.join(path, "depth", f"{i:06d}.png"), np.round(depth * 1000).astype(np.uint16))
        np.save(os.path.join(path, "gt", f"flow_{i:06d}.npy"), flow)
        np.save(os.path.join(path, "gt", f"label_{i:06d}.npy"), label)
    return path


def scene_points(frames, n, width, height, seed=0, max_depth=1.6):
    """Per frame n points (m) sampled from the rendered depth, and their exact flow (m/frame)."""
    K = intrinsics(width, height)
    rng = np.random.default_rng(seed)
    P, F = [], []
    for i in range(frames):
        depth, flow, _ = render(i, width, height)
        v, u = np.nonzero(depth < max_depth)
        sel = rng.choice(len(u), size=min(n, len(u)), replace=False)
        u, v = u[sel], v[sel]
        z = depth[v, u]
        P.append(np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1).astype(np.float32))
        F.append(flow[v, u])
    return P, F


# ---- phases -----------------------------------------------------------------------------------


def phase_env(arch):
    out = {"python": platform.python_version(), "machine": platform.machine()}
    smi = shutil.which("nvidia-smi")
    if smi:
        r = subprocess.run(
            [smi, "--query-gpu=name,driver_version,memory.total", "--format=csv,noheader"],
            capture_output=True,
            text=True,
            timeout=30,
        )
        out["nvidia_smi"] = r.stdout.strip() or r.stderr.strip()
    else:
        out["nvidia_smi"] = None
    import taichi as ti
    from taichi_flow.engine import device, runtime

    out["taichi"] = ti._lib.core.get_version_string()
    out["taichi_cuda_version"] = ti._lib.core.cuda_version()
    out["cuda_problem"] = device.cuda_problem()
    out["runtime"] = runtime.init(arch, 32)
    return out


def phase_tests(arch, files, timeout, log, extra_env=None, parallel=True):
    env = dict(os.environ, TAICHI_FLOW_TEST_ARCH=arch, **(extra_env or {}))
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", f"--arch={arch}", "-rs"]
    try:
        import xdist  # noqa: F401 - pytest-xdist: on the device's 16 cores, 4 workers share the GPU

        if parallel and arch == "cuda" and len(files) > 1:
            cmd += ["-n", "4", "--dist", "loadgroup"]
    except ImportError:
        pass
    cmd += files
    t0 = time.perf_counter()
    with open(log, "a") as fh:
        fh.write(f"$ {' '.join(cmd)}  ({', '.join(f'{k}={v}' for k, v in (extra_env or {}).items())})\n")
        fh.flush()
        try:
            r = subprocess.run(cmd, cwd=REPO, env=env, stdout=fh, stderr=subprocess.STDOUT, timeout=timeout)
            rc = r.returncode
        except subprocess.TimeoutExpired:
            rc = "timeout"
    tail = open(log).read().strip().splitlines()[-1:] or [""]
    return {
        "files": files,
        "returncode": rc,
        "passed": rc == 0,
        "seconds": time.perf_counter() - t0,
        "summary": tail[0],
        "env": extra_env or {},
    }


def _step_times(kind, P, steps, warmup=2):
    """ms per Fitter.step (the fit loop's step) for a field kind on clouds P (m)."""
    import taichi as ti
    from taichi_flow.engine import kernels
    from taichi_flow.engine.fields import make_field
    from taichi_flow.engine.fitter import Fitter

    X = [p.astype(np.float64) * 35.0 for p in P]  # model units (the tabletop scale)
    if kind == "mlp":
        field = make_field({"kind": "mlp", "depth": 8, "width": 128}, seed=0)
    else:
        from taichi_flow.engine.fields.grid import GridField

        field = GridField.from_config({"kind": "grid"}, frames=X)
    fitter = Fitter(field, [kernels.from_numpy(x) for x in X])
    nw = fitter.num_windows
    for s in range(warmup):
        fitter.step(s % nw)
    ti.sync()
    t0 = time.perf_counter()
    for s in range(steps):
        fitter.step(s % nw)
    ti.sync()
    return (time.perf_counter() - t0) / steps * 1e3


def find_reference(given):
    for p in (
        given,
        os.environ.get("TAICHI_FLOW_REFERENCE"),
        os.path.join(REPO, ".whl", "eulerflow_torch.py"),
        os.path.join(REPO, "..", "shared", "reference", "eulerflow_torch.py"),
    ):
        if p and os.path.isfile(p):
            return os.path.abspath(p)
    return None


def reference_step(python, reference, rec, points, steps, device, log, timeout):
    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "ref.json")
        cmd = [
            python,
            reference,
            rec,
            "--points",
            str(points),
            "--steps",
            str(steps),
            "--eval-every",
            str(steps),
            "--device",
            device,
            "--out",
            out,
        ]
        with open(log, "a") as fh:
            fh.write(f"$ {' '.join(cmd)}\n")
            fh.flush()
            subprocess.run(cmd, check=True, stdout=fh, stderr=subprocess.STDOUT, timeout=timeout)
        last = json.load(open(out))[-1]
    return last["seconds"] / last["step"] * 1e3


def phase_bench(arch, sz, ref, ref_python, deadline, log, tmp):
    from taichi_flow.engine import runtime

    runtime.init(arch, 32)
    rec = write_recording(os.path.join(tmp, "bench-rec"), sz["bench_frames"], sz["width"], sz["height"])
    import cv2  # noqa: F401 - the reference loader's

    out = {"recording": f"{sz['bench_frames']} frames {sz['width']}x{sz['height']} (NumPy scene)", "rows": []}
    for n in sz["points"]:
        row = {"points_per_frame": n}
        # the reference's sampling of the same recording (benchmarks/bench_step.py)
        sys.path.insert(0, HERE)
        from bench_step import reference_points

        P, _ = reference_points(rec, n)
        row["points_per_frame_actual"] = int(np.mean([len(p) for p in P]))
        for kind in ("mlp", "grid"):
            if time.time() > deadline:
                row[f"{kind}_ms_per_step"] = "skipped: out of time"
                continue
            try:
                row[f"{kind}_ms_per_step"] = _step_times(kind, P, sz["bench_steps"])
            except Exception as e:  # noqa: BLE001 - recorded, the next measurement still runs
                row[f"{kind}_ms_per_step"] = f"failed: {e!r}"
                traceback.print_exc(file=open(log, "a"))
        if ref and ref_python and time.time() < deadline:
            try:
                ms = reference_step(
                    ref_python,
                    ref,
                    rec,
                    n,
                    sz["ref_steps"],
                    "cuda" if arch == "cuda" else "cpu",
                    log,
                    max(30, deadline - time.time()),
                )
                row["reference_mlp_ms_per_step"] = ms
                if isinstance(row.get("mlp_ms_per_step"), float):
                    row["mlp_speedup_vs_reference"] = ms / row["mlp_ms_per_step"]
                if isinstance(row.get("grid_ms_per_step"), float):
                    row["grid_speedup_vs_reference_mlp"] = ms / row["grid_ms_per_step"]
            except Exception as e:  # noqa: BLE001
                row["reference_mlp_ms_per_step"] = f"failed: {e!r}"
        else:
            row["reference_mlp_ms_per_step"] = "skipped: " + (
                "no reference script" if not ref else "no torch python" if not ref_python else "out of time"
            )
        out["rows"].append(row)
    return out


def _extrapolate(costs, seconds_per_step):
    """Fit c(s) = a + b s^-p to the cost curve (steps from 1) and give the step where the
    remaining decrease to a falls under 1 % of the decrease so far: an extrapolation."""
    c = np.asarray(costs, float)
    s = np.arange(1, len(c) + 1, dtype=float)
    if len(c) < 8 or not np.all(np.isfinite(c)):
        return {"note": "too few steps to extrapolate"}
    best = None
    for a in np.linspace(0.0, c.min() * 0.999, 40):
        y = np.log(np.maximum(c - a, 1e-30))
        A = np.c_[np.ones_like(s), np.log(s)]
        coef, res, *_ = np.linalg.lstsq(A, y, rcond=None)
        err = float(((A @ coef - y) ** 2).sum())
        if best is None or err < best[0]:
            best = (err, a, math.exp(coef[0]), -coef[1])
    _, a, b, p = best
    if p <= 0:
        return {"note": "the curve does not decrease: no extrapolation"}
    drop = c[0] - a
    s_conv = (b / (0.01 * drop)) ** (1.0 / p)  # b s^-p = 1 % of the whole decrease
    if not math.isfinite(s_conv) or s_conv > 1000 * len(c):
        return {"note": f"the curve of {len(c)} steps is too flat to extrapolate (fit gave p = {p:.3g})"}
    return {
        "model": "c(s) = a + b s^-p fitted to the cost curve (an extrapolation, not a measurement)",
        "a": a,
        "b": b,
        "p": p,
        "steps_to_1pct": s_conv,
        "seconds_to_1pct": s_conv * seconds_per_step,
    }


def phase_fit(arch, sz, deadline, log):
    from capture.sequence import Sequence
    from taichi_flow.engine import runtime
    from taichi_flow.fitting.loop import FitConfig, fit

    runtime.init(arch, 32)
    t0 = time.perf_counter()
    P, F = scene_points(sz["fit_frames"], sz["fit_points"], sz["width"], sz["height"])
    seq = Sequence(points=P, times=np.arange(len(P)) / 10.0)
    out = {
        "frames": len(P),
        "points_per_frame": int(np.mean([len(p) for p in P])),
        "data_seconds": time.perf_counter() - t0,
    }
    cap = min(sz["grid_seconds"], max(10.0, deadline - time.time() - 90))
    t0 = time.perf_counter()
    res = fit(seq, FitConfig(preset="tabletop", field="grid", max_points=0, max_seconds=cap, progress=False, arch=arch))
    wall = time.perf_counter() - t0
    res_grid = res
    out["grid"] = {
        "wall_seconds": wall,
        "fit_seconds": res.seconds,
        "steps": res.steps,
        "stop_reason": res.stop_reason,
        "best_cost": res.best_cost,
        "seconds_per_step": res.history["seconds_per_step"],
        "max_seconds_cap": cap,
        "epe_m": _epe(res, P, F),
    }
    budget = min(sz["mlp_steps"], 10_000)
    t0 = time.perf_counter()
    res = fit(
        seq,
        FitConfig(
            preset="tabletop",
            field="mlp",
            max_points=0,
            max_steps=budget,
            progress=False,
            arch=arch,
            max_seconds=max(10.0, deadline - time.time() - 20),
        ),
    )
    with open(log, "a") as fh:
        fh.write(json.dumps({"grid_history": _jsonable(res_grid.history)}) + "\n")
        fh.write(json.dumps({"mlp_history": _jsonable(res.history)}) + "\n")
    out["mlp"] = {
        "wall_seconds": time.perf_counter() - t0,
        "steps": res.steps,
        "stop_reason": res.stop_reason,
        "seconds_per_step": res.history["seconds_per_step"],
        "best_cost": res.best_cost,
        "convergence": _extrapolate(res.history["step_cost"], res.history["seconds_per_step"]),
        "epe_m": _epe(res, P, F),
    }
    return out


def phase_end_to_end(arch, sz, deadline, log, tmp):
    """The plain fit's whole command and phases (module docstring, phase 5)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("end_to_end", os.path.join(HERE, "end_to_end.py"))
    e2e = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(e2e)
    rec = write_recording(os.path.join(tmp, "e2e-rec"), sz["e2e_frames"], sz["width"], sz["height"])
    extra, why = [], None
    if importlib.util.find_spec("open3d") is None:
        extra, why = ["--guide", "off"], "Open3D is not installed: the rigid guide and the warm start need it"
    cap = max(10.0, deadline - time.time() - 30)
    extra += ["--max-seconds", f"{cap:.0f}", "--no-rrd"]
    work = os.path.join(tmp, "e2e")
    os.makedirs(work, exist_ok=True)
    row = e2e.fit_one(f"tabletop-{sz['e2e_frames']}", rec, extra, work, arch)
    with open(log, "a") as fh:
        for f in sorted(os.listdir(work)):
            if f.endswith(".log"):
                with open(os.path.join(work, f)) as src:
                    fh.write(f"---- {f}\n" + src.read()[-20000:] + "\n")
    if "error" in row:
        raise RuntimeError(f"the plain fit failed: {row['error']}")
    return {
        "recording": f"{sz['e2e_frames']} frames, {sz['width']}x{sz['height']}, depth only",
        "fit_args": extra,
        "guide_off_reason": why,
        "max_seconds_cap": cap,
        "table": e2e.table([row]),
        **row,
    }


def _jsonable(h):
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in h.items()}


def _epe(res, P, F):
    """Mean end-point error (m) of the forward flow at every frame's points but the last,
    against the scene's exact flow, over moving points; and of zero flow, for scale."""
    from taichi_flow.units import time_feature

    T = len(P)
    err, zero = [], []
    for t in range(0, T - 1, max(1, (T - 1) // 10)):
        moving = np.linalg.norm(F[t], axis=1) > 1e-4
        if not moving.any():
            continue
        x = res.units.to_model(P[t][moving].astype(np.float64))
        f = res.field.evaluate(x, time_feature(t, T), 1.0) / res.units.scale
        err.append(np.linalg.norm(f - F[t][moving], axis=1).mean())
        zero.append(np.linalg.norm(F[t][moving], axis=1).mean())
    return {
        "dynamic_epe": float(np.mean(err)) if err else None,
        "zero_flow_epe": float(np.mean(zero)) if zero else None,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--arch", choices=("cuda", "cpu"), default="cuda")
    ap.add_argument("--quick", action="store_true", help="small sizes (a few minutes on a 2-core CPU)")
    ap.add_argument("--out", default=os.environ.get("OUT") or "device_check_out")
    ap.add_argument("--budget", type=float, default=540.0, help="seconds for the whole check (default 540)")
    ap.add_argument("--reference", default=None, help="eulerflow_torch.py (default: see the module docstring)")
    ap.add_argument("--reference-python", default=None, help="a python with torch (default: this one, if it has torch)")
    ap.add_argument("--tests", default=None, help="comma-separated test files (default: the engine's)")
    ap.add_argument("--skip", default="", help="comma-separated phases to skip: " + ",".join(PHASE_NAMES))
    a = ap.parse_args(argv)
    start = time.time()
    deadline = start + a.budget
    os.makedirs(a.out, exist_ok=True)
    sz = QUICK if a.quick else FULL
    skip = set(filter(None, a.skip.split(",")))
    unknown = skip - set(PHASE_NAMES)
    if unknown:
        ap.error(f"--skip: unknown phase(s) {', '.join(sorted(unknown))} (phases: {', '.join(PHASE_NAMES)})")
    logs = {k: os.path.join(a.out, f"{k}.log") for k in PHASE_NAMES}
    for p in logs.values():
        open(p, "w").close()
    ref = find_reference(a.reference)
    ref_python = a.reference_python
    if ref_python is None:
        try:
            import torch  # noqa: F401

            ref_python = sys.executable
        except ImportError:
            ref_python = None
    report = {
        "command": " ".join([os.path.basename(sys.argv[0])] + (argv if argv is not None else sys.argv[1:])),
        "date_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
        "arch": a.arch,
        "quick": a.quick,
        "sizes": sz,
        "reference": ref,
        "reference_python": ref_python,
        "phases": {},
    }

    def save():
        report["seconds"] = time.time() - start
        tmp = os.path.join(a.out, ".device_check.json.tmp")
        with open(tmp, "w") as fh:
            json.dump(report, fh, indent=1, default=str)
        os.replace(tmp, os.path.join(a.out, "device_check.json"))

    def run(name, fn):
        t0 = time.time()
        try:
            report["phases"][name] = {"ok": True, **fn()}
        except Exception as e:  # noqa: BLE001 - a failed phase is a figure too; the next one runs
            report["phases"][name] = {"ok": False, "error": repr(e), "traceback": traceback.format_exc()[-2000:]}
        report["phases"][name]["phase_seconds"] = time.time() - t0
        save()
        print(
            f"device_check: {name}: {'ok' if report['phases'][name]['ok'] else 'FAILED'} ({time.time() - t0:.0f} s)",
            flush=True,
        )

    run("env", lambda: phase_env(a.arch))
    if report["phases"]["env"].get("runtime", {}).get("arch") != a.arch:
        report["phases"]["env"]["ok"] = False
    files = a.tests.split(",") if a.tests else (QUICK_TEST_FILES if a.quick else TEST_FILES)
    if "tests" not in skip:

        def tests():
            share = 0.45 if a.arch == "cuda" else 0.5
            r = {"main": phase_tests(a.arch, files, max(30, share * (deadline - time.time())), logs["tests"])}
            if a.arch == "cuda":
                r["fast_launch_cuda"] = phase_tests(
                    a.arch,
                    FAST_LAUNCH_FILES,
                    max(30, 0.15 * (deadline - time.time())),
                    logs["tests"],
                    {"TAICHI_FLOW_FAST_LAUNCH_CUDA": "1"},
                    parallel=False,
                )
            r["ok_all"] = all(v["passed"] for v in r.values() if isinstance(v, dict))
            return r

        run("tests", tests)
    with tempfile.TemporaryDirectory(prefix="device-check-") as tmp:
        if "bench" not in skip:
            run(
                "bench",
                lambda: phase_bench(
                    a.arch, sz, ref, ref_python, deadline - 0.35 * (deadline - time.time()), logs["bench"], tmp
                ),
            )
        if "fit" not in skip:
            end = deadline if "end_to_end" in skip else deadline - 0.4 * (deadline - time.time())
            run("fit", lambda: phase_fit(a.arch, sz, end, logs["fit"]))
        if "end_to_end" not in skip:
            run("end_to_end", lambda: phase_end_to_end(a.arch, sz, deadline, logs["end_to_end"], tmp))
    ok = (
        all(p.get("ok") for p in report["phases"].values())
        and report["phases"].get("tests", {}).get("ok_all", True) is not False
    )
    report["ok"] = ok
    save()
    print(json.dumps(report, indent=1, default=str)[:6000])
    print(
        f"device_check: {'PASSED' if ok else 'FAILED'} in {time.time() - start:.0f} s; "
        f"{os.path.join(a.out, 'device_check.json')}"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
