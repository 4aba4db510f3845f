"""The EulerFlow MLP field in Taichi, with a hand-written backward pass.

f(x, t, d): input [x, y, z, t, d] (5 features), L ReLU layers of width W, a linear output of 3
(docs/objective.md §1): Linear(5, W), ReLU, (L-1) x [Linear(W, W), ReLU], Linear(W, 3).

Parameters: ONE flat vector (P,) in PyTorch ``nn.Sequential`` order: for every Linear layer k,
its weight (out, in) row-major, then its bias (out,). ``params_from_torch_state`` maps a state
dict (``net.{2k}.weight`` / ``net.{2k}.bias``) onto it. P = 5W + W + (L-1)(W² + W) + 3W + 3
(116,739 for L = 8, W = 128).

Two kernel families compute the same maths with layouts suited to each processor; both keep
the tape's activations point-major (N, W), written by the forward's own kernels (no copies):

* ``cpu`` (register-blocked dot products, which LLVM vectorises along the contiguous reduction
  axis; a thread owns a few points x a few outputs). The forward is ONE launch: a thread takes
  a block of points through every layer (activations stay in L1/L2, the tape is the ping-pong).
  The backward data pass reads W^T rows (packed by the forward, once per evaluation) and writes
  G_{k-1} point-major plus the feature-major copies G_{k-1}^T and h_{k-1}^T that the weight
  gradient dW = G^T A (a dot product along points) reads, so no layer needs a transpose.
  Launches: forward 2 (pack + forward), backward 3 per layer + 3.
* ``gpu`` (one thread per output element, coalesced over the output index): the forward reads
  the packed W^T (in, out), the data pass reads W (out, in), dW reads G and H point-major.

Parameter gradients are reductions over points, done WITHOUT atomics: points are cut into
chunks, one thread owns a block of weights for one chunk and writes a partial sum, and a
reduce kernel (one thread per weight) adds the partials into ``grads`` (on the cpu it also sums
the bias gradient along the contiguous rows of G^T).

The backward uses the W^T packed by the latest forward (the optimiser changes the weights only
after all backwards of a step); ``load_params`` marks it stale, and a backward repacks then.

Tape memory: each saved evaluation keeps the L post-ReLU activations and the 5 input features,
(L*W + 5) * N reals: 4.1 KiB per point for L = 8, W = 128 in float32 (6,000 points: 25 MiB;
30,000 points: 123 MiB; 50,000 points: 205 MiB). Slots are reused after ``reset_tape`` and
grow to the largest N they have seen (rounded up to 1,024 points). An optimiser step of 20
saved evaluations holds 20x that: 0.5 GiB at 6,000 points per frame, 4 GiB at 50,000 (GPU).
Scratch (per field, not per evaluation): on the cpu 2 (N, W) and 3 (W, N) buffers for the
backward and a (2, N, W) forward ping-pong for untaped evaluations; on the gpu 4 (N, W); and
the dW partial sums.
"""

import functools
import math

import numpy as np
import taichi as ti

from taichi_flow.engine import kernels, launch, runtime
from taichi_flow.engine.fields.base import Field

INPUTS = ["x", "y", "z", "t", "d"]
NUM_IN = 5
NUM_OUT = 3

# Register blocks of the cpu family (points x outputs per thread): the best of a sweep on the
# development CPU (benchmarks/bench_field.py); larger blocks spill, smaller ones reload operands.
# The layers are dot products over contiguous rows, the form Taichi 1.7 / LLVM 15 vectorises with
# contiguous 256-bit loads; the outer-product, packed-vector and axpy forms end in gathers or in
# no vectorisation at all. Taichi 1.7.4 emits no fused multiply-adds on the CPU
# (benchmarks/jit_fma_check.py), which bounds these products below BLAS speed. The forms tried,
# the sweep and the figures: docs/history.md, "Notes moved out of the code".
CPU_FWD_BLOCK = (4, 4)
CPU_BWD_BLOCK = (4, 4)
CPU_DW_BLOCK = (4, 4)  # outputs x inputs per thread in dW
CPU_FWD_POINTS = 16  # points a thread takes through all layers in the one-launch forward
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
            raise ValueError(
                f"torch state: layer net.{k} has weight {w.shape} and bias {b.shape}, "
                f"expected ({'out'}, {prev_out}) and (out,)"
            )
        parts += [w.ravel(), b]
        prev_out = w.shape[0]
    if prev_out != NUM_OUT:
        raise ValueError(f"torch state: the last layer has {prev_out} outputs, expected {NUM_OUT}")
    return np.concatenate(parts)


