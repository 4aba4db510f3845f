"""One optimiser step, written once: the fit loop and every benchmark step through ``Fitter``.

A step over window ``a`` (docs/objective.md): clear the field's tape, evaluate the window's
cost and its gradient (``Objective.window_cost``), take the gradient norm over the parameter
rows the window touched (the grid field: the window's frames; the MLP: all), and, when the
cost is finite and below the divergence bound, one Adam update over those rows. The update
keeps a copy of the rows it overwrites (``last_good``) and zeroes the gradient, so a bad step
restores the weights that gave the last good cost, and the next step needs no separate
gradient reset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from taichi_flow.engine import kernels
from taichi_flow.engine.objective import Objective, ObjectiveConfig
from taichi_flow.engine.optim import Adam


@dataclass
class StepResult:
    cost: float  # the window's cost before the update
    grad_norm: float  # over the rows the window touched
    rows: tuple  # (lo, hi) parameter rows the update changed
    status: str  # "ok", "nan" (cost or gradient not finite) or "diverged" (cost above the bound)

    @property
    def ok(self) -> bool:
        return self.status == "ok"


class Fitter:
    """A field, its objective over the sequence's frames and its Adam optimiser.

    field: a ``Field``; frames: T ndarrays (N_i, 3) of model-unit points (``kernels.from_numpy``);
    objective: an ``ObjectiveConfig``; lr: Adam's learning rate (``step`` may override it);
    frame_positions: ``Units.frame_positions`` (None = evenly spaced frames); guide: a
    ``rigid_guide.Guide`` of the frames (used when the objective's guide_weight > 0); stack: the
    frames' ``PointStack`` at the objective's tau, when the caller has it (``Objective``).
    """

    def __init__(
        self,
        field,
        frames,
        objective: ObjectiveConfig | None = None,
        lr: float = 8e-5,
        frame_positions=None,
        guide=None,
        stack=None,
    ):
        self.field = field
        self.objective = Objective(
            field, frames, objective or ObjectiveConfig(), frame_positions=frame_positions, guide=guide, stack=stack
        )
        self.optimizer = Adam(field.params, field.grads, lr=lr)
        self.last_good = kernels.ndarray(field.params.shape)  # the weights of the last good cost
        kernels.copy1d(self.last_good, field.params)
        self._grads_zero = False  # Adam's update zeroes the gradient after each step
        self._last_rows = (0, int(field.params.shape[0]))

    @property
    def num_windows(self) -> int:
        return self.objective.num_windows

    def step(self, window: int, lr: float | None = None, divergence_cost: float = math.inf) -> StepResult:
        """One optimiser step over ``window``; on a bad cost the weights go back to the last good ones."""
        field = self.field
        field.reset_tape()
        if not self._grads_zero:
            field.zero_grad()
        cost = self.objective.window_cost(window)
        rows = field.touched_params()  # the gradient is zero outside (the grid: other frames)
        gnorm = self.optimizer.grad_norm(rows)
        if not (math.isfinite(cost) and math.isfinite(gnorm)) or cost > divergence_cost:
            status = "nan" if not math.isfinite(cost + gnorm) else "diverged"
            # the last update changed only its rows, and last_good holds them from before it
            kernels.copy_range(field.params, self.last_good, *self._last_rows)
            return StepResult(float(cost), float(gnorm), tuple(rows), status)
        # last_good[rows] = the weights that gave this cost, then the update, then zero the gradient
        self.optimizer.step(lr, keep=self.last_good, zero_grad=True, rows=rows)
        self._grads_zero, self._last_rows = True, tuple(rows)
        return StepResult(float(cost), float(gnorm), tuple(rows), "ok")
