"""Kernel launches without Taichi's per-call Python argument handling.

Taichi 1.7's ``Kernel.__call__`` derives the kernel's template instance from every argument
again on every call (a type inspection per argument), then sets each argument through a chain
of ``isinstance`` tests: a cost per argument that adds up to a noticeable part of a grid step
on the CPU (benchmarks/launch_overhead.py; the figures: BENCHMARKS.md, "Step cost: the parts").
So ``fast`` wraps the kernels an optimiser step launches (the fields' forward and backward,
the grid's fold and priors, the objective's terms, Adam and its norm, the Chamfer batch);
kernels launched once per fit or on a rare path (grid builds, snapshots, the divergence
restore) go through Taichi's own launch.

``fast(kernel)`` wraps a ``@ti.kernel`` whose arguments are ndarrays, Python ints and floats
for ``ti.i32``-like and real scalars, and hashable ``ti.template()`` values. Its first call with
given template values and ndarray dtypes / dimensions goes through Taichi's own path (which
compiles, checks every argument and raises Taichi's errors); the compiled kernel is then kept
under that signature, and later calls with the same signature make a launch context, set the
arguments straight into it and launch: exactly what Taichi's ``launch_kernel`` does for these
argument kinds, without the per-argument dispatch. Anything else (keyword arguments, another
argument kind, an ndarray with a gradient, a Taichi autodiff tape or forward-mode scope) takes
Taichi's path, and so does the first call after a Taichi reset (which recompiles). ``TAICHI_FLOW_FAST_LAUNCH=0`` turns it off.

On CUDA the fast path steps aside (every call through Taichi) unless env
TAICHI_FLOW_FAST_LAUNCH_CUDA=1. What it sets is what Taichi's ``launch_kernel`` sets for these
kinds on any arch (an ndarray's device allocation, a float, a signed int; Taichi's CUDA launch
then resolves the allocation to a device pointer in C++, and copies only external NumPy/torch
arrays between host and device, which the fast path never takes): tests/test_launch.py and
tests/test_gpu_paths.py check the calls against Taichi's own path on the CPU, but a CUDA run
has not shown it yet, so ``benchmarks/device_check.py`` runs the GPU tests both ways first.

It uses internals of Taichi 1.7 (``Kernel.ensure_compiled``, ``compiled_kernels``,
``make_launch_context``, ``Program.compile_kernel`` / ``launch_kernel``) and switches itself off
(every call through Taichi) under any other Taichi version, or when a part is missing.
"""

import os

import taichi as ti

try:  # the internals used here, as in Taichi 1.7.x
    from taichi.lang import impl as _impl
    from taichi.lang._ndarray import Ndarray as _Ndarray
    from taichi.lang.kernel_impl import Kernel as _Kernel
    from taichi.types import ndarray_type as _ndarray_type, primitive_types as _prim

    _OK = ti.__version__[:2] == (1, 7) and all(hasattr(_Kernel, a) for a in ("ensure_compiled", "construct_kernel_ret"))
except Exception:  # pragma: no cover - another Taichi
    _OK = False


def enabled() -> bool:
    return _OK and os.environ.get("TAICHI_FLOW_FAST_LAUNCH", "1") != "0"


def enabled_on(arch) -> bool:
    """Whether the fast path runs on Taichi ``arch`` (a ``ti.cpu``-like value): off on CUDA
    unless TAICHI_FLOW_FAST_LAUNCH_CUDA=1 (module docstring)."""
    if not enabled():
        return False
    return arch != ti.cuda or os.environ.get("TAICHI_FLOW_FAST_LAUNCH_CUDA", "0") == "1"


_T, _N, _F, _I = 0, 1, 2, 3  # argument kinds: template, ndarray, real scalar, signed integer scalar


def set_args(ctx, kinds, args) -> None:
    """Set ``args`` (of ``kinds``) into the launch context ``ctx`` as Taichi 1.7's
    ``Kernel.launch_kernel`` does for them: templates take no slot; slots count from 0."""
    slot = 0
    for k, a in zip(kinds, args):
        if k == _N:
            ctx.set_arg_ndarray((slot,), a.arr)
        elif k == _F:
            ctx.set_arg_float((slot,), float(a))
        elif k == _I:
            ctx.set_arg_int((slot,), a)
        else:
            continue
        slot += 1


