"""The one place that calls ``ti.init``.

``init(arch="auto"|"cpu"|"cuda", fp=32|64)`` initialises Taichi once per process. Calling it
again with the same settings is a no-op; with different settings it resets Taichi (``ti.reset``)
and every Taichi object made before becomes invalid (tests use this to switch between float32
and float64). ``ti.gpu`` is never used: it crashes on machines without a GPU.
"""
from __future__ import annotations

import logging
import os

import taichi as ti

log = logging.getLogger("taichi_flow")

_state: dict | None = None


def init(arch: str = "auto", fp: int = 32, *, threads: int | None = None, debug: bool = False) -> dict:
    """Initialise Taichi. Returns ``info()``: ``{"arch": "cpu"|"cuda", "fp": 32|64, ...}``."""
    global _state
    if arch not in ("auto", "cpu", "cuda"):
        raise ValueError(f"arch must be 'auto', 'cpu' or 'cuda', not {arch!r}")
    if fp not in (32, 64):
        raise ValueError(f"fp must be 32 or 64, not {fp!r}")
    want = (arch, fp, threads, debug)
    if _state is not None and _state["request"] == want:
        return info()
    if _state is not None:
        ti.reset()
    default_fp = ti.f32 if fp == 32 else ti.f64
    kw = dict(default_fp=default_fp, default_ip=ti.i32, debug=debug, offline_cache=True,
              log_level=ti.WARN)
    if threads is None:
        threads = int(os.environ.get("TAICHI_FLOW_THREADS", "0")) or None
    if threads:
        kw["cpu_max_num_threads"] = threads
    if arch == "cpu" or (arch == "auto" and not _cuda_driver_present()):
        ti.init(arch=ti.cpu, **kw)
    else:
        ti.init(arch=ti.cuda, **kw)  # falls back to the CPU when there is no CUDA device
    used = "cuda" if ti.lang.impl.current_cfg().arch == ti.cuda else "cpu"
    if arch == "cuda" and used != "cuda":
        log.warning("CUDA was asked for but is not available: running on the CPU")
    elif arch == "auto" and used == "cpu":
        log.info("no CUDA device: running on the CPU")
    _state = {"request": want, "arch": used, "fp": fp,
              "cpu_threads": int(ti.lang.impl.current_cfg().cpu_max_num_threads)}
    return info()


def _cuda_driver_present() -> bool:
    """Whether a CUDA driver library can be loaded (so ``auto`` skips Taichi's noisy fallback)."""
    import ctypes
    for name in ("libcuda.so.1", "libcuda.so"):
        try:
            ctypes.CDLL(name)
            return True
        except OSError:
            continue
    return False


def is_initialized() -> bool:
    return _state is not None


def ensure(arch: str = "auto", fp: int = 32) -> dict:
    """Initialise if nobody has yet; otherwise keep what is there."""
    return info() if _state is not None else init(arch, fp)


def info() -> dict:
    if _state is None:
        raise RuntimeError("taichi_flow.runtime.init() has not been called")
    return {"arch": _state["arch"], "fp": _state["fp"], "cpu_threads": _state["cpu_threads"],
            "taichi": ".".join(map(str, ti.__version__))}


def real():
    """The Taichi float type of this runtime (ti.f32 or ti.f64)."""
    if _state is None:
        raise RuntimeError("taichi_flow.runtime.init() has not been called")
    return ti.f32 if _state["fp"] == 32 else ti.f64


def np_real():
    import numpy as np
    return np.float32 if info()["fp"] == 32 else np.float64
