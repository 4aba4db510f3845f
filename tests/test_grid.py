"""PointGrid (hashed-grid truncated NN), truncated_chamfer and ChamferBatch against independent
oracles: scipy's cKDTree (distance_upper_bound), a NumPy statement of the loss, finite differences.

Float tolerances: the kernels' float64 sums (the loss's reduction over threads, the gradient's
atomic scatter-adds) run in an order that depends on the thread schedule and on the compiled
code (AVX2 and AVX-512 builds vectorise differently), so results are compared with an oracle,
or with another kernel variant, to rounding (rtol 1e-12 for a loss summed over ~1e3 terms,
1e-10 for gradient rows summed from many scatter-adds), never bit for bit; exact comparisons
are kept for indices and for values the kernels copy rather than compute (radius2, zeros)."""

import numpy as np
import pytest
import taichi as ti
from scipy.spatial import cKDTree

from taichi_flow.engine import runtime
from taichi_flow.engine.chamfer import PointGrid, truncated_chamfer


def nd(x, dtype=None):
    x = np.asarray(x)
    if dtype is None:
        dtype = runtime.real()
        x = x.astype(runtime.np_real())
    a = ti.ndarray(dtype, x.shape)
    a.from_numpy(np.ascontiguousarray(x))
    return a


def grid_nearest(grid, Q):
    m = len(Q)
    d2, idx = ti.ndarray(runtime.real(), (m,)), ti.ndarray(ti.i32, (m,))
    grid.nearest(nd(Q), d2, idx)
    return d2.to_numpy(), idx.to_numpy()


def check_against_kdtree(P, Q, radius2, rtol=1e-12, grid=None):
    """Grid answers == cKDTree answers: distances everywhere, indices where the nearest is
    unique (second nearest farther by a clear margin)."""
    grid = grid or PointGrid(radius2)
    grid.build(nd(P))
    d2, idx = grid_nearest(grid, Q)
    tree = cKDTree(P)
    k = min(2, len(P))
    dd, ii = tree.query(Q, k=k, distance_upper_bound=np.sqrt(radius2))
    dd, ii = dd.reshape(len(Q), k), ii.reshape(len(Q), k)
    # cKDTree's bound is on the distance; our contract is strict on the squared distance.
    found = np.isfinite(dd[:, 0]) & (dd[:, 0] ** 2 < radius2)
    np.testing.assert_array_equal(idx >= 0, found)
    assert np.all(d2[~found] == np.float64(radius2).astype(d2.dtype))
    np.testing.assert_allclose(d2[found], dd[found, 0] ** 2, rtol=rtol, atol=rtol * 1e-3)
    # The index we return must be at the reported distance ...
    diff = P[idx[found]] - Q[found]
    np.testing.assert_allclose((diff**2).sum(1), d2[found], rtol=rtol, atol=rtol * 1e-3)
    # ... and must be cKDTree's where the nearest is unique.
    if k == 2:
        with np.errstate(invalid="ignore"):  # inf - inf where nothing is in range
            unique = found & (dd[:, 1] - dd[:, 0] > 1e-6)
    else:
        unique = found
    np.testing.assert_array_equal(idx[unique], ii[unique, 0])
    return d2, idx, found


# ---------------------------------------------------------------------------------------------
# nearest
# ---------------------------------------------------------------------------------------------


def test_nearest_uniform_random(ti64):
    rng = np.random.default_rng(0)
    P = rng.uniform(-5, 5, (3000, 3))
    Q = rng.uniform(-6, 6, (2000, 3))
    _, _, found = check_against_kdtree(P, Q, 2.0)
    assert 0.5 < found.mean() < 1.0  # both outcomes exercised


def test_nearest_clustered_many_points_per_cell(ti64):
    rng = np.random.default_rng(1)
    centres = rng.uniform(-20, 20, (8, 3))
    P = centres[rng.integers(0, 8, 4000)] + rng.normal(0, 0.3, (4000, 3))
    Q = np.concatenate(
        [centres[rng.integers(0, 8, 1000)] + rng.normal(0, 0.8, (1000, 3)), rng.uniform(-22, 22, (500, 3))]
    )
    grid = PointGrid(2.0)
    check_against_kdtree(P, Q, 2.0, grid=grid)
    assert grid.stats()["max_bucket"] > 100  # dense buckets really were searched


