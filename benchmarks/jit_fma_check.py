#!/usr/bin/env python
"""Which vector instructions does Taichi's CPU JIT emit for our matrix products? Prints JSON.

Compiles a small register-blocked dot-product kernel of the same form as the MLP's cpu family
(taichi_flow/fields/mlp.py), runs it, copies the process's anonymous executable mappings (the
JIT's code; Taichi keeps no object file) and disassembles them with ``objdump`` (binutils).
Counts fused multiply-adds (vfmadd*), separate vmulps / vaddps, their register widths
(xmm 128, ymm 256, zmm 512 bits) and gathers.

Why it matters: a CPU with two FMA ports does 2 x (8 or 16) multiply-adds per cycle; a separate
multiply and add take two of its three FP ports per pair, so without FMAs and at 256 bits the
ceiling is 1.5 pairs x 8 lanes x 2 flops = 24 flop/cycle/core, not 32 (256-bit FMA) or 64
(512-bit FMA, what NumPy's and PyTorch's BLAS use here). Measured on the development machine
(Taichi 1.7.4, LLVM 15, Xeon with AVX-512): zero vfmadd, mul/add pairs in ymm registers. Taichi
marks floating-point operations ``reassoc ninf nsz`` but not ``contract``, and its JIT target
machine keeps LLVM's default (no global FP fusion), so no multiply-add is ever fused.

    python benchmarks/jit_fma_check.py
"""

import ctypes
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, HERE)
from bench_field import stdout_to_stderr  # noqa: E402  (Taichi's banners go to stderr)


def dump_jit_code(path: str) -> int:
    """Write every anonymous executable mapping of this process to ``path``; returns bytes."""
    total = 0
    with open(path, "wb") as out, open("/proc/self/maps") as maps:
        for line in maps:
            parts = line.split()
            if "x" in parts[1] and len(parts) < 6:  # executable and no backing file
                lo, hi = (int(v, 16) for v in parts[0].split("-"))
                out.write(ctypes.string_at(lo, hi - lo))
                total += hi - lo
    return total


def main():
    if not sys.platform.startswith("linux") or shutil.which("objdump") is None:
        sys.exit("jit_fma_check: needs Linux (/proc/self/maps) and objdump (binutils)")
    import taichi as ti
    from taichi_flow.engine import runtime

    with stdout_to_stderr():
        runtime.init("cpu", 32)
    from taichi_flow.engine.fields import mlp  # the kernels it compiles are the MLP's own

    field = mlp.MLPField(depth=3, width=128, seed=0, layout="cpu")
    from taichi_flow.engine import kernels

    x = kernels.from_numpy(np.random.default_rng(0).normal(size=(4096, 3)).astype(np.float32))
    out = kernels.ndarray((4096, 3))
    h = field.forward(x, 0.0, 1.0, out)
    field.backward(h, out, None)
    ti.sync()
    with tempfile.TemporaryDirectory() as d:
        blob = os.path.join(d, "jit.bin")
        size = dump_jit_code(blob)
        asm = subprocess.run(
            ["objdump", "-D", "-b", "binary", "-mi386:x86-64", blob], capture_output=True, text=True, check=True
        ).stdout
    counts = {}
    for m in re.finditer(
        r"\b(vfn?m(?:add|sub)\d{3}[ps]s|vmulps|vaddps|vgather[dq]ps)\s+[^\n]*?%([xyz]mm)\d+\s*$", asm, re.M
    ):
        key = f"{m.group(1) if not m.group(1).startswith('vf') else 'vfmadd*'} {m.group(2)}"
        counts[key] = counts.get(key, 0) + 1
    fma = sum(v for k, v in counts.items() if k.startswith("vfmadd"))
    print(
        json.dumps(
            {
                "jit_code_bytes": size,
                "instructions": dict(sorted(counts.items())),
                "fused_multiply_adds": fma,
                "verdict": "FMA emitted" if fma else "no FMA: separate multiply and add",
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