# ------------------------------------------------------------------------------------------
# Kernels shared by both families
# ------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=None)
def _k_pack_transposed(depth: int, width: int):
    sizes, offsets = layer_sizes(depth, width), layer_offsets(depth, width)

    @launch.fast
    @ti.kernel
    def pack(params: nd1, wt: nd1):
        """wt = params with every layer's weight W (out, in) transposed to (in, out), biases
        as they are: one launch for the whole network."""
        for k in ti.static(range(depth + 1)):
            fin, fout = ti.static(sizes[k])
            w_off, b_off = ti.static(offsets[k])
            for o, i in ti.ndrange(fout, fin + 1):
                if i < fin:
                    wt[w_off + i * fout + o] = params[w_off + o * fin + i]
                else:
                    wt[b_off + o] = params[b_off + o]

    return pack


@functools.lru_cache(maxsize=None)
def _k_reduce(fin: int, fout: int):
    @launch.fast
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
def _k_first_layer(width: int, save_in: bool):
    @launch.fast
    @ti.kernel
    def first(x: nd2, t: float, d: float, wt: nd1, n: ti.i32, out: nd2, tape_in: nd2):
        """out (n, W) = relu(W0 [x, y, z, t, d] + b0) with x (n, 3), a thread per (point,
        output) (coalesced on a GPU); wt holds W0^T (5, W) at offset 0 (contiguous over
        outputs) and b0 after it. When saving, tape_in (n, 5) keeps the input features."""
        b_off = NUM_IN * width
        for j, o in ti.ndrange(n, width):
            v = (
                wt[b_off + o]
                + wt[o] * x[j, 0]
                + wt[width + o] * x[j, 1]
                + wt[2 * width + o] * x[j, 2]
                + wt[3 * width + o] * t
                + wt[4 * width + o] * d
            )
            out[j, o] = ti.max(v, 0.0)
        if ti.static(save_in):
            for j in range(n):
                feats = ti.Vector([x[j, 0], x[j, 1], x[j, 2], t, d])
                for c in ti.static(range(NUM_IN)):
                    tape_in[j, c] = feats[c]

    return first