def test_nearest_duplicates_take_smallest_index(ti64):
    rng = np.random.default_rng(2)
    base = rng.uniform(-3, 3, (50, 3))
    P = np.concatenate([base, base, base[:10]])  # every point at least twice
    perm = rng.permutation(len(P))
    P = P[perm]
    Q = base + rng.normal(0, 0.05, base.shape)
    d2, idx, found = check_against_kdtree(P, Q, 2.0)
    # Documented tie rule: among points at the same distance the smallest index wins.
    for q, i in zip(Q[found], idx[found]):
        dist = ((P - q) ** 2).sum(1)
        assert i == np.flatnonzero(dist == dist.min()).min()
    # A query exactly on a duplicated point: distance exactly 0.
    d2, idx = grid_nearest(PointGrid(2.0).build(nd(P)), P[:5])
    assert np.all(d2 == 0.0)


def test_nearest_beyond_radius_and_boundary(ti64):
    P = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    Q = np.array(
        [
            [1.5, 0.0, 0.0],  # d2 2.25 >= 2: none
            [1.0, 1.0, 0.0],  # d2 exactly 2.0: strict, none
            [0.99, 1.0, 0.0],  # d2 1.9801: found
            [5.0, 5.0, 5.0],
            [-100.0, 3.0, 1e3],
        ]
    )
    d2, idx = grid_nearest(PointGrid(2.0).build(nd(P)), Q)
    np.testing.assert_array_equal(idx, [-1, -1, 0, -1, -1])
    np.testing.assert_allclose(d2, [2.0, 2.0, 0.99**2 + 1.0, 2.0, 2.0], rtol=1e-15)


def test_nearest_tiny_and_empty_clouds(ti64):
    Q = np.array([[0.1, 0.2, -0.3], [3.0, 3.0, 3.0]])
    d2, idx = grid_nearest(PointGrid(2.0).build(nd([[0.0, 0.0, 0.0]])), Q)
    np.testing.assert_array_equal(idx, [0, -1])
    np.testing.assert_allclose(d2, [0.14, 2.0], rtol=1e-14)
    for empty in (None, np.zeros((0, 3))):
        g = PointGrid(2.0).build(empty)
        assert g.num_points == 0
        d2, idx = grid_nearest(g, Q)
        np.testing.assert_array_equal(idx, [-1, -1])
        np.testing.assert_array_equal(d2, [2.0, 2.0])


def test_nearest_lidar_scale_negative_coordinates(ti64):
    rng = np.random.default_rng(3)
    P = rng.uniform(-80, 80, (20000, 3))
    P[:, 2] = rng.uniform(-3, 1, 20000)  # a LiDAR-like slab: many points share cells
    Q = P[rng.integers(0, 20000, 4000)] + rng.normal(0, 0.7, (4000, 3))
    _, _, found = check_against_kdtree(P, Q, 2.0)
    assert found.mean() > 0.5


@pytest.mark.parametrize("radius2", [0.05, 0.7, 9.0])
def test_nearest_other_radii(ti64, radius2):
    rng = np.random.default_rng(4)
    P = rng.uniform(-4, 4, (1500, 3)) - 100.0  # all-negative coordinates, cell size varies
    Q = rng.uniform(-4.5, 4.5, (1000, 3)) - 100.0
    check_against_kdtree(P, Q, radius2)


