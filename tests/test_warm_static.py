"""The warm start (engine/warm_start.py) evaluates its points as a static cloud (their cells found
once, both directions of a frame in one pass): the same regression as evaluating them afresh
every step, to float rounding."""

import numpy as np
import pytest

from taichi_flow.fitting.guides import rigid as rg


@pytest.mark.parametrize("frames", [2, 4])
def test_static_warm_start_is_the_plain_one(frames, monkeypatch, ti32):
    from taichi_flow.engine.fields.grid import GridField
    from taichi_flow.engine.warm_start import regress_on_guide
    from taichi_flow.units import time_feature

    rng = np.random.default_rng(2)
    base = rng.uniform([-2, -2, 0], [2, 2, 0.3], size=(800, 3))
    v = np.array([0.4, -0.2, 0.05])
    P = [base + t * v + rng.normal(0, 0.01, base.shape) for t in range(frames)]
    fw = [np.tile(v, (len(p), 1)) if t < frames - 1 else np.zeros_like(p) for t, p in enumerate(P)]
    bw = [np.tile(-v, (len(p), 1)) if t > 0 else np.zeros_like(p) for t, p in enumerate(P)]
    w = [rng.uniform(0.5, 1.0, len(p)).astype(np.float32) for p in P]
    idx = [np.sort(rng.choice(len(p), 500, replace=False)) for p in P]
    out = {}
    for static in (True, False):
        field = GridField.from_config({"kind": "grid", "cells": [2.0, 1.0, 0.5]}, frames=P)
        forward = GridField.forward_segments

        def plain(self, *a, **kw):
            kw["static"] = static and kw.get("static", False)
            return forward(self, *a, **kw)

        monkeypatch.setattr(GridField, "forward_segments", plain)
        g = rg.Guide(forward=fw, backward=bw, wf=w, wb=w, clusters=[])
        rep = regress_on_guide(field, P, g, indices=idx, lr=8e-5, steps=40, tol=0.0)  # all 40 steps
        monkeypatch.setattr(GridField, "forward_segments", forward)
        assert bool(field._static) == static  # the static path was taken (or not)
        out[static] = (field.params.to_numpy(), rep, field.evaluate(P[0], time_feature(0, frames), +1.0))
    (pa, ra, fa), (pb, rb, fb) = out[True], out[False]
    assert ra["steps"] == rb["steps"] == 40
    np.testing.assert_allclose(ra["cost_last"], rb["cost_last"], rtol=1e-4)
    np.testing.assert_allclose(pa, pb, rtol=1e-3, atol=1e-6 * np.abs(pb).max())
    np.testing.assert_allclose(fa, fb, atol=1e-5 * np.linalg.norm(v))
    assert np.linalg.norm(fa - v, axis=1).mean() < 0.5 * np.linalg.norm(v)  # it regressed
