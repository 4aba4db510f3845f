"""Whether a CUDA GPU can be used, asked of the NVIDIA driver through ctypes (no Taichi import,
so the CLI can check ``--arch cuda`` before it reads or writes anything)."""

from __future__ import annotations

import ctypes
import os


class DeviceUnavailable(ValueError):
    """``--arch cuda`` on a machine without a usable CUDA GPU (a one-line message; a ValueError,
    so the CLI reports it and exits 2)."""


def cuda_problem() -> str | None:
    """Why no CUDA GPU can be used here (``"libcuda.so.1 cannot be loaded: no NVIDIA driver"``,
    ``"cuInit failed (CUDA error 100)"``, ``"no CUDA device"``), or None when the driver sees at
    least one device. Env TAICHI_FLOW_NO_CUDA=1 pretends there is none (tests of the fallback
    and of the error on a GPU machine)."""
    if os.environ.get("TAICHI_FLOW_NO_CUDA", "") == "1":
        return "TAICHI_FLOW_NO_CUDA=1"
    lib = None
    for name in ("libcuda.so.1", "libcuda.so"):
        try:
            lib = ctypes.CDLL(name)
            break
        except OSError:
            continue
    if lib is None:
        return "libcuda.so.1 cannot be loaded: no NVIDIA driver"
    try:
        rc = lib.cuInit(0)
        if rc != 0:
            return f"cuInit failed (CUDA error {rc})"
        n = ctypes.c_int(0)
        rc = lib.cuDeviceGetCount(ctypes.byref(n))
        if rc != 0:
            return f"cuDeviceGetCount failed (CUDA error {rc})"
    except AttributeError:
        return "the CUDA driver library lacks cuInit"
    return None if n.value > 0 else "no CUDA device"


def require(arch: str) -> None:
    """Raise ``DeviceUnavailable`` when ``arch`` is "cuda" and no CUDA GPU can be used."""
    if arch == "cuda":
        problem = cuda_problem()
        if problem:
            raise DeviceUnavailable(f"--arch cuda: no usable CUDA GPU ({problem}); use --arch cpu or --arch auto")
