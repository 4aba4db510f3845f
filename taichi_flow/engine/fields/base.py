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

The Euler step x + f(x) is part of the contract, so that a field may fuse it into its own
launches: ``forward(..., warped=W)`` also writes W = x + out, and ``backward(..., grad_x,
through=True)`` also adds grad_out itself into grad_x (the identity path of x + f(x)).
A field may defer part of backward's work on ``grads`` (the grid field on the CPU folds its
per-thread buffers): ``grads`` is complete after ``finish_backward()``, which the objective
calls once per step, after its last backward, with ``with_prior=True`` (the field's own prior
is added there).
"""

from __future__ import annotations

import numpy as np

from taichi_flow.engine import kernels, runtime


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

    def forward(self, x, t: float, d: float, out, save: bool = True, warped=None):
        """out (N, 3) = f(x (N, 3), t, d), and warped (N, 3) = x + out when given. Returns a
        tape handle when ``save``, else None."""
        raise NotImplementedError

    def backward(self, handle, grad_out, grad_x=None, through: bool = False) -> None:
        """grads += J_theta^T grad_out; grad_x += J_x^T grad_out (+ grad_out when ``through``)
        when grad_x is not None. ``grads`` may be incomplete until ``finish_backward()``."""
        raise NotImplementedError

    # ---- many evaluations at once -------------------------------------------------------
    def forward_segments(self, x, out, segments, save: bool = True, warped=None, static: bool = False, like=None):
        """Several evaluations in one call: segment (x_off, out_off, n, t, d) writes f at rows
        [x_off, x_off + n) of x (Rx, 3) into rows [out_off, out_off + n) of out (Ro, 3), and of
        warped (x + f) when given. Returns one tape handle for them all when ``save``. A field
        may run them in one launch (the grid field does: on the CPU a launch's thread-pool
        wake-up costs about as much as a small evaluation); this default copies each segment
        out and calls ``forward``. ``static``: x never changes while the field lives (the
        objective's stacked frames) and each of its row ranges is always evaluated at the same
        frame, so a field may keep per-point work for the next call (the grid field keeps the
        cells it found); ``like`` = (cloud, [row offset per segment or None]): each segment's
        points are displaced copies of those rows of a static cloud evaluated before at the same
        times (a rollout's points and the frame it started from), a hint a field may use (the
        grid field starts from the cells found for them); or ``like`` = (cloud, [(first row,
        size) per segment or None], index): point i of a segment, x row n, lies near row
        first + index[n] of that range (index an (Rx,) i32 ndarray, < 0 for no hint; e.g. its
        nearest target point). This default ignores both."""
        recs = []
        for x_off, out_off, n, t, d in segments:
            if n == 0:
                continue
            xs, o = self._segment_scratch("x", n), self._segment_scratch("out", n)
            kernels.copy_rows(xs, 0, x, x_off, n)
            h = self.forward(xs, t, d, o, save=save)
            kernels.copy_rows(out, out_off, o, 0, n)
            if warped is not None:
                kernels.add_rows(warped, out_off, x, x_off, o, 0, n)
            recs.append((h, x_off, out_off, n))
        return ("segments", recs) if save else None

    def backward_segments(self, handle, grad_out, grad_x=None, through: bool = False) -> None:
        """The backward of a ``forward_segments`` handle: grad_out has the forward's out rows,
        grad_x its x rows (added into; the segments' x rows must not overlap)."""
        if not (isinstance(handle, tuple) and len(handle) == 2 and handle[0] == "segments"):
            raise ValueError(f"{type(self).__name__}.backward_segments: not a forward_segments handle: {handle!r}")
        for h, x_off, out_off, n in handle[1]:
            go = self._segment_scratch("grad_out", n)
            kernels.copy_rows(go, 0, grad_out, out_off, n)
            gx = None
            if grad_x is not None:
                gx = self._segment_scratch("grad_x", n)
                gx.fill(0)  # backward adds into it
            self.backward(h, go, gx)
            if grad_x is not None:
                kernels.add_rows(grad_x, x_off, grad_x, x_off, gx, 0, n)
                if through:
                    kernels.add_rows(grad_x, x_off, grad_x, x_off, go, 0, n)

    def _segment_scratch(self, role: str, n: int):
        """An (n, 3) scratch array of the default segment path, one per role and size (a field's
        own forward and backward keep what they need of their arguments, so it is reused)."""
        pool = self.__dict__.setdefault("_seg_scratch", {})
        a = pool.get((role, n))
        if a is None:
            if len(pool) >= 64:
                pool.clear()
            a = pool[(role, n)] = kernels.ndarray((n, 3))
        return a

    def finish_backward(self, with_prior: bool = False) -> float:
        """Complete ``grads`` after a step's backwards (nothing to do unless a field defers).
        ``with_prior``: also add the gradient of the field's own prior and return its value
        (the objective's call, once per step after its last backward; a field may fuse both
        into one pass); else 0."""
        return self.regularizer() if with_prior else 0.0

    def regularizer(self) -> float:
        """Value of the field's own prior (0 for the MLP); its gradient is ADDED into grads."""
        return 0.0

    def touched_params(self) -> tuple:
        """[lo, hi): the parameters a step's gradient can be nonzero in (after its backwards and
        ``finish_backward``); outside, it is zero, so an optimiser may skip them. Default: all."""
        return (0, int(self.num_params))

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
            xs = kernels.from_numpy(x[s : s + chunk])
            o = kernels.ndarray(xs.shape)
            self.forward(xs, t, d, o, save=False)
            out[s : s + chunk] = o.to_numpy()
        return out
