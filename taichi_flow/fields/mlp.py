"""The EulerFlow MLP field in Taichi, with a hand-written backward pass.

f(x, t, d): input [x, y, z, t, d] (5 features), L ReLU layers of width W, a linear output of 3
(EULERFLOW_SPEC §1): Linear(5, W), ReLU, (L-1) x [Linear(W, W), ReLU], Linear(W, 3).

Parameters: ONE flat vector (P,) in PyTorch ``nn.Sequential`` order: for every Linear layer k,
its weight (out, in) row-major, then its bias (out,). ``params_from_torch_state`` maps a state
dict (``net.{2k}.weight`` / ``net.{2k}.bias``) onto it. P = 5W + W + (L-1)(W² + W) + 3W + 3
(116,739 for L = 8, W = 128).

Two kernel families compute the same maths with layouts suited to each processor:

* ``cpu`` (register-blocked dot products, which LLVM vectorises along the contiguous reduction
  axis): activations flow point-major (N, W) through scratch buffers, the tape keeps them
  FEATURE-major (W, N) so that the weight gradient dW = G^T H is a dot product along points
  (contiguous in both operands). The backward data pass writes each layer's gradient in both
  layouts (point-major for the next data pass, feature-major for dW).
* ``gpu`` (one thread per output element, coalesced over the output index): everything
  point-major; forward reads the packed transposed weights W^T (in, out).

Parameter gradients are reductions over points, done WITHOUT atomics: points are cut into
chunks, one thread owns a block of weights for one chunk and writes a partial sum, and a
reduce kernel (one thread per weight) adds the partials into ``grads``.

Tape memory: each saved evaluation keeps the L post-ReLU activations and the 5 input features,
(L*W + 5) * N reals: 4.1 KiB per point for L = 8, W = 128 in float32 (6,000 points: 25 MiB;
30,000 points: 123 MiB; 50,000 points: 205 MiB). Slots are reused after ``reset_tape`` and
grow to the largest N they have seen (rounded up to 1,024 points); a step of 20 evaluations
over 30,000 points holds 2.5 GiB of tape.
"""

import functools
import math

import numpy as np
import taichi as ti

from .. import runtime
from .base import Field

INPUTS = ["x", "y", "z", "t", "d"]
NUM_IN = 5
NUM_OUT = 3

# Register blocks of the cpu family (points x outputs per thread), measured on a 2-core Xeon
# (benchmarks/bench_field.py): larger blocks spill, smaller ones reload operands.
CPU_FWD_BLOCK = (3, 8)
CPU_BWD_BLOCK = (3, 8)
CPU_DW_BLOCK = (4, 4)  # outputs x inputs per thread in dW
CPU_DW_CHUNK = 2048  # points per partial sum in dW (keeps the operands in L2)
GPU_DW_CHUNK = 256
_CAP_ROUND = 1024

nd1 = ti.types.ndarray(ndim=1)
nd2 = ti.types.ndarray(ndim=2)
nd3 = ti.types.ndarray(ndim=3)


def _divisor_block(m: int, pref: int) -> int:
    """Largest b <= pref that divides m (register blocks must tile the layer exactly)."""
    for b in range(min(pref, m), 0, -1):
        if m % b == 0:
            return b
    return 1


def layer_sizes(depth: int, width: int) -> list[tuple[int, int]]:
    """(in, out) of every Linear layer, input to output."""
    return [(NUM_IN, width)] + [(width, width)] * (depth - 1) + [(width, NUM_OUT)]


def layer_offsets(depth: int, width: int) -> list[tuple[int, int]]:
    """(weight offset, bias offset) of every Linear layer in the flat parameter vector."""
    offs, p = [], 0
    for fin, fout in layer_sizes(depth, width):
        offs.append((p, p + fin * fout))
        p += fin * fout + fout
    return offs


def num_params(depth: int, width: int) -> int:
    return sum(fin * fout + fout for fin, fout in layer_sizes(depth, width))


