"""The non-rigid guide's normal equations solved with a symmetric ordering (nonrigid.PERMC_SPEC)
give the guide that SuperLU's default column ordering gives, to float rounding."""

import numpy as np

from taichi_flow.fitting.guides import nonrigid as ng
from tests.test_nonrigid_guide import SCALE, ds


def test_symmetric_ordering_gives_the_same_guide(monkeypatch):
    sc = ds.make("sheet", T=2, n=2000, seed=21, motion=0.08)
    frames = [p * SCALE for p in sc["frames"]]
    o = ng.options_for(frames, "tabletop", SCALE)
    a = ng.nonrigid_guide(frames, o)
    monkeypatch.setattr(ng, "PERMC_SPEC", "COLAMD")  # SuperLU's default
    b = ng.nonrigid_guide(frames, o)
    for x, y in zip(a.forward + a.backward, b.forward + b.backward):
        np.testing.assert_allclose(x, y, atol=1e-6 * SCALE)
    for x, y in zip(a.wf + a.wb, b.wf + b.wb):
        assert np.mean(x != y) < 1e-3  # a weight's threshold test may flip at rounding
    assert np.abs(a.forward[0]).max() > 0.01 * SCALE  # it moved
