"""A parallel compute loop for runtime's worker pinning (kernels cannot live in runtime.py,
which postpones its annotations)."""

import taichi as ti


@ti.kernel
def busy_loop(a: ti.types.ndarray(ndim=1), reps: ti.i32):
    """a[i] = reps iterations of a sine map: pure compute, no memory traffic to speak of."""
    for i in range(a.shape[0]):
        x = ti.cast(i, ti.f32) * 1e-4
        for _ in range(reps):
            x = ti.sin(x) * 0.99 + 0.01
        a[i] = x