@pytest.mark.parametrize("cells_per_radius", [2, 3])
def test_nearest_finer_cells_are_exact_too(ti64, cells_per_radius):
    rng = np.random.default_rng(13)
    centres = rng.uniform(-10, 10, (5, 3))
    P = np.concatenate(
        [centres[rng.integers(0, 5, 3000)] + rng.normal(0, 0.5, (3000, 3)), rng.uniform(-12, 12, (500, 3))]
    )
    Q = rng.uniform(-12, 12, (1500, 3))
    Q[:700] = P[rng.integers(0, len(P), 700)] + rng.normal(0, 0.5, (700, 3))
    check_against_kdtree(P, Q, 2.0, grid=PointGrid(2.0, cells_per_radius=cells_per_radius))
    X, Y = cloud_pair(14, nx=600, ny=700)
    Xn, Yn = nd(X), nd(Y)
    G = nd(np.zeros_like(X))
    val = truncated_chamfer(Xn, PointGrid(2.0, cells_per_radius), Yn, PointGrid(2.0, cells_per_radius).build(Yn), G)
    ref, g_fwd, g_rev, _ = np_chamfer(X, Y)
    np.testing.assert_allclose(val, ref, rtol=1e-12)
    np.testing.assert_allclose(G.to_numpy(), g_fwd + g_rev, rtol=1e-10, atol=1e-14)


def test_grid_regrows_and_is_reused(ti64):
    rng = np.random.default_rng(5)
    grid = PointGrid(2.0)
    for n in (5, 700, 3000, 40):  # grow twice, then a smaller cloud in the big arrays
        P = rng.uniform(-6, 6, (n, 3))
        Q = rng.uniform(-6, 6, (300, 3))
        check_against_kdtree(P, Q, 2.0, grid=grid)
        assert grid.num_points == n


def test_nearest_float32_smoke(ti32):
    rng = np.random.default_rng(6)
    P = rng.uniform(-80, 80, (5000, 3))
    P[:, 2] = rng.uniform(-2, 2, 5000)
    Q = P[rng.integers(0, 5000, 1000)] + rng.normal(0, 0.6, (1000, 3))
    P = P.astype(np.float32).astype(np.float64)  # the oracle sees the same rounded points
    Q = Q.astype(np.float32).astype(np.float64)
    grid = PointGrid(2.0).build(nd(P))
    d2, idx = grid_nearest(grid, Q)
    dd, ii = cKDTree(P).query(Q, distance_upper_bound=np.sqrt(2.0))
    found = np.isfinite(dd) & (dd**2 < 2.0 - 1e-4)  # away from the float32 boundary
    assert np.all(idx[found] >= 0)
    np.testing.assert_allclose(d2[found], dd[found] ** 2, rtol=1e-4, atol=1e-4)


def test_bad_input_raises(ti64):
    with pytest.raises(ValueError, match="radius2"):
        PointGrid(0.0)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        PointGrid().build(np.zeros((4, 2)))
    g = PointGrid().build(nd(np.zeros((4, 3))))
    with pytest.raises(ValueError, match="shape"):
        g.nearest(nd(np.zeros((3, 3))), ti.ndarray(ti.f64, (2,)), ti.ndarray(ti.i32, (3,)))
    with pytest.raises(ValueError, match="i32"):
        g.nearest(nd(np.zeros((3, 3))), ti.ndarray(ti.f64, (3,)), ti.ndarray(ti.f64, (3,)))


# ---------------------------------------------------------------------------------------------
# truncated Chamfer: value, gradient
# ---------------------------------------------------------------------------------------------


def np_chamfer(X, Y, tau=2.0):
    """NumPy/cKDTree statement of docs/objective.md §2.2 and its gradient w.r.t. X."""
    dxy, ixy = cKDTree(Y).query(X)
    dyx, iyx = cKDTree(X).query(Y)
    mx, my = dxy**2 < tau, dyx**2 < tau
    val = (dxy**2 * mx).sum() / len(X) + (dyx**2 * my).sum() / len(Y)
    g_fwd = np.where(mx[:, None], 2 * (X - Y[ixy]) / len(X), 0.0)
    g_rev = np.zeros_like(X)
    np.add.at(g_rev, iyx[my], 2 * (X[iyx[my]] - Y[my]) / len(Y))
    return val, g_fwd, g_rev, (ixy, iyx, mx, my)


def run_chamfer(X, Y, tau=2.0, grad=True, radius2=2.0):
    Xn, Yn = nd(X), nd(Y)
    ygrid = PointGrid(radius2).build(Yn)
    G = nd(np.zeros_like(X)) if grad else None
    val = truncated_chamfer(Xn, PointGrid(radius2), Yn, ygrid, G, tau=tau)
    return val, (G.to_numpy() if grad else None)


