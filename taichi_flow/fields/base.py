"""The Field interface: what the objective, the query code and the tracker may rely on.

A field is f(x, t, d) -> the displacement of a point x over one frame interval, forward (d = +1,
t -> t+1) or backward (d = -1, t -> t-1), in model units; ``t`` is the time feature of
``units.time_feature``. The objective never knows which kind of field it talks to (MLP or grid).

Parameters live in ONE flat ndarray ``params`` (P,) of ``runtime.real()``; ``grads`` (P,) is
its gradient, accumulated by ``backward`` and cleared by ``zero_grad``. The optimiser works on
these flat arrays only.

Tape: ``forward(..., save=True)`` keeps what its backward needs and returns a handle (int);
``backward(handle, grad_out, grad_x)`` then adds J_theta^T grad_out into ``grads`` and, when
``grad_x`` is given, ADDS J_x^T grad_out into ``grad_x`` (accumulate, not overwrite).
``reset_tape()`` forgets every saved evaluation (call it at the start of each step); handles
are valid until then. Every array argument is an ndarray of exactly (N, 3).
"""
from __future__ import annotations

import numpy as np

from .. import kernels, runtime


class Field:
    kind: str = "abstract"

    # ---- the contract ----------------------------------------------------------------
    params = None  # ti.ndarray (P,)
    grads = None  # ti.ndarray (P,)

    @property
    def num_params(self) -> int:
        return int(self.params.shape[0])

    def zero_grad(self) -> None:
        self.grads.fill(0)

    def reset_tape(self) -> None:
        raise NotImplementedError

    def forward(self, x, t: float, d: float, out, save: bool = True):
        """out (N, 3) = f(x (N, 3), t, d). Returns a tape handle when ``save``, else None."""
        raise NotImplementedError

    def backward(self, handle, grad_out, grad_x=None) -> None:
        """grads += J_theta^T grad_out; grad_x += J_x^T grad_out when grad_x is not None."""
        raise NotImplementedError

    def regularizer(self) -> float:
        """Value of the field's own prior (0 for the MLP); its gradient is ADDED into grads.
        Called once per optimiser step by the objective."""
        return 0.0

    def config(self) -> dict:
        """JSON-able description of the architecture (``kind`` included): enough to rebuild it."""
        raise NotImplementedError

    def state(self) -> dict:
        """Everything to save in field.npz: ``{"params": (P,) array, **arrays}``."""
        return {"params": self.params.to_numpy()}

    def load_params(self, params: np.ndarray) -> None:
        params = np.asarray(params)
        if params.shape != (self.num_params,):
            raise ValueError(f"parameter vector has shape {params.shape}, field expects ({self.num_params},)")
        self.params.from_numpy(params.astype(runtime.np_real()))

    # ---- conveniences built on the contract ------------------------------------------
    def evaluate(self, x: np.ndarray, t: float, d: float, chunk: int = 1 << 16) -> np.ndarray:
        """f at NumPy points (N, 3) model units -> (N, 3) float64, without a tape."""
        x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        out = np.empty_like(x)
        for s in range(0, len(x), chunk):
            xs = kernels.from_numpy(x[s:s + chunk])
            o = kernels.ndarray(xs.shape)
            self.forward(xs, t, d, o, save=False)
            out[s:s + chunk] = o.to_numpy()
        return out
