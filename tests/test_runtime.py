"""runtime.init: the CPU pool's workers pinned one per core, checked from the outside (the
threads' CPU affinity as the OS reports it)."""

import os
import threading

import pytest


def _single_core_threads():
    """{thread id: its one allowed CPU} for this process's threads pinned to a single CPU."""
    out = {}
    for t in os.listdir("/proc/self/task"):
        try:
            cpus = os.sched_getaffinity(int(t))
        except OSError:
            continue
        if len(cpus) == 1:
            out[int(t)] = next(iter(cpus))
    return out


@pytest.mark.skipif(
    not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2,
    reason="needs Linux and at least 2 allowed CPUs",
)
def test_cpu_workers_are_pinned_one_per_core():
    from taichi_flow.engine import runtime

    info = runtime.init(arch="cpu", fp=32, threads=2, pin_threads=True)
    assert info["pinned"] is True and info["cpu_threads"] == 2
    pinned = _single_core_threads()
    pinned.pop(threading.get_native_id(), None)  # the main thread is never pinned by init
    assert len(pinned) == 2, pinned
    assert len(set(pinned.values())) == 2  # two different cores
    assert len(os.sched_getaffinity(0)) >= 2  # the main thread keeps every CPU
    # and a run without pinning pins nothing
    info = runtime.init(arch="cpu", fp=32, threads=2, pin_threads=False)
    assert info["pinned"] is False
    new = {t for t in _single_core_threads() if t not in pinned}
    assert not new
