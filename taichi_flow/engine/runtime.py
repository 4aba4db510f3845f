"""The one place that calls ``ti.init``.

``init(arch="auto"|"cpu"|"cuda", fp=32|64)`` initialises Taichi once per process. Calling it
again with the same settings is a no-op; with different settings it resets Taichi (``ti.reset``)
and every Taichi object made before becomes invalid (tests use this to switch between float32
and float64). ``ti.gpu`` is never used: it crashes on machines without a GPU.

CPU worker pinning: Taichi's CPU thread pool wakes its workers for every parallel loop. When
parallel loops follow each other closely (as an optimiser step's do), the second worker is
often woken onto the core that is already busy and waits there for the scheduler to move it
(benchmarks/thread_pool.py; the figures: BENCHMARKS.md, "Step cost: the parts"). So on the CPU the
pool's workers, found by the CPU time they take in a short calibration loop, are pinned one
per core (``pin_threads``; env TAICHI_FLOW_PIN=0 turns it off). ``info()["pinned"]`` says
whether it happened.

Compilation: on the CPU, Taichi's advanced IR optimisation passes are off by default
(``optimize``; env TAICHI_FLOW_OPTIMIZE=1 turns them on): they make a first step's compilation
several times longer and the steps that follow no faster (BENCHMARKS.md, "Step cost: the
parts"). On CUDA, where this was not measured, Taichi's default stays.

Arch: ``cuda`` needs a usable GPU: without one ``init`` raises ``DeviceUnavailable`` (a
ValueError: the CLI's one-line error and exit 2) instead of Taichi's silent fallback to the
CPU; ``auto`` falls back to the CPU and logs one line saying so.

Kernel paths: some kernels have a GPU strategy and a CPU one (the grid field's atomic
scatter or per-thread buffers, the Chamfer's atomic or folded gradient and its parallel or
serial grid build, the MLP's kernel layout, Adam's norm, serial point-wise loops).
``paths="gpu"`` (env TAICHI_FLOW_PATHS=gpu) makes every "auto" choice take the GPU's on the
CPU too, so the kernels CUDA runs are compiled and tested by the CPU backend;
``gpu_paths()`` is what they read. Default ``auto``: the GPU's on CUDA, the CPU's on the CPU.
"""

from __future__ import annotations

import logging
import os

import taichi as ti

from taichi_flow.engine import frontend
from taichi_flow.engine.device import DeviceUnavailable, cuda_problem  # noqa: F401 - DeviceUnavailable is part of this API

log = logging.getLogger("taichi_flow")

_state: dict | None = None

PATHS = ("auto", "cpu", "gpu")


def init(
    arch: str = "auto",
    fp: int = 32,
    *,
    threads: int | None = None,
    debug: bool = False,
    pin_threads: bool | None = None,
    optimize: bool | None = None,
    paths: str | None = None,
) -> dict:
    """Initialise Taichi. Returns ``info()``: ``{"arch": "cpu"|"cuda", "fp": 32|64, ...}``.
    ``optimize``: Taichi's advanced IR optimisation (default: env TAICHI_FLOW_OPTIMIZE, else off
    on the CPU and on on CUDA; see the module docstring). ``paths``: "auto", "cpu" or "gpu",
    the kernels' strategies (module docstring; default env TAICHI_FLOW_PATHS, else "auto").
    Raises ``DeviceUnavailable`` for ``arch="cuda"`` without a usable GPU."""
    global _state
    if arch not in ("auto", "cpu", "cuda"):
        raise ValueError(f"arch must be 'auto', 'cpu' or 'cuda', not {arch!r}")
    if fp not in (32, 64):
        raise ValueError(f"fp must be 32 or 64, not {fp!r}")
    if paths is None:
        paths = os.environ.get("TAICHI_FLOW_PATHS", "") or "auto"
    if paths not in PATHS:
        raise ValueError(f"paths (TAICHI_FLOW_PATHS) must be 'auto', 'cpu' or 'gpu', not {paths!r}")
    gpu_problem = None if arch == "cpu" else cuda_problem()
    if arch == "cuda" and gpu_problem:
        raise DeviceUnavailable(f"--arch cuda: no usable CUDA GPU ({gpu_problem}); use --arch cpu or --arch auto")
    if pin_threads is None:
        pin_threads = os.environ.get("TAICHI_FLOW_PIN", "1") != "0"
    if optimize is None and os.environ.get("TAICHI_FLOW_OPTIMIZE", "") in ("0", "1"):
        optimize = os.environ["TAICHI_FLOW_OPTIMIZE"] == "1"
    want = (arch, fp, threads, debug, bool(pin_threads), optimize, paths)
    if _state is not None and _state["request"][1:] == want[1:] and arch in ("auto", _state["arch"]):
        return info()  # the same settings on the same arch ("auto" takes whatever runs)
    if _state is not None:
        ti.reset()
    default_fp = ti.f32 if fp == 32 else ti.f64
    kw = dict(default_fp=default_fp, default_ip=ti.i32, debug=debug, offline_cache=True, log_level=ti.WARN)
    if threads is None:
        threads = int(os.environ.get("TAICHI_FLOW_THREADS", "0")) or None
    if threads:
        kw["cpu_max_num_threads"] = threads
    frontend.install()  # source-position messages formatted once (frontend.py)
    before = _thread_ids()
    if arch == "cpu" or gpu_problem:
        ti.init(arch=ti.cpu, advanced_optimization=bool(optimize), **kw)
    else:  # Taichi itself falls back to the CPU when it cannot use the device
        ti.init(arch=ti.cuda, advanced_optimization=True if optimize is None else bool(optimize), **kw)
    used = "cuda" if ti.lang.impl.current_cfg().arch == ti.cuda else "cpu"
    if arch == "cuda" and used != "cuda":
        ti.reset()
        _state = None
        raise DeviceUnavailable("--arch cuda: Taichi could not start on the CUDA GPU; use --arch cpu or --arch auto")
    if arch == "auto" and used == "cpu":
        log.info(
            "--arch auto: no usable CUDA GPU (%s): running on the CPU", gpu_problem or "Taichi could not start on it"
        )
    n_workers = int(ti.lang.impl.current_cfg().cpu_max_num_threads)
    pinned = False
    if used == "cpu" and pin_threads:
        pinned = _pin_workers(_thread_ids() - before, n_workers)
    _state = {
        "request": want,
        "arch": used,
        "fp": fp,
        "cpu_threads": n_workers,
        "pinned": pinned,
        "optimized": bool(ti.lang.impl.current_cfg().advanced_optimization),
        "paths": "gpu" if paths == "gpu" or (paths == "auto" and used == "cuda") else "cpu",
    }
    return info()