def init_params(depth: int, width: int, seed: int = 0) -> np.ndarray:
    """Xavier-uniform weights U(-a, a), a = sqrt(6 / (fan_in + fan_out)), zero biases, drawn
    layer by layer from ``numpy.random.default_rng(seed)``. Returns (P,) float64."""
    rng = np.random.default_rng(seed)
    parts = []
    for fin, fout in layer_sizes(depth, width):
        a = math.sqrt(6.0 / (fin + fout))
        parts += [rng.uniform(-a, a, size=(fout, fin)).ravel(), np.zeros(fout)]
    return np.concatenate(parts)


def params_from_torch_state(state: dict) -> np.ndarray:
    """Flat (P,) float64 parameters from a state dict of NumPy arrays of the reference's
    ``nn.Sequential`` (keys ``net.{2k}.weight`` (out, in) and ``net.{2k}.bias`` (out,)).
    A ``net.`` prefix is optional; ``_orig_mod.`` (torch.compile) is stripped."""
    clean = {}
    for key, val in state.items():
        k = key.replace("_orig_mod.", "")
        k = k[4:] if k.startswith("net.") else k
        clean[k] = np.asarray(val, dtype=np.float64)
    idx = sorted({int(k.split(".")[0]) for k in clean if k.split(".")[0].isdigit()})
    if not idx or idx != list(range(0, 2 * len(idx), 2)):
        raise ValueError(f"torch state: expected Linear layers at net.0, net.2, ...; got keys {sorted(state)}")
    parts, prev_out = [], NUM_IN
    for j, k in enumerate(idx):
        try:
            w, b = clean[f"{k}.weight"], clean[f"{k}.bias"]
        except KeyError as e:
            raise ValueError(f"torch state: missing {e.args[0]!r}") from None
        if w.ndim != 2 or w.shape[1] != prev_out or b.shape != (w.shape[0],):
            raise ValueError(f"torch state: layer net.{k} has weight {w.shape} and bias {b.shape}, "
                             f"expected ({'out'}, {prev_out}) and (out,)")
        parts += [w.ravel(), b]
        prev_out = w.shape[0]
    if prev_out != NUM_OUT:
        raise ValueError(f"torch state: the last layer has {prev_out} outputs, expected {NUM_OUT}")
    return np.concatenate(parts)


# ------------------------------------------------------------------------------------------
# Kernels shared by both families
# ------------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=None)
def _k_pack_transposed(fin: int, fout: int):
    @ti.kernel
    def pack(params: nd1, wt: nd1, w_off: ti.i32):
        """wt[w_off + i*out + o] = W[o, i]: the layer's weight transposed to (in, out)."""
        for o, i in ti.ndrange(fout, fin):
            wt[w_off + i * fout + o] = params[w_off + o * fin + i]
    return pack


@functools.lru_cache(maxsize=None)
def _k_reduce(fin: int, fout: int):
    @ti.kernel
    def reduce(partial: nd3, pbias: nd2, nch: ti.i32, grads: nd1, w_off: ti.i32, b_off: ti.i32):
        """grads[W] += sum_c partial[c] (out, in); grads[b] += sum_c pbias[c] (out,).
        One thread per parameter: no atomics."""
        for o, i in ti.ndrange(fout, fin + 1):
            s = 0.0
            if i < fin:
                for c in range(nch):
                    s += partial[c, o, i]
                grads[w_off + o * fin + i] += s
            else:
                for c in range(nch):
                    s += pbias[c, o]
                grads[b_off + o] += s
    return reduce


