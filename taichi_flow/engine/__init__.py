"""The numerical engine, a leaf: Taichi kernels, the fields (grid, MLP), the sparse-grid truncated
Chamfer, the objective and its priors with hand-written backward passes, Adam, the warm start's
regression, the runtime (``ti.init``, once). It imports NumPy, SciPy, Taichi and ``taichi_flow.units``,
nothing else of the package: every policy (presets, guides, budgets) lives in ``taichi_flow.fitting``.
"""

__all__ = [
    "runtime",
    "kernels",
    "launch",
    "chamfer",
    "objective",
    "priors",
    "clusters",
    "optim",
    "fitter",
    "warm_start",
    "fields",
    "device",
    "frontend",
]