def cloud_pair(seed, nx=400, ny=500, extent=3.0, noise=0.6):
    rng = np.random.default_rng(seed)
    Y = rng.uniform(-extent, extent, (ny, 3))
    X = Y[rng.integers(0, ny - 10, nx)] + rng.normal(0, noise, (nx, 3))
    X[:10] += 2 * extent + 3.0  # warped points far from every target: truncated X -> Y
    Y[-10:] -= 2 * extent + 3.0  # target points far from every warped one: truncated Y -> X
    return X, Y


def test_chamfer_value_and_gradient_match_numpy(ti64):
    X, Y = cloud_pair(7)
    val, G = run_chamfer(X, Y)
    ref, g_fwd, g_rev, (_, _, mx, my) = np_chamfer(X, Y)
    assert 0 < mx.mean() < 1 and 0 < my.mean() < 1  # truncation active both ways
    assert isinstance(val, float)
    np.testing.assert_allclose(val, ref, rtol=1e-12)
    np.testing.assert_allclose(G, g_fwd + g_rev, rtol=1e-10, atol=1e-14)


def test_chamfer_leaves_xgrid_built_on_x(ti64):
    """Xgrid is rebuilt on X by the Chamfer kernel: afterwards it answers queries on X."""
    X, Y = cloud_pair(15)
    Xn, Yn = nd(X), nd(Y)
    xgrid = PointGrid(2.0).build(nd(Y[:7]))  # built on something else first
    truncated_chamfer(Xn, xgrid, Yn, PointGrid(2.0).build(Yn))
    assert xgrid.num_points == len(X) and xgrid.points is Xn
    d2, idx = grid_nearest(xgrid, Y)
    dd, ii = cKDTree(X).query(Y)
    found = dd**2 < 2.0
    np.testing.assert_array_equal(idx >= 0, found)
    np.testing.assert_array_equal(idx[found], ii[found])
    np.testing.assert_allclose(d2[found], dd[found] ** 2, rtol=1e-12)
    with pytest.raises(ValueError, match="same cells"):  # one cell size serves both searches
        truncated_chamfer(Xn, PointGrid(2.0, 2), Yn, PointGrid(2.0).build(Yn))


def test_chamfer_adds_into_or_overwrites_the_gradient(ti64):
    """grad_X += dL/dX by default; accumulate=False overwrites whatever the buffer held (the
    objective's first writer skips a separate zeroing); an empty target zeroes it then."""
    X, Y = cloud_pair(9)
    ref, g_fwd, g_rev, _ = np_chamfer(X, Y)
    junk = np.random.default_rng(1).normal(size=X.shape)
    Xn, Yn = nd(X), nd(Y)
    ygrid = PointGrid(2.0).build(Yn)
    for accumulate, want in ((True, junk + g_fwd + g_rev), (False, g_fwd + g_rev)):
        G = nd(junk)
        val = truncated_chamfer(Xn, PointGrid(2.0), Yn, ygrid, G, accumulate=accumulate)
        np.testing.assert_allclose(val, ref, rtol=1e-12)
        np.testing.assert_allclose(G.to_numpy(), want, rtol=1e-10, atol=1e-12)
    G = nd(junk)
    assert truncated_chamfer(Xn, PointGrid(2.0), None, PointGrid(2.0), G, accumulate=False) == 0.0
    np.testing.assert_array_equal(G.to_numpy(), 0.0)


def test_chamfer_scatter_part_accumulates_many_targets(ti64):
    # A sparse warped cloud against a dense target: each warped point is the nearest of many
    # target points, so the reverse part is a sum of many scatter-adds into one row.
    rng = np.random.default_rng(8)
    X = rng.uniform(-2, 2, (15, 3))
    Y = X[rng.integers(0, 15, 3000)] + rng.normal(0, 0.4, (3000, 3))
    val, G = run_chamfer(X, Y)
    ref, g_fwd, g_rev, (_, iyx, _, my) = np_chamfer(X, Y)
    assert np.bincount(iyx[my]).max() > 100
    np.testing.assert_allclose(val, ref, rtol=1e-12)
    np.testing.assert_allclose(G - g_fwd, g_rev, rtol=1e-9, atol=1e-13)
    # The gradient is ADDED: a second call doubles a pre-filled array's increment.
    Xn, Yn = nd(X), nd(Y)
    G2 = nd(np.ones_like(X))
    truncated_chamfer(Xn, PointGrid(), Yn, PointGrid().build(Yn), G2)
    np.testing.assert_allclose(G2.to_numpy() - 1.0, g_fwd + g_rev, rtol=1e-9, atol=1e-12)