@functools.lru_cache(maxsize=None)
def _k_first_layer(width: int, save_h: bool, save_in: bool, feature_major: bool):
    @ti.kernel
    def first(x: nd2, t: float, d: float, params: nd1, n: ti.i32, out: nd2, tape_h: nd2, tape_in: nd2):
        """out (n, W) = relu(W0 [x, y, z, t, d] + b0); x (n, 3). When saving, the tape keeps h0
        and the 5 input features, (W, n) / (5, n) feature-major or (n, W) / (n, 5)."""
        b_off = NUM_IN * width
        for j, o in ti.ndrange(n, width):
            w = o * NUM_IN
            v = (params[b_off + o] + params[w] * x[j, 0] + params[w + 1] * x[j, 1]
                 + params[w + 2] * x[j, 2] + params[w + 3] * t + params[w + 4] * d)
            v = ti.max(v, 0.0)
            out[j, o] = v
            if ti.static(save_h):
                if ti.static(feature_major):
                    tape_h[o, j] = v
                else:
                    tape_h[j, o] = v
        if ti.static(save_in):
            for j in range(n):
                feats = ti.Vector([x[j, 0], x[j, 1], x[j, 2], t, d])
                for c in ti.static(range(NUM_IN)):
                    if ti.static(feature_major):
                        tape_in[c, j] = feats[c]
                    else:
                        tape_in[j, c] = feats[c]
    return first


@functools.lru_cache(maxsize=None)
def _k_transpose3():
    @ti.kernel
    def tr(src: nd2, n: ti.i32, dst: nd2):
        """dst (3, n) = src (n, 3)^T."""
        for j, c in ti.ndrange(n, NUM_OUT):
            dst[c, j] = src[j, c]
    return tr


# ------------------------------------------------------------------------------------------
# cpu family: register-blocked dot products
# ------------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=None)
def _k_cpu_dense(fin: int, fout: int, pb: int, ob: int, relu: bool, save: bool):
    nob = fout // ob

    @ti.kernel
    def dense(X: nd2, params: nd1, w_off: ti.i32, b_off: ti.i32, n: ti.i32, C: nd2, HT: nd2):
        """C (n, out) = act(X (n, in) W^T + b); when saving also HT (out, n) = C^T.
        A thread owns pb points x ob outputs; the loop over inputs is contiguous in X's rows
        and W's rows, which LLVM vectorises."""
        npb = (n + pb - 1) // pb
        for blk, obi in ti.ndrange(npb, nob):
            n0 = blk * pb
            o0 = obi * ob
            acc = ti.Matrix.zero(float, pb, ob)
            for i in range(fin):
                for p in ti.static(range(pb)):
                    xv = X[ti.min(n0 + p, n - 1), i]
                    for q in ti.static(range(ob)):
                        acc[p, q] += xv * params[w_off + (o0 + q) * fin + i]
            for p in ti.static(range(pb)):
                if n0 + p < n:
                    for q in ti.static(range(ob)):
                        v = acc[p, q] + params[b_off + o0 + q]
                        if ti.static(relu):
                            v = ti.max(v, 0.0)
                        C[n0 + p, o0 + q] = v
                        if ti.static(save):
                            HT[o0 + q, n0 + p] = v
    return dense


@functools.lru_cache(maxsize=None)
def _k_cpu_back_data(fin: int, fout: int, pb: int, ib: int):
    nib = fin // ib

    @ti.kernel
    def back_data(G: nd2, wt: nd1, w_off: ti.i32, HprevT: nd2, n: ti.i32, Gp: nd2, GpT: nd2):
        """Gp (n, in) = (G (n, out) W) * [h_prev > 0], also written as GpT (in, n).
        HprevT (in, n) is the previous layer's saved activation; wt holds W^T (in, out)."""
        npb = (n + pb - 1) // pb
        for blk, ibi in ti.ndrange(npb, nib):
            n0 = blk * pb
            i0 = ibi * ib
            acc = ti.Matrix.zero(float, pb, ib)
            for o in range(fout):
                for p in ti.static(range(pb)):
                    gv = G[ti.min(n0 + p, n - 1), o]
                    for r in ti.static(range(ib)):
                        acc[p, r] += gv * wt[w_off + (i0 + r) * fout + o]
            for p in ti.static(range(pb)):
                if n0 + p < n:
                    for r in ti.static(range(ib)):
                        v = acc[p, r] if HprevT[i0 + r, n0 + p] > 0 else 0.0
                        Gp[n0 + p, i0 + r] = v
                        GpT[i0 + r, n0 + p] = v
    return back_data


