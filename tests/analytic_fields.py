"""Fields with known flow, for testing the query and tracking code against exact answers.

Every field here is affine in position and time, separately for each direction:

    f(x, t, d) = A_d x + b_d + t c_d          x (N, 3) model units, t the time feature

with (A_d, b_d, c_d) for d = +1 and d = -1 packed in the flat ``params`` (30,) ndarray of the
Field interface. That family contains constant velocity (A = 0), rigid rotation velocity about
an axis (A = [w]x), and time-dependent drift (c != 0), and lets the backward field differ from
the negated forward one. ``forward`` runs a small Taichi kernel over the (N, 3) ndarrays;
``backward`` is not needed by the query code and raises.
"""

import numpy as np
import taichi as ti

from taichi_flow.engine import kernels
from taichi_flow.engine.fields.base import Field

_BLOCK = 15  # 9 (A, row-major) + 3 (b) + 3 (c) numbers per direction


@ti.kernel
def _affine_flow(
    x: ti.types.ndarray(ndim=2), out: ti.types.ndarray(ndim=2), p: ti.types.ndarray(ndim=1), base: ti.i32, t: float
):
    """out (N, 3) = A x + b + t c with A, b, c read from p[base : base + 15]."""
    for i in range(x.shape[0]):
        for r in ti.static(range(3)):
            acc = p[base + 9 + r] + t * p[base + 12 + r]
            for k in ti.static(range(3)):
                acc += p[base + 3 * r + k] * x[i, k]
            out[i, r] = acc


def skew(w) -> np.ndarray:
    """(3,) -> (3, 3) matrix [w]x with [w]x v = w x v."""
    w = np.asarray(w, np.float64)
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


class AffineField(Field):
    kind = "analytic-affine"

    def __init__(self, A_fwd=None, b_fwd=None, c_fwd=None, A_back=None, b_back=None, c_back=None):
        z3, z33 = np.zeros(3), np.zeros((3, 3))
        pick = lambda v, z: z if v is None else np.asarray(v, np.float64).reshape(z.shape)
        self.A = {+1: pick(A_fwd, z33), -1: pick(A_back, z33)}
        self.b = {+1: pick(b_fwd, z3), -1: pick(b_back, z3)}
        self.c = {+1: pick(c_fwd, z3), -1: pick(c_back, z3)}
        flat = np.concatenate([np.concatenate([self.A[d].ravel(), self.b[d], self.c[d]]) for d in (+1, -1)])
        self.params = kernels.from_numpy(flat)
        self.grads = kernels.ndarray((flat.size,))
        self.calls = 0  # number of forward evaluations (tests check batching)

    # ---- NumPy statement of the same field (the tests' oracle) ------------------------
    def numpy(self, x, t, d) -> np.ndarray:
        d = +1 if d > 0 else -1
        x = np.asarray(x, np.float64).reshape(-1, 3)
        return x @ self.A[d].T + self.b[d] + t * self.c[d]

    # ---- Field interface -------------------------------------------------------------
    def reset_tape(self) -> None:
        pass  # nothing is ever saved

    def forward(self, x, t, d, out, save=True):
        if x.shape != out.shape or len(x.shape) != 2 or x.shape[1] != 3:
            raise ValueError(f"forward needs x and out of the same (N, 3) shape, got {x.shape}, {out.shape}")
        self.calls += 1
        _affine_flow(x, out, self.params, 0 if d > 0 else _BLOCK, float(t))
        return None

    def backward(self, handle, grad_out, grad_x=None):
        raise NotImplementedError("analytic test fields have no parameter gradient")

    def config(self) -> dict:
        return {
            "kind": self.kind,
            **{
                f"{n}_{'fwd' if d > 0 else 'back'}": getattr(self, n)[d].tolist()
                for n in ("A", "b", "c")
                for d in (+1, -1)
            },
        }


def constant_velocity(v_fwd, v_back=None) -> AffineField:
    """f = v_fwd forward and v_back backward (default -v_fwd); model units per frame."""
    v_fwd = np.asarray(v_fwd, np.float64)
    return AffineField(b_fwd=v_fwd, b_back=-v_fwd if v_back is None else v_back)


def rotation(omega, center=(0.0, 0.0, 0.0)) -> AffineField:
    """Velocity of a rigid rotation w x (x - c) (rad per frame about axis w through c).

    The exact trajectory over s frames is a rotation by |w| s; Euler steps only approach it as
    the step shrinks. The backward field is the exact reverse velocity -w x (x - c).
    """
    W = skew(omega)
    b = -W @ np.asarray(center, np.float64)
    return AffineField(A_fwd=W, b_fwd=b, A_back=-W, b_back=-b)


def asymmetric() -> AffineField:
    """A field whose backward output is deliberately NOT the negated forward one, and whose
    values depend on position and time (so a wrong time feature or direction shows)."""
    return AffineField(
        A_fwd=0.05 * np.eye(3),
        b_fwd=[0.3, -0.1, 0.2],
        c_fwd=[0.4, 0.0, -0.2],
        A_back=skew([0.0, 0.0, 0.1]),
        b_back=[-0.1, 0.5, 0.05],
        c_back=[0.0, -0.3, 0.1],
    )


def rotation_matrix(axis, angle) -> np.ndarray:
    """Rodrigues: (3, 3) rotation by ``angle`` rad about unit ``axis``."""
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    K = skew(a)
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K