def gpu_paths() -> bool:
    """Whether the kernels' "auto" strategies take the GPU's (module docstring, ``paths``)."""
    if _state is None:
        raise RuntimeError("taichi_flow.runtime.init() has not been called")
    return _state["paths"] == "gpu"


def _thread_ids() -> set:
    try:
        return {int(t) for t in os.listdir("/proc/self/task")}
    except OSError:
        return set()


def _cpu_ticks(tids) -> dict:
    out = {}
    for t in tids:
        try:
            with open(f"/proc/self/task/{t}/stat") as fh:
                fields = fh.read().rsplit(")", 1)[1].split()
            out[t] = int(fields[11]) + int(fields[12])  # utime + stime, in clock ticks
        except (OSError, IndexError, ValueError):
            pass
    return out


def _pin_workers(new_threads: set, n_workers: int) -> bool:
    """Pin the thread pool's workers (among the threads ti.init started: the ones that take CPU
    time in a parallel calibration loop) one per allowed core. False when not possible."""
    import time
    from taichi_flow.engine._calibrate import busy_loop

    if not hasattr(os, "sched_setaffinity") or not new_threads:
        return False
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except OSError:
        return False
    if len(cpus) < 2 or n_workers < 2:
        return False
    a = ti.ndarray(ti.f32, (4096 * n_workers,))
    t0 = _cpu_ticks(new_threads)
    start = time.perf_counter()
    while time.perf_counter() - start < 0.25:  # ~25 clock ticks of work per worker
        busy_loop(a, 400)
        ti.sync()
        time.sleep(0.002)  # a pause, so that every worker wakes up for the next loop
    t1 = _cpu_ticks(new_threads)
    busy = sorted((t for t in t1 if t1[t] - t0.get(t, t1[t]) > 0), key=lambda t: -(t1[t] - t0[t]))
    workers = sorted(busy[:n_workers])
    if len(workers) < min(n_workers, len(cpus)):
        log.info("CPU worker pinning skipped: %d of %d workers found", len(workers), n_workers)
        return False
    try:
        for k, t in enumerate(workers):
            os.sched_setaffinity(t, {cpus[k % len(cpus)]})
    except OSError as e:
        log.info("CPU worker pinning skipped: %s", e)
        return False
    return True


def is_initialized() -> bool:
    return _state is not None


def ensure(arch: str = "auto", fp: int = 32) -> dict:
    """Initialise if nobody has yet; otherwise keep what is there."""
    return info() if _state is not None else init(arch, fp)


def info() -> dict:
    if _state is None:
        raise RuntimeError("taichi_flow.runtime.init() has not been called")
    return {
        "arch": _state["arch"],
        "fp": _state["fp"],
        "cpu_threads": _state["cpu_threads"],
        "pinned": _state["pinned"],
        "optimized": _state["optimized"],
        "paths": _state["paths"],
        "taichi": ".".join(map(str, ti.__version__)),
    }


def real():
    """The Taichi float type of this runtime (ti.f32 or ti.f64)."""
    if _state is None:
        raise RuntimeError("taichi_flow.runtime.init() has not been called")
    return ti.f32 if _state["fp"] == 32 else ti.f64


def np_real():
    import numpy as np

    return np.float32 if info()["fp"] == 32 else np.float64