@functools.lru_cache(maxsize=None)
def _k_cpu_weight_grad(fin: int, fout: int, qb: int, rb: int, chunk: int):
    nqb, nrb = fout // qb, fin // rb

    @ti.kernel
    def weight_grad(GT: nd2, AT: nd2, n: ti.i32, partial: nd3, pbias: nd2):
        """partial[c] (out, in) = sum over chunk c of G^T A, pbias[c] (out,) = sum of G, with
        GT (out, n) and AT (in, n) feature-major: dot products along points."""
        nch = (n + chunk - 1) // chunk
        for c, qi, ri in ti.ndrange(nch, nqb, nrb):
            o0 = qi * qb
            i0 = ri * rb
            lo = c * chunk
            hi = ti.min(lo + chunk, n)
            acc = ti.Matrix.zero(float, qb, rb)
            for j in range(lo, hi):
                for q in ti.static(range(qb)):
                    gv = GT[o0 + q, j]
                    for r in ti.static(range(rb)):
                        acc[q, r] += gv * AT[i0 + r, j]
            for q in ti.static(range(qb)):
                for r in ti.static(range(rb)):
                    partial[c, o0 + q, i0 + r] = acc[q, r]
        for c, o in ti.ndrange(nch, fout):
            lo = c * chunk
            hi = ti.min(lo + chunk, n)
            s = 0.0
            for j in range(lo, hi):
                s += GT[o, j]
            pbias[c, o] = s
    return weight_grad


@functools.lru_cache(maxsize=None)
def _k_cpu_grad_input(width: int):
    @ti.kernel
    def grad_input(G0: nd2, wt: nd1, n: ti.i32, grad_x: nd2):
        """grad_x (n, 3) += G0 (n, W) W0[:, :3]; wt holds W0^T (5, W) at offset 0."""
        for j in range(n):
            a0 = 0.0
            a1 = 0.0
            a2 = 0.0
            for o in range(width):
                g = G0[j, o]
                a0 += g * wt[o]
                a1 += g * wt[width + o]
                a2 += g * wt[2 * width + o]
            grad_x[j, 0] += a0
            grad_x[j, 1] += a1
            grad_x[j, 2] += a2
    return grad_input


# ------------------------------------------------------------------------------------------
# gpu family: one thread per output element, coalesced over the output index
# ------------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=None)
def _k_gpu_dense(fin: int, fout: int, relu: bool):
    @ti.kernel
    def dense(X: nd2, wt: nd1, w_off: ti.i32, b_off: ti.i32, n: ti.i32, C: nd2):
        """C (n, out) = act(X (n, in) W^T + b); wt holds W^T (in, out) (biases at their usual
        offsets): a warp reads one row of X (broadcast) and consecutive columns of W^T."""
        for j, o in ti.ndrange(n, fout):
            s = wt[b_off + o]
            for i in range(fin):
                s += X[j, i] * wt[w_off + i * fout + o]
            if ti.static(relu):
                s = ti.max(s, 0.0)
            C[j, o] = s
    return dense


@functools.lru_cache(maxsize=None)
def _k_gpu_back_data(fin: int, fout: int):
    @ti.kernel
    def back_data(G: nd2, params: nd1, w_off: ti.i32, Hprev: nd2, n: ti.i32, Gp: nd2):
        """Gp (n, in) = (G (n, out) W) * [h_prev > 0]; W (out, in) read coalesced along in."""
        for j, i in ti.ndrange(n, fin):
            s = 0.0
            if Hprev[j, i] > 0:
                for o in range(fout):
                    s += G[j, o] * params[w_off + o * fin + i]
            Gp[j, i] = s
    return back_data


