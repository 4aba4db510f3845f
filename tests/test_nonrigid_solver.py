"""The non-rigid guide's Gauss-Newton step (taichi_flow/fitting/guides/nonrigid.py): the normal
equations summed from per-term blocks (``normal_equations``) equal the dense product JᵀJ, Jᵀr of
``linearize``'s Jacobian (itself checked against central differences in test_nonrigid_guide);
the step's increment equals a dense solve, before and after the layout takes SuperLU's ordering;
the guide of a deforming sheet equals the one the multiplied-out J.T @ J and spsolve give; the
graph's nodes and edges equal their definitions computed point by point (brute force)."""

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import spsolve

import deforming_scenes as ds
from taichi_flow.fitting.guides import nonrigid as ng
from tests.test_nonrigid_guide import SCALE, _sheet_prior


def _problem(seed=0, n=15, m=80, nr=300):
    """A graph far from the identity and random terms: repeated row points, rows of any
    coefficient, edge rows of any coefficient and weight."""
    rng = np.random.default_rng(seed)
    g = rng.normal(size=(n, 3))
    graph = ng.Graph(g, ng.rodrigues(rng.normal(size=(n, 3)) * 0.6), rng.normal(size=(n, 3)), 1.0, 4)
    P = rng.normal(size=(m, 3))
    sk = ng.skin(P, graph.g, 4, graph.sigma)
    E = ng.node_edges(graph.g, 4)
    terms = ng.Terms(
        P,
        sk,
        rng.integers(0, m, nr),
        rng.normal(size=(nr, 3)),
        rng.normal(size=nr),
        rng.random(nr),
        np.repeat(E, 3, 0),
        rng.normal(size=(3 * len(E), 3)),
        rng.random(3 * len(E)),
    )
    return graph, terms


def _dense(graph, terms):
    r, J = ng.linearize(graph, terms)
    J = J.toarray()
    return J.T @ J, J.T @ r


def test_normal_equations_equal_the_dense_product():
    for seed in range(3):
        graph, terms = _problem(seed)
        H0, g0 = _dense(graph, terms)
        layout = ng.Layout.build(len(graph.g), terms.sk[0], terms.edge)
        H, g = ng.normal_equations(graph, terms, layout)
        assert H.shape == H0.shape and np.abs(H0).max() > 0.1
        np.testing.assert_allclose(H.toarray(), H0, atol=1e-12 * np.abs(H0).max())
        np.testing.assert_allclose(g, g0, atol=1e-12 * np.abs(g0).max())


def test_step_equals_a_dense_solve_before_and_after_reordering():
    graph, terms = _problem(1)
    H0, g0 = _dense(graph, terms)
    d = np.diag(H0)
    x = -np.linalg.solve(H0 + np.diag(1e-3 * d + 1e-9 * d.max()), g0).reshape(-1, 6)
    layout = ng.Layout.build(len(graph.g), terms.sk[0], terms.edge)
    for _ in range(2):  # the first step takes SuperLU's ordering, the second assembles in it
        new, dx = ng.gauss_newton_step(graph, terms, 1e-3, layout)
        assert layout.perm is not None
        np.testing.assert_allclose(new.t, graph.t + x[:, 3:], atol=1e-12)
        np.testing.assert_allclose(new.R, ng.rodrigues(x[:, :3]) @ graph.R, atol=1e-12)
        assert abs(dx - np.abs(x[:, 3:]).max()) < 1e-12
    # the reordered system is the same system
    H, g = ng.normal_equations(graph, terms, layout)
    q = np.argsort(layout.perm)
    np.testing.assert_allclose(H.toarray()[q][:, q], H0, atol=1e-12 * np.abs(H0).max())


def _multiplied_out_step(graph, terms, damping, layout=None):
    """The Gauss-Newton step as J.T @ J and spsolve (SuperLU's default ordering)."""
    r, J = ng.linearize(graph, terms)
    H = (J.T @ J).tocsc()
    dg = H.diagonal()
    D = sp.diags(damping * dg + 1e-9 * max(float(dg.max()), 1e-12))
    x = -spsolve((H + D).tocsc(), J.T @ r)
    return ng.updated(graph, x), float(np.abs(x.reshape(-1, 6)[:, 3:]).max())


def test_sheet_guide_equals_the_multiplied_out_step(monkeypatch):
    sc = ds.make("sheet", T=2, n=2000, seed=21, motion=0.08)
    frames = [p * SCALE for p in sc["frames"]]
    o = ng.options_for(frames, "tabletop", SCALE)
    a = ng.nonrigid_guide(frames, o)
    monkeypatch.setattr(ng, "gauss_newton_step", _multiplied_out_step)
    b = ng.nonrigid_guide(frames, o)
    for x, y in zip(a.forward + a.backward, b.forward + b.backward):
        np.testing.assert_allclose(x, y, atol=1e-9)  # model units
    for x, y in zip(a.wf + a.wb, b.wf + b.wb):
        np.testing.assert_array_equal(x, y)
    assert np.abs(a.forward[0]).max() > 0.01 * SCALE  # it moved


def test_nodes_and_edges_equal_their_definitions():
    rng = np.random.default_rng(3)
    P = rng.normal(size=(700, 3)) * [2.0, 1.0, 0.5] - 0.3
    nodes, ni = ng.sample_nodes(P, 0.4, return_index=True)
    voxels = {}
    for i, key in enumerate(map(tuple, np.floor(P / 0.4).astype(int))):
        voxels.setdefault(key, []).append(i)
    want = []
    for key in sorted(voxels):  # lexicographic voxel order; per voxel the point nearest its mean
        i = np.array(voxels[key])
        want.append(i[np.argmin(((P[i] - P[i].mean(0)) ** 2).sum(1))])
    np.testing.assert_array_equal(ni, want)
    np.testing.assert_array_equal(nodes, P[want])
    E = ng.node_edges(nodes, 5)
    d = ((nodes[:, None] - nodes[None]) ** 2).sum(2)
    pairs = set()
    for a in range(len(nodes)):
        for b in np.argsort(d[a], kind="stable")[1:6]:
            pairs |= {(a, int(b)), (int(b), a)}
    assert [tuple(e) for e in E] == sorted(pairs)


def test_a_level_ends_once_its_energy_stops_falling(monkeypatch):
    """MIN_DECREASE: with prior correspondences (5 % of the sheet's true ones, as the colour flow
    gives), the sheet's directions take fewer steps than with every level's iterations (an early
    exit never taken), and guess as well against the known deformation; depth only (no prior),
    every level takes its iterations."""
    sc = ds.make("sheet", T=2, n=2000, seed=21, motion=0.08)
    frames = [p * SCALE for p in sc["frames"]]
    o = ng.options_for(frames, "tabletop", SCALE)
    prior, _ = _sheet_prior(sc, frames)

    def run(prior):
        rep: dict = {}
        g = ng.nonrigid_guide(frames, o, prior=prior, report=rep)
        ok = (g.wf[0] > 0) & ~sc["flying"][0]
        err = float(np.linalg.norm(g.forward[0] / SCALE - sc["flow"][0], axis=1)[ok].mean())
        return sum(d["steps"] for d in rep["directions"]), err, float(ok.mean())

    every = 2 * len(o.spacings) * o.iterations
    steps, err, cov = run(prior)
    depth_only, _, _ = run(None)
    monkeypatch.setattr(ng, "MIN_DECREASE", -np.inf)
    steps_all, err_all, cov_all = run(prior)
    assert steps_all == every and steps < steps_all
    assert err < 1.1 * err_all and cov > 0.95 * cov_all
    assert depth_only == every