def test_chamfer_gradient_finite_differences(ti64):
    X, Y = cloud_pair(9, nx=40, ny=50, extent=1.5, noise=0.5)
    val, G = run_chamfer(X, Y)
    _, _, _, assign0 = np_chamfer(X, Y)
    eps = 1e-6
    checked = 0
    for i in range(len(X)):
        for c in range(3):
            Xp, Xm = X.copy(), X.copy()
            Xp[i, c] += eps
            Xm[i, c] -= eps
            # Only where no nearest neighbour, tie or truncation flag changes within +-eps.
            same = all(all(np.array_equal(a, b) for a, b in zip(assign0, np_chamfer(Z, Y)[3])) for Z in (Xp, Xm))
            if not same:
                continue
            fd = (run_chamfer(Xp, Y, grad=False)[0] - run_chamfer(Xm, Y, grad=False)[0]) / (2 * eps)
            assert abs(fd - G[i, c]) < 1e-7, (i, c, fd, G[i, c])
            checked += 1
    assert checked >= 0.9 * X.size
    assert np.abs(G).max() > 1e-3


def test_chamfer_tau_smaller_than_grid_radius(ti64):
    X, Y = cloud_pair(10, nx=200, ny=200)
    val, G = run_chamfer(X, Y, tau=0.3, radius2=2.0)
    ref, g_fwd, g_rev, _ = np_chamfer(X, Y, tau=0.3)
    np.testing.assert_allclose(val, ref, rtol=1e-12)
    np.testing.assert_allclose(G, g_fwd + g_rev, rtol=1e-10, atol=1e-14)
    with pytest.raises(ValueError, match="radius2"):
        run_chamfer(X, Y, tau=3.0, radius2=2.0)


def test_chamfer_empty_clouds_are_zero(ti64):
    Y = np.random.default_rng(11).uniform(-1, 1, (30, 3))
    Yn = nd(Y)
    ygrid = PointGrid().build(Yn)
    assert truncated_chamfer(None, PointGrid(), Yn, ygrid) == 0.0
    Xn = nd(Y[:10] + 0.1)
    G = nd(np.zeros((10, 3)))
    assert truncated_chamfer(Xn, PointGrid(), None, PointGrid().build(None), G) == 0.0
    assert np.all(G.to_numpy() == 0.0)
    with pytest.raises(ValueError, match="Ygrid"):
        truncated_chamfer(Xn, PointGrid(), Yn, PointGrid().build(Y[:5]))


def test_chamfer_float32_smoke(ti32):
    X, Y = cloud_pair(12, nx=2000, ny=2500, extent=10.0)
    X, Y = X.astype(np.float32).astype(np.float64), Y.astype(np.float32).astype(np.float64)
    val, G = run_chamfer(X, Y)
    ref, g_fwd, g_rev, _ = np_chamfer(X, Y)
    np.testing.assert_allclose(val, ref, rtol=1e-4)
    np.testing.assert_allclose(G, g_fwd + g_rev, rtol=1e-3, atol=1e-6)