@functools.lru_cache(maxsize=None)
def _k_gpu_weight_grad(fin: int, fout: int, chunk: int):
    @ti.kernel
    def weight_grad(G: nd2, A: nd2, n: ti.i32, partial: nd3, pbias: nd2):
        """partial[c, o, i] = sum over chunk c of G[j, o] A[j, i], one thread per (c, o, i):
        a warp reads a row of A coalesced and one element of G (broadcast)."""
        nch = (n + chunk - 1) // chunk
        for c, o, i in ti.ndrange(nch, fout, fin + 1):
            lo = c * chunk
            hi = ti.min(lo + chunk, n)
            s = 0.0
            if i < fin:
                for j in range(lo, hi):
                    s += G[j, o] * A[j, i]
                partial[c, o, i] = s
            else:
                for j in range(lo, hi):
                    s += G[j, o]
                pbias[c, o] = s
    return weight_grad


@functools.lru_cache(maxsize=None)
def _k_gpu_grad_input(width: int):
    @ti.kernel
    def grad_input(G0: nd2, params: nd1, n: ti.i32, grad_x: nd2):
        """grad_x (n, 3) += G0 (n, W) W0[:, :3]; W0 (W, 5) at offset 0."""
        for j, c in ti.ndrange(n, 3):
            s = 0.0
            for o in range(width):
                s += G0[j, o] * params[o * NUM_IN + c]
            grad_x[j, c] += s
    return grad_input


# ------------------------------------------------------------------------------------------
# The field
# ------------------------------------------------------------------------------------------