def _kinds(prim):
    """Per argument its kind, or None when the kernel has an argument of another kind."""
    out = []
    for a in prim.arguments:
        ann = a.annotation
        if isinstance(ann, ti.template) or ann is ti.template:
            out.append(_T)
        elif isinstance(ann, _ndarray_type.NdarrayType):
            out.append(_N)
        elif id(ann) in _prim.real_type_ids:
            out.append(_F)
        elif id(ann) in _prim.integer_type_ids and ann in (ti.i8, ti.i16, ti.i32, ti.i64):
            out.append(_I)
        else:
            return None
    return out


class FastKernel:
    """A ``@ti.kernel`` called through the fast path (see the module). Call it as the kernel."""

    def __init__(self, kern):
        self.kernel = kern
        self.__name__ = getattr(kern, "__name__", "kernel")
        self.__doc__ = getattr(kern, "__doc__", None)
        self._prim = getattr(kern, "_primal", None)
        self._kinds = _kinds(self._prim) if self._prim is not None and _OK else None
        self._cache: dict = {}  # signature -> (Taichi's key of the compiled instance, the compiled kernel)
        self._compiled = None  # the kernel's dict of compiled instances the cache belongs to
        self._aside = True  # Taichi's path for every call (the arch of the cache's runtime: enabled_on)
        self.fast_calls = 0  # launches that took the fast path (tests read it)

    def __getattr__(self, name):  # the kernel's own attributes (grad, _primal, ...)
        return getattr(self.__dict__["kernel"], name)

    def _signature(self, args):
        key = []
        for k, a in zip(self._kinds, args):
            if k == _T:
                key.append(a)
            elif k == _N:
                if not isinstance(a, _Ndarray) or a.grad is not None:
                    return None
                key.append((a.dtype, len(a.shape)))
            elif k == _I:
                if type(a) is not int:
                    return None
            elif type(a) is not float and type(a) is not int:
                return None
        return tuple(key)

    def __call__(self, *args, **kwargs):
        kinds = self._kinds
        if kwargs or kinds is None or len(args) != len(kinds) or not enabled():
            return self.kernel(*args, **kwargs)
        rt = _impl.get_runtime()
        if rt.target_tape is not None or rt.fwd_mode_manager is not None or rt.prog is None:
            return self.kernel(*args)
        try:
            sig = self._signature(args)
            hash(sig)
        except TypeError:  # an unhashable template value
            sig = None
        if sig is None:
            return self.kernel(*args)
        compiled = self._prim.compiled_kernels
        entry = self._cache.get(sig)
        # a Taichi reset (ti.reset / another ti.init) gives the kernel a new, empty dict of compiled
        # instances, and clearing the compiled functions empties it: the entry is stale then, and
        # so it is when Taichi's own path has compiled that instance again (another object under
        # the same key: a launch context of the old one sets arguments the new one may not have)
        if entry is None or compiled.get(entry[0]) is not entry[1] or self._compiled is not compiled:
            if self._compiled is not compiled:  # a new runtime (first call, or after a reset)
                self._cache.clear()
                self._compiled = compiled
                self._aside = not enabled_on(_impl.current_cfg().arch)
            ret = self.kernel(*args)  # Taichi's path: compiles and checks every argument
            key = self._prim.ensure_compiled(*args)
            self._cache[sig] = (key, compiled[key])
            return ret
        if self._aside:
            return self.kernel(*args)
        ctx = entry[1].make_launch_context()
        set_args(ctx, kinds, args)
        prog = rt.prog
        prog.launch_kernel(prog.compile_kernel(prog.config(), prog.get_device_caps(), entry[1]), ctx)
        self.fast_calls += 1
        ret_dt = self._prim.return_type
        if ret_dt is None and not self._prim.has_print:
            return None
        rt.sync()
        if ret_dt is None:
            return None
        ret = [self._prim.construct_kernel_ret(ctx, t, (i,)) for i, t in enumerate(ret_dt)]
        return ret[0] if len(ret) == 1 else ret


def fast(kern) -> FastKernel:
    """``kern`` (a ``@ti.kernel``) launched through the fast path; use as a decorator above
    ``@ti.kernel`` or on a kernel a factory returns."""
    return kern if isinstance(kern, FastKernel) else FastKernel(kern)