@pytest.mark.parametrize("cells_per_radius,serial", [(1, True), (2, True), (1, False)])
def test_chamfer_batch_matches_each_pair(ti64, cells_per_radius, serial, monkeypatch):
    """ChamferBatch: several pairs (warped clouds as row ranges of one array, targets in a
    PointStack, an empty target and an empty warped cloud among them) give each pair's
    Chamfer value and gradient (NumPy's), weighted and tagged per pair; with the serial build
    of the warped grids (the CPU's) and with the segmented parallel one (CUDA's)."""
    from taichi_flow.engine import chamfer as grid_mod, kernels
    from taichi_flow.engine.chamfer import ChamferBatch, PointStack

    if not serial:
        monkeypatch.setattr(grid_mod, "SERIAL_BUILD_MAX", -1)
    rng = np.random.default_rng(11)
    clouds = [rng.uniform(-3, 3, (n, 3)) for n in (50, 0, 80, 65)]
    stack = PointStack([c if len(c) else np.zeros((0, 3)) for c in clouds], 2.0, cells_per_radius)
    xs = [
        clouds[0][:40] + rng.normal(0, 0.3, (40, 3)),
        rng.uniform(-3, 3, (30, 3)),
        clouds[3] + rng.normal(0, 0.2, (65, 3)),
        np.zeros((0, 3)),
        rng.uniform(-3, 3, (25, 3)),
    ]
    targets = [0, 2, 3, 0, 1]
    weights, tags = [1.0, 2.0, 0.5, 1.0, 3.0], [0.0, 1.0, 1.0, 1.0, 0.0]
    offs = np.cumsum([0] + [len(x) for x in xs]) + 3  # rows 0..2 belong to no pair
    X = np.zeros((offs[-1] + 2, 3))
    for o, x in zip(offs, xs):
        X[o : o + len(x)] = x
    batch = ChamferBatch(stack)
    table = batch.table([(int(o), len(x), c, w, tg) for o, x, c, w, tg in zip(offs, xs, targets, weights, tags)])
    Xn = kernels.from_numpy(X)
    G = kernels.from_numpy(np.full_like(X, 7.0))
    tot, tagged = batch.run(Xn, table, G)
    want_g = np.full_like(X, 7.0)  # rows of no pair are left as they were
    want_t = want_tag = 0.0
    for o, x, c, w, tg in zip(offs, xs, targets, weights, tags):
        if len(x) == 0:
            continue
        if len(clouds[c]) == 0:  # an empty target: both directions contribute 0
            want_g[o : o + len(x)] = 0.0
            continue
        v, g_fwd, g_rev, _ = np_chamfer(x, clouds[c])
        want_g[o : o + len(x)] = w * (g_fwd + g_rev)
        want_t += v
        want_tag += tg * v
    assert tot == pytest.approx(want_t, rel=1e-12) and tagged == pytest.approx(want_tag, rel=1e-12)
    assert want_tag > 0 and want_t > want_tag
    np.testing.assert_allclose(G.to_numpy(), want_g, rtol=1e-10, atol=1e-14)
    # accumulate adds into the rows instead (another kernel variant: its sums may run in another
    # order, so the value agrees to rounding, not bit for bit)
    tot2, _ = batch.run(Xn, table, G, accumulate=True)
    assert tot2 == pytest.approx(tot, rel=1e-12)
    rows = np.concatenate([np.arange(o, o + len(x)) for o, x in zip(offs, xs)])
    np.testing.assert_allclose(G.to_numpy()[rows], 2 * want_g[rows], rtol=1e-10, atol=1e-14)
    # nearest: each warped row's nearest target point within the truncation (NumPy brute force)
    nn = kernels.from_numpy(np.full(len(X), -7, np.int32), dtype=ti.i32)
    tot3, _ = batch.run(Xn, table, None, nearest=nn)
    assert tot3 == pytest.approx(tot, rel=1e-12)  # another variant, as above
    want_nn = np.full(len(X), -7)
    for o, x, c in zip(offs, xs, targets):
        for i, q in enumerate(x):
            d2 = ((clouds[c] - q) ** 2).sum(1) if len(clouds[c]) else np.zeros(0)
            want_nn[o + i] = int(np.argmin(d2)) if len(d2) and d2.min() < 2.0 else -1
    np.testing.assert_array_equal(nn.to_numpy(), want_nn)
    assert (want_nn[rows] >= 0).sum() > 50 and (want_nn[rows] == -1).sum() > 5
    with pytest.raises(ValueError, match="nearest must be"):
        batch.run(Xn, table, None, nearest=kernels.ndarray((len(X),)))
    with pytest.raises(ValueError, match="share rows"):
        batch.table([(0, 10, 0, 1.0, 0.0), (5, 10, 0, 1.0, 0.0)])