def _round_cap(n: int) -> int:
    return max(_CAP_ROUND, -(-n // _CAP_ROUND) * _CAP_ROUND)


class _Slot:
    """One saved evaluation: hidden activations h_0..h_{L-1} and the 5 input features."""

    def __init__(self, depth: int, width: int, cap: int, feature_major: bool, real):
        self.cap = cap
        shape_h = (width, cap) if feature_major else (cap, width)
        shape_in = (NUM_IN, cap) if feature_major else (cap, NUM_IN)
        self.h = [ti.ndarray(real, shape_h) for _ in range(depth)]
        self.inp = ti.ndarray(real, shape_in)
        self.n = 0


class MLPField(Field):
    """The EulerFlow MLP. ``layout`` "auto" picks the kernel family by the runtime's arch
    ("cpu" on the CPU, "gpu" on CUDA); either family runs on either arch (tests use both)."""

    kind = "mlp"

    def __init__(self, depth: int = 8, width: int = 128, seed: int = 0, layout: str = "auto"):
        if int(depth) < 1 or int(width) < 1:
            raise ValueError(f"MLPField: depth and width must be >= 1, got depth={depth}, width={width}")
        self.depth, self.width, self.seed = int(depth), int(width), int(seed)
        info = runtime.info()
        if layout == "auto":
            layout = "gpu" if info["arch"] == "cuda" else "cpu"
        if layout not in ("cpu", "gpu"):
            raise ValueError(f"MLPField: layout must be 'auto', 'cpu' or 'gpu', not {layout!r}")
        self.layout = layout
        self._fm = layout == "cpu"  # tape feature-major
        self._real = runtime.real()
        self.sizes = layer_sizes(self.depth, self.width)
        self.offsets = layer_offsets(self.depth, self.width)
        P = num_params(self.depth, self.width)
        self.params = ti.ndarray(self._real, (P,))
        self.grads = ti.ndarray(self._real, (P,))
        self.params.from_numpy(init_params(self.depth, self.width, self.seed).astype(runtime.np_real()))
        self.grads.fill(0)
        self._wt = ti.ndarray(self._real, (P,))  # per-layer transposed weights, same offsets
        self._slots: list[_Slot] = []
        self._used = 0
        self._scratch_cap = 0
        self._dummy = ti.ndarray(self._real, (1, 1))
        self._chunk = CPU_DW_CHUNK if self._fm else GPU_DW_CHUNK

    # ---- configuration -----------------------------------------------------------------
    @classmethod
    def from_config(cls, config: dict, seed: int = 0) -> "MLPField":
        if config.get("kind", "mlp") != "mlp":
            raise ValueError(f"MLPField.from_config: kind is {config.get('kind')!r}, expected 'mlp'")
        if list(config.get("inputs", INPUTS)) != INPUTS:
            raise ValueError(f"MLPField.from_config: inputs {config.get('inputs')} are not supported (only {INPUTS})")
        if config.get("activation", "relu") != "relu":
            raise ValueError(f"MLPField.from_config: activation {config.get('activation')!r} is not supported (only 'relu')")
        return cls(depth=int(config.get("depth", 8)), width=int(config.get("width", 128)), seed=seed)

    def config(self) -> dict:
        return {"kind": "mlp", "depth": self.depth, "width": self.width, "inputs": list(INPUTS),
                "activation": "relu"}

    # ---- buffers -------------------------------------------------------------------------
    def _ensure_scratch(self, n: int) -> None:
        if n <= self._scratch_cap:
            return
        cap = _round_cap(n)
        W, real = self.width, self._real
        self._act = [ti.ndarray(real, (cap, W)) for _ in range(2)]  # point-major ping-pong
        self._g = [ti.ndarray(real, (cap, W)) for _ in range(2)]
        self._gT = [ti.ndarray(real, (W, cap)) for _ in range(2)] if self._fm else None
        self._go_T = ti.ndarray(real, (NUM_OUT, cap)) if self._fm else None
        nch = -(-cap // self._chunk)
        self._partial = ti.ndarray(real, (nch, W, W))
        self._pbias = ti.ndarray(real, (nch, W))
        self._scratch_cap = cap

    def _slot_for(self, n: int) -> int:
        h = self._used
        if h == len(self._slots):
            self._slots.append(_Slot(self.depth, self.width, _round_cap(n), self._fm, self._real))
        elif self._slots[h].cap < n:
            self._slots[h] = _Slot(self.depth, self.width, _round_cap(n), self._fm, self._real)
        self._used += 1
        return h

    def reset_tape(self) -> None:
        self._used = 0

    def tape_bytes(self) -> int:
        """Bytes held by the tape's slots (for logs and memory budgets)."""
        per = 4 if runtime.info()["fp"] == 32 else 8
        return sum((self.depth * self.width + NUM_IN) * s.cap * per for s in self._slots)

    # ---- forward -------------------------------------------------------------------------
    @staticmethod
    def _check_points(name: str, a, n: int | None = None) -> int:
        shape = tuple(a.shape)
        if len(shape) != 2 or shape[1] != 3 or (n is not None and shape[0] != n):
            want = f"({n}, 3)" if n is not None else "(N, 3)"
            raise ValueError(f"MLPField: {name} has shape {shape}, expected {want}")
        return shape[0]

    def forward(self, x, t: float, d: float, out, save: bool = True):
        n = self._check_points("x", x)
        self._check_points("out", out, n)
        handle = None
        slot = None
        if save:
            handle = self._slot_for(n)
            slot = self._slots[handle]
            slot.n = n
        if n == 0:
            return handle
        self._ensure_scratch(n)
        W, L = self.width, self.depth
        a = self._act
        tape_in = slot.inp if save else self._dummy
        if self._fm:
            tape_h0 = slot.h[0] if save else self._dummy
            _k_first_layer(W, bool(save), bool(save), True)(
                x, float(t), float(d), self.params, n, a[0], tape_h0, tape_in)
            for k in range(1, L):
                fin, fout = self.sizes[k]
                pb, ob = CPU_FWD_BLOCK[0], _divisor_block(fout, CPU_FWD_BLOCK[1])
                ht = slot.h[k] if save else self._dummy
                _k_cpu_dense(fin, fout, pb, ob, True, bool(save))(
                    a[(k - 1) % 2], self.params, *self.offsets[k], n, a[k % 2], ht)
            fin, fout = self.sizes[L]
            _k_cpu_dense(fin, fout, 4, fout, False, False)(
                a[(L - 1) % 2], self.params, *self.offsets[L], n, out, self._dummy)
        else:
            self._pack_wt()
            # The gpu tape is point-major, so each layer writes straight into its slot.
            prev = slot.h[0] if save else a[0]
            _k_first_layer(W, False, bool(save), False)(
                x, float(t), float(d), self.params, n, prev, self._dummy, tape_in)
            for k in range(1, L):
                fin, fout = self.sizes[k]
                dst = slot.h[k] if save else a[k % 2]
                _k_gpu_dense(fin, fout, True)(prev, self._wt, *self.offsets[k], n, dst)
                prev = dst
            fin, fout = self.sizes[L]
            _k_gpu_dense(fin, fout, False)(prev, self._wt, *self.offsets[L], n, out)
        return handle

    def _pack_wt(self) -> None:
        """Copy each weight block transposed into ``_wt`` (biases are copied as they are)."""
        self._wt.copy_from(self.params)
        for k, (fin, fout) in enumerate(self.sizes):
            _k_pack_transposed(fin, fout)(self.params, self._wt, self.offsets[k][0])

    # ---- backward ------------------------------------------------------------------------
    def backward(self, handle, grad_out, grad_x=None) -> None:
        if handle is None or not (0 <= int(handle) < self._used):
            raise ValueError(f"MLPField.backward: tape handle {handle!r} is not valid "
                             f"({self._used} evaluations saved since reset_tape)")
        slot = self._slots[int(handle)]
        n = slot.n
        self._check_points("grad_out", grad_out, n)
        if grad_x is not None:
            self._check_points("grad_x", grad_x, n)
        if n == 0:
            return
        self._ensure_scratch(n)
        if self._fm:
            self._backward_cpu(slot, n, grad_out, grad_x)
        else:
            self._backward_gpu(slot, n, grad_out, grad_x)

    def _reduce_into_grads(self, k: int, n: int) -> None:
        fin, fout = self.sizes[k]
        nch = -(-n // self._chunk)
        _k_reduce(fin, fout)(self._partial, self._pbias, nch, self.grads, *self.offsets[k])

    def _backward_cpu(self, slot: _Slot, n: int, grad_out, grad_x) -> None:
        L, W = self.depth, self.width
        self._pack_wt()
        qb, rb = CPU_DW_BLOCK
        # Output layer: G_L = grad_out (n, 3); its feature-major copy feeds dW_L.
        _k_transpose3()(grad_out, n, self._go_T)
        g_pm, g_fm = grad_out, self._go_T
        for k in range(L, -1, -1):
            fin, fout = self.sizes[k]
            a_fm = slot.h[k - 1] if k > 0 else slot.inp
            _k_cpu_weight_grad(fin, fout, _divisor_block(fout, qb), _divisor_block(fin, rb), self._chunk)(
                g_fm, a_fm, n, self._partial, self._pbias)
            self._reduce_into_grads(k, n)
            if k == 0:
                break
            pb, ib = CPU_BWD_BLOCK[0], _divisor_block(fin, CPU_BWD_BLOCK[1])
            dst_pm, dst_fm = self._g[k % 2], self._gT[k % 2]
            _k_cpu_back_data(fin, fout, pb, ib)(g_pm, self._wt, self.offsets[k][0], slot.h[k - 1], n,
                                                dst_pm, dst_fm)
            g_pm, g_fm = dst_pm, dst_fm
        if grad_x is not None:
            _k_cpu_grad_input(W)(g_pm, self._wt, n, grad_x)

    def _backward_gpu(self, slot: _Slot, n: int, grad_out, grad_x) -> None:
        L, W = self.depth, self.width
        g = grad_out
        for k in range(L, -1, -1):
            fin, fout = self.sizes[k]
            a = slot.h[k - 1] if k > 0 else slot.inp
            _k_gpu_weight_grad(fin, fout, self._chunk)(g, a, n, self._partial, self._pbias)
            self._reduce_into_grads(k, n)
            if k == 0:
                break
            dst = self._g[k % 2]
            _k_gpu_back_data(fin, fout)(g, self.params, self.offsets[k][0], slot.h[k - 1], n, dst)
            g = dst
        if grad_x is not None:
            _k_gpu_grad_input(W)(g, self.params, n, grad_x)
