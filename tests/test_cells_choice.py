"""The objective's Chamfer cells per radius, chosen from the clouds' density
(chamfer.cells_per_radius_for): 2-3 for LiDAR-dense clouds, 1 for a tabletop frame, and the
objective's cost and gradient the same either way (the search is exact at any cell size)."""

import numpy as np
import pytest

from taichi_flow.engine import chamfer
from taichi_flow.engine.chamfer import DENSE_CELL, MAX_CELLS_PER_RADIUS, cells_per_radius_for


def occupancy(p, r):
    """The point-weighted mean number of points in a point's cell of side r, counted by a
    dictionary (not np.unique: an independent count)."""
    counts = {}
    keys = [tuple(k) for k in np.floor(p / r).astype(np.int64)]
    for k in keys:
        counts[k] = counts.get(k, 0) + 1
    return sum(counts[k] for k in keys) / len(keys)


def plane(n, size, rng):
    """n points on a size x size m plane (a LiDAR sweep's ground), a little range noise."""
    xy = rng.uniform(0, size, (n, 2))
    return np.column_stack([xy, 0.7 + rng.normal(0, 0.02, n)])


def expected(occ):
    """The rule stated once more: the least s with occ / s^2 <= DENSE_CELL, at most the cap."""
    s = 1
    while s < MAX_CELLS_PER_RADIUS and occ / s**2 > DENSE_CELL:
        s += 1
    return s


def test_dense_and_sparse_clouds():
    rng = np.random.default_rng(0)
    r = 1.41
    sparse = plane(2000, 20.0, rng)  # ~10 points in a 1.41 m cell
    dense = plane(40000, 20.0, rng)  # ~200
    denser = plane(160000, 20.0, rng)  # ~800
    occ = [occupancy(c, r) for c in (sparse, dense, denser)]
    assert occ[0] < DENSE_CELL < occ[1] < 4 * DENSE_CELL < occ[2]
    assert [expected(o) for o in occ] == [1, 2, 3]
    assert cells_per_radius_for([sparse], r * r) == 1
    assert cells_per_radius_for([sparse, dense], r * r) == 2  # the largest cloud decides
    assert cells_per_radius_for([denser, sparse], r * r) == 3
    assert cells_per_radius_for([denser], r * r, most=2) == 2  # the cap
    # a smaller radius makes the same cloud sparse at it
    small = 0.3
    assert occupancy(dense, small) < DENSE_CELL
    assert cells_per_radius_for([dense], small * small) == 1


def test_empty_and_non_finite():
    assert cells_per_radius_for([], 2.0) == 1
    assert cells_per_radius_for([np.zeros((0, 3))], 2.0) == 1
    assert cells_per_radius_for([np.full((5, 3), np.nan)], 2.0) == 1


@pytest.mark.parametrize("forced", [1, 2])
def test_objective_cost_and_gradient_do_not_depend_on_the_cells(ti64, forced, monkeypatch):
    """A dense LiDAR-like pair (the choice: 2) fitted one step with the choice and with cells
    per radius forced to 1 and 2: the same cost and parameter gradient, to rounding."""
    from taichi_flow.engine import objective as objective_mod
    from taichi_flow.engine.fields import make_field
    from taichi_flow.engine.objective import Objective, ObjectiveConfig

    rng = np.random.default_rng(1)
    p0 = plane(12000, 8.0, rng)
    p1 = p0 + np.array([0.3, 0.0, 0.0]) + rng.normal(0, 0.01, p0.shape)
    frames = [p0, p1]
    cfg = ObjectiveConfig(tau=2.0)
    assert cells_per_radius_for(frames, cfg.tau) == 2

    def cost_and_grad():
        field = make_field({"kind": "grid", "cells": [2.0, 1.0]}, seed=0, frames=frames)
        field.params.from_numpy(np.random.default_rng(2).normal(0, 1e-3, field.params.shape))
        obj = Objective(field, frames, cfg)
        field.reset_tape()
        field.zero_grad()
        c = obj.window_cost(0)
        return obj.stack.grid.cells_per_radius, float(c), field.grads.to_numpy().copy()

    chosen, c_auto, g_auto = cost_and_grad()
    assert chosen == 2
    monkeypatch.setattr(objective_mod, "cells_per_radius_for", lambda clouds, r2: forced)
    used, c_forced, g_forced = cost_and_grad()
    assert used == forced
    assert c_auto == pytest.approx(c_forced, rel=1e-10)
    np.testing.assert_allclose(g_auto, g_forced, rtol=1e-8, atol=1e-12 * np.abs(g_auto).max())
    assert chamfer.CELLS_PER_RADIUS == 1  # a PointGrid's own default is unchanged
