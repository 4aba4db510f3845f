"""Small element-wise kernels over ndarrays shared by the engine, and array helpers.

Array conventions (every module): point clouds are ``ti.ndarray(real, (N, 3))`` in model units;
per-point scalars ``(N,)``; indices ``ti.i32``. ``real`` is ``runtime.real()`` (f32, or f64 in
gradient tests). Kernels take ndarrays without a fixed dtype so they serve both precisions.
"""

import numpy as np
import taichi as ti

from taichi_flow.engine import launch, runtime

# Taichi's smallest CPU task: its CPU backend cuts a parallel loop into tasks of >= 512
# iterations (ti.loop_config(block_dim=...) does not lower it), so a loop over a few blocks
# runs on one core. Kernels that want one task per block give each block this many iterations
# of which only the first works (fields/mlp.py, fields/grid.py).
CPU_TASK_ITEMS = 512


def serial_pointwise() -> bool:
    """Whether cheap point-wise loops run serially (the CPU: a parallel loop there costs about
    thread-pool wake-up, more than a cheap loop's work: benchmarks/thread_pool.py; CUDA, and the GPU paths on the
    CPU (``runtime.gpu_paths()``): never). Read when a kernel is compiled, as
    ``ti.loop_config(serialize=ti.static(serial_pointwise()))``."""
    return not runtime.gpu_paths()


def ndarray(shape, dtype=None):
    """A zero-filled Taichi ndarray of the runtime's float type (or ``dtype``)."""
    a = ti.ndarray(dtype or runtime.real(), shape)
    a.fill(0)
    return a


def from_numpy(x: np.ndarray, dtype=None):
    """Copy a NumPy array into a new Taichi ndarray (float arrays take the runtime's type)."""
    x = np.asarray(x)
    if dtype is None:
        dtype = runtime.real() if x.dtype.kind == "f" else ti.i32
        x = x.astype(runtime.np_real() if x.dtype.kind == "f" else np.int32, copy=False)
    a = ti.ndarray(dtype, x.shape)
    a.from_numpy(np.ascontiguousarray(x))
    return a


@ti.func
def segment_of(q, table: ti.template(), S, col):
    """The segment of item q in a batch of S segments whose first items are table[:, col]
    (ascending; S is small), and q's index inside it: (s, q - table[s, col])."""
    s = 0
    while s + 1 < S and q >= table[s + 1, col]:
        s += 1
    return s, q - table[s, col]


@launch.fast
@ti.kernel
def add_into(dst: ti.types.ndarray(ndim=2), src: ti.types.ndarray(ndim=2)):
    """dst += src, both (N, 3)."""
    for i, k in ti.ndrange(dst.shape[0], dst.shape[1]):
        dst[i, k] += src[i, k]


@launch.fast
@ti.kernel
def add_to(out: ti.types.ndarray(ndim=2), a: ti.types.ndarray(ndim=2), b: ti.types.ndarray(ndim=2)):
    """out = a + b, all (N, 3) (a warped cloud: points + flow)."""
    for i, k in ti.ndrange(out.shape[0], out.shape[1]):
        out[i, k] = a[i, k] + b[i, k]


@launch.fast
@ti.kernel
def copy_rows(dst: ti.types.ndarray(ndim=2), d_off: ti.i32, src: ti.types.ndarray(ndim=2), s_off: ti.i32, n: ti.i32):
    """dst[d_off + i] = src[s_off + i] for i < n, all (., 3)."""
    for i in range(n):
        for k in ti.static(range(3)):
            dst[d_off + i, k] = src[s_off + i, k]


@launch.fast
@ti.kernel
def add_rows(
    dst: ti.types.ndarray(ndim=2),
    d_off: ti.i32,
    a: ti.types.ndarray(ndim=2),
    a_off: ti.i32,
    b: ti.types.ndarray(ndim=2),
    b_off: ti.i32,
    n: ti.i32,
):
    """dst[d_off + i] = a[a_off + i] + b[b_off + i] for i < n, all (., 3) (dst may be a)."""
    for i in range(n):
        for k in ti.static(range(3)):
            dst[d_off + i, k] = a[a_off + i, k] + b[b_off + i, k]


@ti.kernel
def copy1d(dst: ti.types.ndarray(ndim=1), src: ti.types.ndarray(ndim=1)):
    """dst = src, both (P,) (a device-side snapshot of a parameter vector)."""
    for i in range(dst.shape[0]):
        dst[i] = src[i]


@ti.kernel
def copy_range(dst: ti.types.ndarray(ndim=1), src: ti.types.ndarray(ndim=1), lo: ti.i32, hi: ti.i32):
    """dst[lo:hi] = src[lo:hi], both (P,)."""
    for i in range(lo, hi):
        dst[i] = src[i]