@functools.lru_cache(maxsize=None)
def _k_transpose(cols: int, tn: int, tc: int):
    @launch.fast
    @ti.kernel
    def transpose(src: nd2, n: ti.i32, dst: nd2):
        """dst (cols, n) = src (n, cols)^T in blocks of tn points x tc columns held in
        registers, so that reads and writes both come in runs of whole 32-64 byte pieces."""
        ntile = (n + tn - 1) // tn
        for tb, cb in ti.ndrange(ntile, cols // tc):
            n0 = tb * tn
            c0 = cb * tc
            m = ti.Matrix.zero(float, tn, tc)
            for p in ti.static(range(tn)):
                r = ti.min(n0 + p, n - 1)
                for q in ti.static(range(tc)):
                    m[p, q] = src[r, c0 + q]
            for q in ti.static(range(tc)):
                for p in ti.static(range(tn)):
                    if n0 + p < n:
                        dst[c0 + q, n0 + p] = m[p, q]

    return transpose


def _transpose(src, n: int, cols: int, dst) -> None:
    """dst (cols, n) = src (n, cols)^T."""
    tn, tc = (8, 8) if cols % 8 == 0 else (16, 1)  # 8 x 8 measured fastest; 3 / 5 columns: 16 x 1
    _k_transpose(cols, tn, tc)(src, n, dst)


# ------------------------------------------------------------------------------------------
# cpu family: register-blocked dot products
# ------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=None)
def _k_cpu_forward(depth: int, width: int, pb: int, ob: int, bp: int, save: bool):
    """The whole cpu forward in ONE launch: a thread takes ``bp`` points through every layer,
    so its activations stay in L1/L2 between layers and the weights stay in L2."""
    if bp % pb:
        raise ValueError(f"mlp: CPU_FWD_POINTS ({bp}) must be a multiple of the forward block's points ({pb})")
    sizes, offsets = layer_sizes(depth, width), layer_offsets(depth, width)
    blocks = [(pb, _divisor_block(fout, ob)) for _, fout in sizes]

    @launch.fast
    @ti.kernel
    def forward(x: nd2, t: float, d: float, wt: nd1, params: nd1, n: ti.i32, H: nd3, tape_in: nd2, out: nd2):
        """out (n, 3) = f(x (n, 3), t, d). H (depth, cap, W) receives every hidden layer's
        activations (the tape) when ``save``, else it is a (2, cap, W) ping-pong scratch;
        tape_in (cap, 5) the input features when saving. wt holds W0^T (5, W) at offset 0
        and b0 after it; the other layers read W (out, in) rows from params (dot products
        along inputs, which LLVM vectorises)."""
        nblk = (n + bp - 1) // bp
        # Taichi's CPU backend cuts a parallel loop into tasks of >= 512 iterations (its
        # adaptive block size; ti.loop_config(block_dim=...) does not lower it): with one
        # iteration per point block, 6,000 points made ONE task, run on one core. So each
        # block gets kernels.CPU_TASK_ITEMS iterations of which only the first works: one task per
        # block, handed out dynamically to the threads.
        for blk, lane in ti.ndrange(nblk, kernels.CPU_TASK_ITEMS):
            if lane != 0:
                continue
            j0 = blk * bp
            b_off0 = NUM_IN * width
            for jj in range(bp):
                j = j0 + jj
                if j < n:
                    f0, f1, f2 = x[j, 0], x[j, 1], x[j, 2]
                    for o in range(width):
                        v = (
                            wt[b_off0 + o]
                            + wt[o] * f0
                            + wt[width + o] * f1
                            + wt[2 * width + o] * f2
                            + wt[3 * width + o] * t
                            + wt[4 * width + o] * d
                        )
                        H[0, j, o] = ti.max(v, 0.0)
                    if ti.static(save):
                        tape_in[j, 0] = f0
                        tape_in[j, 1] = f1
                        tape_in[j, 2] = f2
                        tape_in[j, 3] = t
                        tape_in[j, 4] = d
            for k in ti.static(range(1, depth + 1)):
                fin, fout = ti.static(sizes[k])
                w_off, b_off = ti.static(offsets[k])
                kb, qb = ti.static(blocks[k])
                src = ti.static(k - 1 if save else (k - 1) % 2)
                dst = ti.static(k if save else k % 2)
                for pi, oi in ti.ndrange(bp // kb, fout // qb):
                    n0 = j0 + pi * kb
                    o0 = oi * qb
                    acc = ti.Matrix.zero(float, kb, qb)
                    for i in range(fin):
                        for p in ti.static(range(kb)):
                            xv = H[src, ti.min(n0 + p, n - 1), i]
                            for q in ti.static(range(qb)):
                                acc[p, q] += xv * params[w_off + (o0 + q) * fin + i]
                    for p in ti.static(range(kb)):
                        if n0 + p < n:
                            for q in ti.static(range(qb)):
                                v = acc[p, q] + params[b_off + o0 + q]
                                if ti.static(k < depth):
                                    H[dst, n0 + p, o0 + q] = ti.max(v, 0.0)
                                else:
                                    out[n0 + p, o0 + q] = v

    return forward


@functools.lru_cache(maxsize=None)
def _k_cpu_back_data(fin: int, fout: int, pb: int, ib: int):
    nib = fin // ib

    @launch.fast
    @ti.kernel
    def back_data(G: nd2, wt: nd1, w_off: ti.i32, H: nd3, lp: ti.i32, n: ti.i32, Gp: nd2, GpT: nd2, HprevT: nd2):
        """Gp (n, in) = (G (n, out) W) * [h_prev > 0] with h_prev = H[lp] (n, in) the previous
        layer's saved activation; wt holds W^T (in, out), so the loop over outputs is contiguous.
        Also writes the feature-major copies the weight gradients read: GpT (in, n) = Gp^T
        and HprevT (in, n) = Hprev^T (it reads those elements for the mask anyway; this
        replaces two transposes per layer)."""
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
                        hv = H[lp, n0 + p, i0 + r]
                        v = acc[p, r] if hv > 0 else 0.0
                        Gp[n0 + p, i0 + r] = v
                        GpT[i0 + r, n0 + p] = v
                        HprevT[i0 + r, n0 + p] = hv

    return back_data


@functools.lru_cache(maxsize=None)
def _k_cpu_weight_grad(fin: int, fout: int, qb: int, rb: int, chunk: int):
    nqb, nrb = fout // qb, fin // rb

    @launch.fast
    @ti.kernel
    def weight_grad(GT: nd2, AT: nd2, n: ti.i32, partial: nd3):
        """partial[c] (out, in) = sum over chunk c of G^T A, with GT (out, n) and AT (in, n)
        feature-major: dot products along points (the bias gradient is summed by the reduce)."""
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

    return weight_grad


@functools.lru_cache(maxsize=None)
def _k_cpu_reduce(fin: int, fout: int):
    @launch.fast
    @ti.kernel
    def reduce(partial: nd3, nch: ti.i32, GT: nd2, n: ti.i32, grads: nd1, w_off: ti.i32, b_off: ti.i32):
        """grads[W] += sum_c partial[c] (out, in); grads[b] += sum_j GT[o, j] (a contiguous row).
        One thread per parameter: no atomics."""
        for o, i in ti.ndrange(fout, fin + 1):
            s = 0.0
            if i < fin:
                for c in range(nch):
                    s += partial[c, o, i]
                grads[w_off + o * fin + i] += s
            else:
                for j in range(n):
                    s += GT[o, j]
                grads[b_off + o] += s

    return reduce


@functools.lru_cache(maxsize=None)
def _k_cpu_grad_input(width: int):
    @launch.fast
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
    @launch.fast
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
    @launch.fast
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
    @launch.fast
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
    @launch.fast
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
    """One saved evaluation: hidden activations h_0..h_{L-1} and the 5 input features (cap, 5),
    point-major (the forward's kernels write them contiguously). The cpu family keeps the
    activations in one (L, cap, W) array ``H`` (its forward is one kernel), the gpu family
    in L arrays ``h[k]`` (cap, W)."""

    def __init__(self, depth: int, width: int, cap: int, real, stacked: bool):
        self.cap = cap
        if stacked:
            self.H = ti.ndarray(real, (depth, cap, width))
        else:
            self.h = [ti.ndarray(real, (cap, width)) for _ in range(depth)]
        self.inp = ti.ndarray(real, (cap, NUM_IN))
        self.n = 0


class MLPField(Field):
    """The EulerFlow MLP. ``layout`` "auto" picks the kernel family by ``runtime.gpu_paths()``
    ("gpu" on CUDA or with ``paths="gpu"``, else "cpu"); either family runs on either arch
    (tests use both)."""

    kind = "mlp"

    def __init__(self, depth: int = 8, width: int = 128, seed: int = 0, layout: str = "auto"):
        if int(depth) < 1 or int(width) < 1:
            raise ValueError(f"MLPField: depth and width must be >= 1, got depth={depth}, width={width}")
        self.depth, self.width, self.seed = int(depth), int(width), int(seed)
        runtime.info()  # the runtime must be initialised first (raises otherwise)
        if layout == "auto":
            layout = "gpu" if runtime.gpu_paths() else "cpu"
        if layout not in ("cpu", "gpu"):
            raise ValueError(f"MLPField: layout must be 'auto', 'cpu' or 'gpu', not {layout!r}")
        self.layout = layout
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
        self._scratch_cap = self._bwd_cap = 0
        self._dummy = ti.ndarray(self._real, (1, 1))
        self._chunk = CPU_DW_CHUNK if layout == "cpu" else GPU_DW_CHUNK
        self._wt_stale = True

    # ---- configuration -----------------------------------------------------------------
    @classmethod
    def from_config(cls, config: dict, seed: int = 0) -> "MLPField":
        if config.get("kind", "mlp") != "mlp":
            raise ValueError(f"MLPField.from_config: kind is {config.get('kind')!r}, expected 'mlp'")
        if list(config.get("inputs", INPUTS)) != INPUTS:
            raise ValueError(f"MLPField.from_config: inputs {config.get('inputs')} are not supported (only {INPUTS})")
        if config.get("activation", "relu") != "relu":
            raise ValueError(
                f"MLPField.from_config: activation {config.get('activation')!r} is not supported (only 'relu')"
            )
        return cls(depth=int(config.get("depth", 8)), width=int(config.get("width", 128)), seed=seed)

    def config(self) -> dict:
        return {"kind": "mlp", "depth": self.depth, "width": self.width, "inputs": list(INPUTS), "activation": "relu"}

    # ---- buffers -------------------------------------------------------------------------
    def _ensure_scratch(self, n: int, backward: bool) -> None:
        """Grow the scratch buffers to n points: the forward's two (n, W) ping-pong buffers,
        and for the backward two (n, W) gradient buffers, on the cpu their two (W, n)
        feature-major copies and one of the layer input, and the dW partial sums."""
        cap = _round_cap(n)
        W, real = self.width, self._real
        if n > self._scratch_cap:
            if self.layout == "cpu":
                self._act3 = ti.ndarray(real, (2, cap, W))
            else:
                self._act = [ti.ndarray(real, (cap, W)) for _ in range(2)]
            self._scratch_cap = cap
        if backward and n > self._bwd_cap:
            self._g = [ti.ndarray(real, (cap, W)) for _ in range(2)]
            if self.layout == "cpu":
                self._gT = [ti.ndarray(real, (W, cap)) for _ in range(2)]
                self._aT = ti.ndarray(real, (W, cap))
            nch = -(-cap // self._chunk)
            self._partial = ti.ndarray(real, (nch, W, W))
            if self.layout == "gpu":
                self._pbias = ti.ndarray(real, (nch, W))
            self._bwd_cap = cap

    def _slot_for(self, n: int) -> int:
        h = self._used
        if h == len(self._slots):
            self._slots.append(_Slot(self.depth, self.width, _round_cap(n), self._real, self.layout == "cpu"))
        elif self._slots[h].cap < n:
            self._slots[h] = _Slot(self.depth, self.width, _round_cap(n), self._real, self.layout == "cpu")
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

    def forward(self, x, t: float, d: float, out, save: bool = True, warped=None):
        handle = self._forward(x, t, d, out, save)
        if warped is not None:
            self._check_points("warped", warped, int(x.shape[0]))
            kernels.add_to(warped, x, out)
        return handle

    def _forward(self, x, t: float, d: float, out, save: bool):
        n = self._check_points("x", x)
        self._check_points("out", out, n)
        handle = slot = None
        if save:
            handle = self._slot_for(n)
            slot = self._slots[handle]
            slot.n = n
        if n == 0:
            return handle
        self._pack_wt()  # layer 0 (both families), the gpu forward and the cpu backward read W^T
        W, L = self.width, self.depth
        if not save:
            self._ensure_scratch(n, backward=False)
        if self.layout == "cpu":
            _k_cpu_forward(L, W, CPU_FWD_BLOCK[0], CPU_FWD_BLOCK[1], CPU_FWD_POINTS, bool(save))(
                x,
                float(t),
                float(d),
                self._wt,
                self.params,
                n,
                slot.H if save else self._act3,
                slot.inp if save else self._dummy,
                out,
            )
            return handle
        # Each hidden layer writes straight into its tape slot when saving (no copies).
        h = [slot.h[k] if save else self._act[k % 2] for k in range(L)]
        _k_first_layer(W, bool(save))(x, float(t), float(d), self._wt, n, h[0], slot.inp if save else self._dummy)
        for k in range(1, L + 1):
            fin, fout = self.sizes[k]
            _k_gpu_dense(fin, fout, k < L)(h[k - 1], self._wt, *self.offsets[k], n, h[k] if k < L else out)
        return handle

    def _pack_wt(self) -> None:
        """Copy each weight block transposed into ``_wt`` (biases are copied as they are).
        Done by every forward: the backward of a tape then uses the weights of the latest
        forward (the optimiser changes them only after all backwards of a step);
        ``load_params`` marks them stale, so a backward after it repacks."""
        _k_pack_transposed(self.depth, self.width)(self.params, self._wt)
        self._wt_stale = False

    def load_params(self, params: np.ndarray) -> None:
        super().load_params(params)
        self._wt_stale = True

    # ---- backward ------------------------------------------------------------------------
    def backward(self, handle, grad_out, grad_x=None, through: bool = False) -> None:
        self._backward(handle, grad_out, grad_x)
        if through and grad_x is not None:
            kernels.add_into(grad_x, grad_out)

    def _backward(self, handle, grad_out, grad_x) -> None:
        if handle is None or not (0 <= int(handle) < self._used):
            raise ValueError(
                f"MLPField.backward: tape handle {handle!r} is not valid "
                f"({self._used} evaluations saved since reset_tape)"
            )
        slot = self._slots[int(handle)]
        n = slot.n
        self._check_points("grad_out", grad_out, n)
        if grad_x is not None:
            self._check_points("grad_x", grad_x, n)
        if n == 0:
            return
        self._ensure_scratch(n, backward=True)
        if self._wt_stale:
            self._pack_wt()
        if self.layout == "cpu":
            self._backward_cpu(slot, n, grad_out, grad_x)
            return
        L, W = self.depth, self.width
        g = grad_out  # G_k (n, out_k), point-major; G_L = grad_out
        nch = -(-n // self._chunk)
        for k in range(L, -1, -1):
            fin, fout = self.sizes[k]
            a = slot.h[k - 1] if k > 0 else slot.inp  # this layer's input (n, in)
            _k_gpu_weight_grad(fin, fout, self._chunk)(g, a, n, self._partial, self._pbias)
            _k_reduce(fin, fout)(self._partial, self._pbias, nch, self.grads, *self.offsets[k])
            if k == 0:
                break
            dst = self._g[k % 2]
            _k_gpu_back_data(fin, fout)(g, self.params, self.offsets[k][0], a, n, dst)
            g = dst
        if grad_x is not None:
            _k_gpu_grad_input(W)(g, self.params, n, grad_x)

    def _backward_cpu(self, slot, n: int, grad_out, grad_x) -> None:
        """G_k point-major (the data pass reads rows) and feature-major (dW = G^T A is a dot
        product along points). The data pass of layer k runs before its dW: it writes G_{k-1}
        in both layouts and A_k^T = h_{k-1}^T, so only grad_out (3 columns) and the input
        features (5) are transposed by themselves."""
        L, W = self.depth, self.width
        g, gT = grad_out, self._gT[0]
        _transpose(grad_out, n, NUM_OUT, gT)
        nch = -(-n // self._chunk)
        for k in range(L, -1, -1):
            fin, fout = self.sizes[k]
            if k > 0:
                dst, dstT = self._g[k % 2], self._gT[(L - k + 1) % 2]
                pb, ib = CPU_BWD_BLOCK[0], _divisor_block(fin, CPU_BWD_BLOCK[1])
                _k_cpu_back_data(fin, fout, pb, ib)(
                    g, self._wt, self.offsets[k][0], slot.H, k - 1, n, dst, dstT, self._aT
                )
            else:
                _transpose(slot.inp, n, NUM_IN, self._aT)
            qb, rb = _divisor_block(fout, CPU_DW_BLOCK[0]), _divisor_block(fin, CPU_DW_BLOCK[1])
            _k_cpu_weight_grad(fin, fout, qb, rb, self._chunk)(gT, self._aT, n, self._partial)
            _k_cpu_reduce(fin, fout)(self._partial, nch, gT, n, self.grads, *self.offsets[k])
            if k > 0:
                g, gT = dst, dstT
        if grad_x is not None:
            _k_cpu_grad_input(W)(g, self._wt, n, grad_x)
