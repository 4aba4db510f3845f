"""A first guess of the flow of deforming surfaces: an embedded deformation graph fitted by
non-rigid ICP, the target of the fit's guide term where rigid clusters do not hold.

The rigid guide (``rigid_guide.py``) registers DBSCAN clusters rigidly; a real, noisy garment
or a body breaks into many small clusters that no rigid motion explains, and gets a guess at few
of its points. Here the source frame's whole surface is deformed smoothly onto the other frame
instead (embedded deformation, Sumner, Schmid & Pauly, SIGGRAPH 2007; as DynamicFusion,
Newcombe et al. CVPR 2015, and Neural Non-Rigid Tracking, Bozic et al. NeurIPS 2020, use it):

1. **graph**: nodes g_j sampled on the source frame (one per voxel of edge ``spacing``: the
   point nearest the voxel's mean), each node a rotation R_j and a translation t_j; a point p
   is skinned to its ``k`` nearest nodes with Gaussian weights w_j(p) ∝ exp(-|p - g_j|² / 2σ²),
   σ = the spacing, normalised; its warp is W(p) = Σ_j w_j(p) (R_j (p - g_j) + g_j + t_j).
   Every node is linked to its ``node_neighbours`` nearest nodes (both ways);
2. **energy** (all lengths model units)
   E = Σ_pairs ρ(data) / N_pairs + corr_weight Σ_priors conf ρ(|W(p) - y|) / N_pairs
       + reg Σ_edges |R_j (g_k - g_j) + g_j + t_j - (g_k + t_k)|² / N_edges:
   the data term pairs each warped source point with its nearest next-frame point within the
   level's radius, and (``symmetric``) each next-frame point with its nearest warped source
   point, residual (n·(W(p) - q))² + ``point`` |W(p) - q|² (point-to-plane, n the next frame's
   normal, plus a little point-to-point), pairs whose normals disagree by more than
   ``normal_cos`` dropped, Huber-robust (scale ``huber``) by iteratively reweighted least
   squares; the prior term holds correspondences other guides gave (``prior``: a Guide of the
   same frames whose guesses y = p + G with weight conf = its wf/wb; the appearance guide's
   lifted optical flow, the rigid guide's cluster motions), Huber-robust at the level's radius;
   the regulariser is embedded deformation's as-rigid-as-possible term between linked nodes;
3. **solver**: Gauss-Newton with Levenberg-Marquardt damping on the increments (ω_j, δt_j) of
   every node, R_j <- exp([ω_j]x) R_j, t_j <- t_j + δt_j; hand-written Jacobian (``linearize``,
   checked against central differences in ``tests/test_nonrigid_guide.py``); the normal equations
   JᵀJ, Jᵀr summed from each point's and each edge's blocks into a pattern fixed per level
   (``normal_equations``, ``Layout``; equal to the product, tests/test_nonrigid_solver.py) and
   factored by SuperLU in symmetric mode (``scipy.sparse.linalg.splu``, the level's first
   fill-reducing ordering kept for its later steps). Correspondences are found again before every step
   (non-rigid ICP); a level ends after ``iterations`` steps, or, with prior correspondences (the
   colour flow's), sooner once its energy at the correspondences found again fell by less than
   ``MIN_DECREASE`` of the previous step's (tests/test_nonrigid_solver.py; depth only, every step
   is taken); coarse to fine: one graph per ``spacings`` entry, the radius
   ``radius_factor`` x the spacing (within [``corr``, ``max_motion``]); a finer graph starts
   from the coarser one's deformation at its nodes (the translation of W(g), the skinned
   rotations projected onto SO(3)); a level with more than ``max_nodes`` nodes (a room's walls
   in view) has its spacing widened until it has fewer;
4. **guesses**: G(p) = W(p) - p for every source point; both directions are fitted (t -> t+1
   for the forward flows, t+1 -> t for the backward ones), and a point keeps weight 1 when the
   other direction's warp carries W(p) back to within max(``fb_tol``, ``fb_rel`` |G|) of p
   (forward-backward consistency), weight ``unmatched_weight`` when it does but W(p) has no
   next-frame point within ``corr`` (a part hidden in the other frame: the graph's smooth
   extrapolation), and 0 when the check fails; once the pairs are revisited (5.), a guess that
   fails it by less than ``fb_soft`` x its tolerance, when that tolerance is relative (a long
   guess) and there is no ``prior`` (depth only: no other guide's guess fills the points that
   fail), gets a weight falling linearly to 0 there (``_softened``: a walking body's fast foot,
   guessed short but closer than no guess, where the fit would lay it on the nearest surface);
5. **revisit**: the pairs are fitted in order, a pair's forward graph starting from the previous
   pair's motion (``velocity``); then, the later pairs first, a pair (not the last) whose check
   fails at more than ``revisit`` of its points is fitted again from the next pair's motion
   (reversed: constant velocity backwards in time), at the finest level, and each direction keeps
   the fit whose guesses fail the check at fewer points. Nearest neighbours carry a limb that swings past
   another (a walking body's leg) onto the other one; the first pair has no motion to start from;
6. **orphans** (depth only, ``orphans``): per pair, after the revisits, the points of frame t whose
   forward guess fails the check and that no consistent backward guess of frame t+1 comes back to,
   and the points of frame t+1 whose backward guess fails and that no consistent forward guess
   reaches, grouped by proximity; a group of frame t registered rigidly onto a group of frame t+1
   (point-to-point ICP from their centroids' offset, within ``orphan_reach`` x ``max_motion``, mean distance under
   ``corr``, each covering half of the other) gives both groups that motion and its inverse, at
   weight ``unmatched_weight`` (``_orphans``): a swing foot 40 cm from where the graph put it,
   further than any correspondence reaches, leaves one such group in each frame.

Depth-only input uses the geometric terms alone (from zero motion, or from ``prior``).
Coordinates: model units throughout, like the rigid guide. NumPy, scipy and Open3D only (no
Taichi). Figures: benchmarks/nonrigid_check.py.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from taichi_flow.fitting.guides.rigid import Guide, spacing as point_spacing


@dataclass(frozen=True)
class NonrigidOptions:
    """Lengths in model units."""

    spacings: tuple  # node spacing of each level, coarse to fine
    corr: float  # the finest correspondence radius; a guess without a partner within it is 'unmatched'
    max_motion: float  # the widest correspondence radius (the coarsest level's is capped by it)
    huber: float  # robust scale of the data residuals
    fb_tol: float  # forward-backward tolerance (the least)
    radius_factor: float = 1.5  # a level's correspondence radius: this x its node spacing
    k: int = 4  # nodes each point is skinned to
    node_neighbours: int = 6  # nodes each node is linked to by the regulariser
    iterations: int = 8  # correspondence searches and Gauss-Newton steps per level
    reg: float = 1.0  # weight of the as-rigid-as-possible term (per edge, relative to per pair)
    point: float = 0.1  # weight of the point-to-point part of the data residual (point-to-plane: 1)
    corr_weight: float = 1.0  # weight of a prior correspondence (x its confidence) relative to a data pair
    # weight of each node's pull towards no motion in the finest level (relative to its data pairs):
    # a static wall or floor slides along itself at no data cost. Off: it lowers the static EPE but
    # costs the movers more (docs/history.md, "Notes moved out of the code")
    stay: float = 0.0
    # a region (a voxel of this edge, model units; 0: none) whose points zero motion carries onto the
    # other frame as closely as the fitted warp (mean distance to the nearest other-frame point within
    # ``static_margin`` of the warp's, both capped at 3 corr) gets exactly zero guesses: a wall or
    # floor that the graph slid along itself. Off in options_for (STATIC_REGION_M)
    static_region: float = 0.0
    static_margin: float = 0.0
    symmetric: bool = True  # pair next-frame points with their nearest warped source point too
    normal_cos: float = 0.5  # pairs whose normals' |cos| is under this are dropped
    damping: float = 1e-3  # Levenberg-Marquardt damping (relative to the normal matrix's diagonal)
    max_points: int = 2500  # points per frame the solver uses (a seeded subsample)
    max_nodes: int = 1000  # a level with more nodes has its spacing widened (x 1.25 until it has fewer)
    fb_rel: float = 0.5  # forward-backward tolerance relative to the guess's length
    unmatched_weight: float = 0.5  # weight of a consistent guess that lands on no next-frame point
    # depth only (no prior): a long guess (its tolerance the relative one) that fails the forward-backward
    # check by less than this factor of its tolerance keeps a weight falling linearly from 1 (at the
    # tolerance) to 0 (at this factor x it) (``_softened``); 1: a hard check. Without a guess the fit
    # lays a fast limb's points on the nearest surface, further from the truth than a guess the check
    # just failed
    fb_soft: float = 2.0
    velocity: bool = True  # start a pair's forward graph from the previous pair's motion (constant velocity)
    # a pair (not the last) whose guesses fail the forward-backward check at more than this fraction of its
    # points, in either direction, is fitted again from the next pair's motion (``_revisit``); 1: never
    revisit: float = 0.02
    # depth only: the points of a pair left without a consistent guess on both sides, matched
    # rigidly group to group (``_orphans``); groups linked at orphan_link x corr, of orphan_min points
    orphans: bool = True
    orphan_link: float = 1.5
    # how far a group may have moved (its centroid), x max_motion: the widest correspondence radius
    # bounds what ICP reaches, and an orphan is what it did not reach (a swing foot at 35-50 cm)
    orphan_reach: float = 2.0
    # a group this flat or flatter (the least over the middle eigenvalue of its points' covariance) is
    # not matched: a background patch that goes out of view (behind a moving body) and another that
    # comes into view fit each other anywhere in their plane; a limb's curved surface is 0.3-0.5
    orphan_flat: float = 0.1
    orphan_min: int = 20
    seed: int = 0

    def __post_init__(self):
        sp = self.spacings
        if not (isinstance(sp, (tuple, list)) and len(sp) >= 1):
            raise ValueError(
                f"non-rigid guide option spacings must be a non-empty list of lengths (model units), got {sp!r}"
            )
        for v in sp:
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) and v > 0):
                raise ValueError(
                    f"non-rigid guide option spacings must hold finite lengths > 0 (model units), got {sp!r}"
                )
        if not (isinstance(self.fb_soft, (int, float)) and not isinstance(self.fb_soft, bool) and self.fb_soft >= 1):
            raise ValueError(f"non-rigid guide option fb_soft must be a number >= 1, got {self.fb_soft!r}")
        for name in ("corr", "max_motion", "huber", "fb_tol", "radius_factor"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) and v > 0):
                raise ValueError(f"non-rigid guide option {name} must be a finite length > 0 (model units), got {v!r}")
        for name in ("reg", "point", "corr_weight", "stay", "damping", "fb_rel", "static_region", "static_margin"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) and v >= 0):
                raise ValueError(f"non-rigid guide option {name} must be a finite number >= 0, got {v!r}")
        for name in ("normal_cos", "unmatched_weight", "revisit"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v <= 1):
                raise ValueError(f"non-rigid guide option {name} must be a fraction in [0, 1], got {v!r}")
        for name in ("orphan_link", "orphan_reach", "orphan_flat"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) and v > 0):
                raise ValueError(f"non-rigid guide option {name} must be a finite number > 0, got {v!r}")
        if not isinstance(self.orphans, (bool, np.bool_)):
            raise ValueError(f"non-rigid guide option orphans must be true or false, got {self.orphans!r}")
        for name, lo in (
            ("k", 1),
            ("node_neighbours", 1),
            ("iterations", 1),
            ("max_points", 16),
            ("max_nodes", 1),
            ("orphan_min", 3),
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= lo):
                raise ValueError(f"non-rigid guide option {name} must be an integer >= {lo}, got {v!r}")


# ---- the deformation graph ---------------------------------------------------------------


def sample_nodes(points, spacing: float, return_index: bool = False):
    """Graph nodes on ``points`` (n, 3): per voxel of edge ``spacing``, the point nearest the
    voxel's points' mean (so every node lies on the surface); with ``return_index``, also the
    nodes' indices into ``points``."""
    p = np.asarray(points, np.float64)
    key = np.floor(p / spacing).astype(np.int64)
    key -= key.min(0) if len(key) else 0
    dim = key.max(0) + 1 if len(key) else np.ones(3, np.int64)
    # one integer per voxel, in the voxels' lexicographic order
    _, inv, cnt = np.unique(
        (key[:, 0] * dim[1] + key[:, 1]) * dim[2] + key[:, 2], return_inverse=True, return_counts=True
    )
    inv = inv.ravel()
    mean = np.zeros((len(cnt), 3))
    np.add.at(mean, inv, p)
    mean /= cnt[:, None]
    d = ((p - mean[inv]) ** 2).sum(1)
    order = np.lexsort((d, inv))  # by voxel, nearest first
    first = order[np.r_[True, inv[order][1:] != inv[order][:-1]]]
    return (p[first], first) if return_index else p[first]


def skin(points, nodes, k: int, sigma: float):
    """The ``k`` nearest nodes of each point and their Gaussian weights (normalised, width
    ``sigma``): indices (m, k) int64, weights (m, k)."""
    from scipy.spatial import cKDTree

    k = min(k, len(nodes))
    d, j = cKDTree(nodes).query(np.asarray(points, np.float64), k=k)
    d, j = d.reshape(len(points), k), j.reshape(len(points), k)
    w = np.exp(-(d**2 - d[:, :1] ** 2) / (2.0 * sigma**2))  # shifted by the nearest: no underflow
    return j.astype(np.int64), w / w.sum(1, keepdims=True)


def node_edges(nodes, neighbours: int) -> np.ndarray:
    """Directed edges (E, 2) linking every node to its ``neighbours`` nearest others, both ways,
    without duplicates."""
    from scipy.spatial import cKDTree

    n = len(nodes)
    if n < 2:
        return np.zeros((0, 2), np.int64)
    kk = min(neighbours + 1, n)
    _, j = cKDTree(nodes).query(nodes, k=kk)
    a = np.repeat(np.arange(n), kk - 1)
    b = j[:, 1:].ravel()
    key = np.unique(np.concatenate([a * n + b, b * n + a]))  # the pairs (a, b) in lexicographic order
    e = np.stack([key // n, key % n], 1)
    return e[e[:, 0] != e[:, 1]].astype(np.int64)


def rodrigues(w) -> np.ndarray:
    """Rotation matrices (n, 3, 3) exp([w]x) of axis-angle vectors w (n, 3)."""
    w = np.asarray(w, np.float64).reshape(-1, 3)
    th = np.linalg.norm(w, axis=1)
    K = np.zeros((len(w), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    small = th < 1e-8
    a = np.where(small, 1.0 - th**2 / 6.0, np.sin(th) / np.where(small, 1.0, th))
    b = np.where(small, 0.5 - th**2 / 24.0, (1.0 - np.cos(th)) / np.where(small, 1.0, th**2))
    return np.eye(3)[None] + a[:, None, None] * K + b[:, None, None] * (K @ K)


def _project_so3(M) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    U[:, :, 2] *= d[:, None]
    return U @ Vt


@dataclass
class Graph:
    """An embedded deformation graph: nodes g (n, 3), rotations R (n, 3, 3), translations t
    (n, 3), Gaussian width sigma, skinning to k nodes."""

    g: np.ndarray
    R: np.ndarray
    t: np.ndarray
    sigma: float
    k: int

    @classmethod
    def identity(cls, nodes, sigma, k):
        n = len(nodes)
        return cls(np.asarray(nodes, np.float64), np.repeat(np.eye(3)[None], n, 0), np.zeros((n, 3)), sigma, k)

    def skin(self, points):
        return skin(points, self.g, self.k, self.sigma)

    def warp(self, points, sk=None):
        """W(p) of points (m, 3); ``sk``: their (indices, weights) from ``skin``."""
        idx, w = self.skin(points) if sk is None else sk
        p = np.asarray(points, np.float64)
        a = np.einsum("mkab,mkb->mka", self.R[idx], p[:, None, :] - self.g[idx])
        return (w[..., None] * (a + self.g[idx] + self.t[idx])).sum(1)

    def refined(self, nodes, sigma):
        """A graph on ``nodes`` that starts from this one's deformation: t = W(g) - g, R the
        skinned rotations projected onto SO(3)."""
        idx, w = self.skin(nodes)
        t = self.warp(nodes, (idx, w)) - nodes
        R = _project_so3((w[..., None, None] * self.R[idx]).sum(1))
        return Graph(np.asarray(nodes, np.float64), R, t, sigma, self.k)


# ---- residuals and their Jacobian ---------------------------------------------------------


@dataclass
class Terms:
    """The residual rows of one Gauss-Newton step, each r = sqrt(weight) (c · W(p_i) - s) for a
    data/prior row (point index i into ``points``, coefficient c (3,), offset s) or
    r = sqrt(weight) c · (R_j (g_k - g_j) + g_j + t_j - g_k - t_k) for an edge row (j, k)."""

    points: np.ndarray  # (m, 3)
    sk: tuple  # their skinning (indices (m, k), weights (m, k))
    row_point: np.ndarray  # (r,) int
    row_c: np.ndarray  # (r, 3)
    row_s: np.ndarray  # (r,)
    row_w: np.ndarray  # (r,)
    edge: np.ndarray  # (e, 2) int
    edge_c: np.ndarray  # (e, 3)
    edge_w: np.ndarray  # (e,)


def residuals(graph: Graph, terms: Terms) -> np.ndarray:
    """The residual vector: data/prior rows, then edge rows."""
    v = graph.warp(terms.points, terms.sk)
    rd = np.sqrt(terms.row_w) * ((terms.row_c * v[terms.row_point]).sum(1) - terms.row_s)
    j, k = terms.edge[:, 0], terms.edge[:, 1]
    e = np.einsum("eab,eb->ea", graph.R[j], graph.g[k] - graph.g[j]) + graph.g[j] + graph.t[j] - graph.g[k] - graph.t[k]
    re = np.sqrt(terms.edge_w) * (terms.edge_c * e).sum(1)
    return np.concatenate([rd, re])


def updated(graph: Graph, x) -> Graph:
    """The graph after the increment x (6n,): per node (ω, δt), R <- exp([ω]x) R, t <- t + δt."""
    x = np.asarray(x, np.float64).reshape(-1, 6)
    return Graph(graph.g, rodrigues(x[:, :3]) @ graph.R, graph.t + x[:, 3:], graph.sigma, graph.k)


def linearize(graph: Graph, terms: Terms):
    """The residuals r and their Jacobian J (scipy.sparse CSR, rows x 6n) with respect to the
    increment x at x = 0 (``updated``): for a data row, d r / d ω_j = sqrt(w) w_j(p) (a_j x c)
    and d r / d δt_j = sqrt(w) w_j(p) c with a_j = R_j (p - g_j); for an edge row (j, k) with
    b = R_j (g_k - g_j), d r / d ω_j = sqrt(w) (b x c), d r / d δt_j = sqrt(w) c,
    d r / d δt_k = -sqrt(w) c."""
    import scipy.sparse as sp

    n = len(graph.g)
    r = residuals(graph, terms)
    idx, w = terms.sk
    rp = terms.row_point
    nr, kk = len(rp), idx.shape[1]
    ni = idx[rp]  # (nr, k)
    a = np.einsum("rkab,rkb->rka", graph.R[ni], terms.points[rp][:, None, :] - graph.g[ni])
    sw = np.sqrt(terms.row_w)[:, None] * w[rp]  # (nr, k)
    c = terms.row_c[:, None, :]
    vals_d = np.concatenate([np.cross(a, c) * sw[..., None], np.broadcast_to(c, a.shape) * sw[..., None]], 2)
    cols_d = (6 * ni)[..., None] + np.arange(6)
    j, k = terms.edge[:, 0], terms.edge[:, 1]
    ne = len(j)
    b = np.einsum("eab,eb->ea", graph.R[j], graph.g[k] - graph.g[j])
    se = np.sqrt(terms.edge_w)[:, None]
    vals_e = np.concatenate([np.cross(b, terms.edge_c) * se, terms.edge_c * se, -terms.edge_c * se], 1)
    cols_e = np.concatenate([6 * j[:, None] + np.arange(6), 6 * k[:, None] + 3 + np.arange(3)], 1)
    # CSR directly: 6k entries per data row (its k distinct nodes), 9 per edge row (j != k)
    indptr = np.concatenate([np.arange(nr + 1) * 6 * kk, nr * 6 * kk + np.arange(1, ne + 1) * 9])
    J = sp.csr_matrix(
        (np.concatenate([vals_d.ravel(), vals_e.ravel()]), np.concatenate([cols_d.ravel(), cols_e.ravel()]), indptr),
        shape=(nr + ne, 6 * n),
    )
    return r, J


PERMC_SPEC = "MMD_AT_PLUS_A"  # gauss_newton_step's ordering of the normal equations (SuperLU's permc_spec)
# with prior correspondences, a level's non-rigid ICP ends (fit_direction) once its energy, at the
# correspondences found again, fell by less than this fraction since the previous step's
MIN_DECREASE = 0.01


def _skew(v) -> np.ndarray:
    """Cross-product matrices [v]x (..., 3, 3) of vectors v (..., 3)."""
    K = np.zeros(v.shape + (3,))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return K


@dataclass
class Layout:
    """The sparsity of one level's normal equations JᵀJ x = -Jᵀr, fixed by the skinning of the
    terms' points (indices (m, k)) and the edge rows: a 6 x 6 block per pair of nodes that share a
    point or an edge. JᵀJ is symmetric: the blocks on and above the diagonal are summed from their
    contributions (a point's node pairs j <= l with its nodes in ``sk_order``, k (k + 1) / 2 of
    them; an edge's (j, j), (k, k) and its pair in order) by ``scatter`` (blocks x contributions,
    ones), and laid into SuperLU's CSC arrays (``indices``, ``indptr``) by ``order``, the blocks
    below the diagonal as their transposes; ``diag``: the diagonal's places in those arrays."""

    n: int  # nodes
    sk_order: np.ndarray  # (m, k) each point's nodes in increasing order (take_along_axis of its skinning)
    edges: np.ndarray  # (E, 2) the distinct edges of the edge rows
    edge_row: np.ndarray  # (rows,) each edge row's index into edges
    edge_sum: object  # scipy.sparse CSR (E, rows): the edge rows onto their edges
    scatter: object  # scipy.sparse CSR (blocks, m k (k + 1) / 2 + 3 E)
    gscatter: object  # scipy.sparse CSR (n, m k + 2 E): the gradient's contributions onto nodes
    order: np.ndarray  # the CSC data's entries in the summed blocks' values (raveled)
    indices: np.ndarray
    indptr: np.ndarray
    diag: np.ndarray  # (6n,)
    # the unknowns' order the systems are assembled and factored in (SuperLU's fill-reducing ordering
    # of the first system, ``reorder``: the pattern is fixed, so is the ordering); None: not yet
    perm: np.ndarray | None = None
    # work arrays, kept from one system to the next (fresh ones of this size cost their pages' first touch)
    contrib: np.ndarray | None = None  # (m k (k + 1) / 2 + 3 E, 6, 6)
    point_h: np.ndarray | None = None  # (m, 6k, 6k)
    edge_h: np.ndarray | None = None  # (E, 12, 12)
    matrix: object = None  # the last system (scipy.sparse CSC), refilled by the next

    @classmethod
    def build(cls, n: int, idx, edge) -> "Layout":
        import scipy.sparse as sp

        idx = np.asarray(idx, np.int64)
        m, kk = idx.shape
        sk_order = np.argsort(idx, axis=1, kind="stable")
        idx = np.take_along_axis(idx, sk_order, 1)
        ia, ib = np.triu_indices(kk)
        edge = np.asarray(edge, np.int64).reshape(-1, 2)
        ekey, edge_row = np.unique(edge[:, 0] * n + edge[:, 1], return_inverse=True)  # the rows' distinct edges
        edges = np.stack([ekey // n, ekey % n], 1)
        j, k = edges[:, 0], edges[:, 1]
        lo, hi = np.minimum(j, k), np.maximum(j, k)
        rows = np.concatenate([idx[:, ia].ravel(), np.stack([j, k, lo], 1).ravel()])
        cols = np.concatenate([idx[:, ib].ravel(), np.stack([j, k, hi], 1).ravel()])
        key, inv = np.unique(rows * n + cols, return_inverse=True)
        nc = len(rows)
        scatter = sp.csr_matrix((np.ones(nc), (inv.ravel(), np.arange(nc))), shape=(len(key), nc))
        gn = np.concatenate([idx.ravel(), edges.ravel()])
        gscatter = sp.csr_matrix((np.ones(len(gn)), (gn, np.arange(len(gn)))), shape=(n, len(gn)))
        # the summed blocks' values numbered 1.., the blocks below the diagonal their transposes: the
        # CSR arrays of this matrix's transpose (a block matrix's CSR is direct) are its CSC arrays,
        # their data the CSC data's order in the summed values
        br, bc = key // n, key % n
        numbered = np.arange(1, 36 * len(key) + 1, dtype=np.float64).reshape(-1, 6, 6)
        off = br != bc
        R, Cc = np.concatenate([br, bc[off]]), np.concatenate([bc, br[off]])
        blocks = np.concatenate([numbered, numbered[off].transpose(0, 2, 1)])
        s = np.lexsort((R, Cc))
        bptr = np.searchsorted(Cc[s], np.arange(n + 1))
        H = sp.bsr_matrix((blocks[s].transpose(0, 2, 1), R[s], bptr), shape=(6 * n, 6 * n)).tocsr()
        order = H.data.astype(np.int64) - 1
        r = np.repeat(np.arange(6 * n), np.diff(H.indptr))  # column of each entry (CSC)
        diag = np.flatnonzero(H.indices == r)
        diag = diag[np.argsort(r[diag])]
        er = edge_row.ravel()
        edge_sum = sp.csr_matrix((np.ones(len(er)), (er, np.arange(len(er)))), shape=(len(edges), len(er)))
        return cls(n, sk_order, edges, er, edge_sum, scatter, gscatter, order, H.indices, H.indptr, diag)

    def reorder(self, perm_c) -> None:
        """Assemble the systems from now on with unknown perm[q] in place q (SuperLU's column
        permutation ``perm_c`` of this layout's pattern: perm = its inverse)."""
        import scipy.sparse as sp

        perm_c = np.asarray(perm_c, np.int64)
        N = 6 * self.n
        col = np.repeat(np.arange(N), np.diff(self.indptr))
        numbered = np.arange(1, len(self.order) + 1, dtype=np.float64)
        P = sp.csc_matrix(
            (numbered, (perm_c[self.indices], perm_c[col])), shape=(N, N)
        )  # entry (i, j) to (perm_c[i], perm_c[j])
        P.sort_indices()
        self.order = self.order[P.data.astype(np.int64) - 1]
        self.indices, self.indptr = P.indices, P.indptr
        r = np.repeat(np.arange(N), np.diff(P.indptr))
        diag = np.flatnonzero(P.indices == r)
        self.diag = diag[np.argsort(r[diag])]
        self.perm = np.argsort(perm_c)
        self.matrix = None


def normal_equations(graph: Graph, terms: Terms, layout: Layout) -> tuple:
    """JᵀJ (scipy.sparse CSC, 6n x 6n) and Jᵀr (6n,) of ``linearize``'s J and r, summed from
    each term's blocks instead of multiplied out: the rows of a point (weight w, coefficient c,
    offset s) sum to M = Σ w c cᵀ and h = Σ w c s; the point's Jacobian block on node j is
    w_j(p) cᵀ B_j with B_j = [-[a_j]x | I], a_j = R_j (p - g_j), so node pair (j, l) gets
    w_j w_l B_jᵀ M B_l and node j gets w_j B_jᵀ (M W(p) - h); an edge (j, k) with
    b = R_j (g_k - g_j) and its rows' M likewise, B_j = [-[b]x | I], B_k = [0 | -I].
    ``layout``: ``Layout.build(n, terms.sk[0], terms.edge)``; the matrix is its ``matrix``, refilled
    by the next call, its unknowns in the order ``layout.perm`` once set (``Layout.reorder``)."""
    import scipy.sparse as sp

    n = len(graph.g)
    idx, w = (np.take_along_axis(x, layout.sk_order, 1) for x in terms.sk)
    m, kk = idx.shape
    # per point: M (m, 3, 3) and h (m, 3) of its rows
    rp = terms.row_point
    wc = terms.row_w[:, None] * terms.row_c
    outer = (wc[:, :, None] * terms.row_c[:, None, :]).reshape(-1, 9)
    hs = wc * terms.row_s[:, None]
    agg = sp.csr_matrix((np.ones(len(rp)), (rp, np.arange(len(rp)))), shape=(m, len(rp))) @ np.concatenate(
        [outer, hs], 1
    )
    M, h = agg[:, :9].reshape(m, 3, 3), agg[:, 9:]
    p = terms.points
    a = np.einsum("mkab,mkb->mka", graph.R[idx], p[:, None, :] - graph.g[idx])
    v = (w[..., None] * (a + graph.g[idx] + graph.t[idx])).sum(1)  # W(p)
    e = np.einsum("mab,mb->ma", M, v) - h
    # a point's Jacobian (3 x 6k, a row c of it is cᵀ times this): w_j B_j per node
    Jp = np.zeros((m, 3, kk, 6))
    aw = a * w[..., None]
    Jp[:, 0, :, 1], Jp[:, 0, :, 2], Jp[:, 1, :, 2] = aw[..., 2], -aw[..., 1], aw[..., 0]  # -[a]x w
    Jp[:, 1, :, 0], Jp[:, 2, :, 0], Jp[:, 2, :, 1] = -aw[..., 2], aw[..., 1], -aw[..., 0]
    Jp[:, 0, :, 3], Jp[:, 1, :, 4], Jp[:, 2, :, 5] = w, w, w
    Jp = Jp.reshape(m, 3, 6 * kk)
    # an edge's (3 x 12): B_j, B_k
    j, k = layout.edges[:, 0], layout.edges[:, 1]
    ne = len(j)
    ewc = terms.edge_w[:, None] * terms.edge_c
    Me = (layout.edge_sum @ (ewc[:, :, None] * terms.edge_c[:, None, :]).reshape(-1, 9)).reshape(ne, 3, 3)
    b = np.einsum("eab,eb->ea", graph.R[j], graph.g[k] - graph.g[j])
    ee = np.einsum("eab,eb->ea", Me, b + graph.g[j] + graph.t[j] - graph.g[k] - graph.t[k])
    Je = np.zeros((ne, 3, 12))
    Je[..., :3] = -_skew(b)
    Je[..., 3:6] = np.eye(3)
    Je[..., 9:] = -np.eye(3)
    # JᵀMJ of each, its 6 x 6 blocks laid out as the layout's contributions
    ia, ib = np.triu_indices(kk)
    npair = len(ia)
    if layout.contrib is None:
        layout.contrib = np.empty((m * npair + 3 * ne, 6, 6))
        layout.point_h, layout.edge_h = np.empty((m, 6 * kk, 6 * kk)), np.empty((ne, 12, 12))
    contrib = layout.contrib
    np.matmul(Jp.transpose(0, 2, 1), M @ Jp, out=layout.point_h)
    hp = layout.point_h.reshape(m, kk, 6, kk, 6)
    cp = contrib[: m * npair].reshape(m, npair, 6, 6)
    for q in range(npair):
        cp[:, q] = hp[:, ia[q], :, ib[q]]
    np.matmul(Je.transpose(0, 2, 1), Me @ Je, out=layout.edge_h)
    he = layout.edge_h.reshape(ne, 2, 6, 2, 6)
    ce = contrib[m * npair :].reshape(ne, 3, 6, 6)
    ce[:, 0], ce[:, 1] = he[:, 0, :, 0], he[:, 1, :, 1]
    ce[:, 2] = np.where((j < k)[:, None, None], he[:, 0, :, 1], he[:, 1, :, 0])
    vals = layout.scatter @ contrib.reshape(-1, 36)
    gpe = np.concatenate(
        [np.einsum("mai,ma->mi", Jp, e).reshape(-1, 6), np.einsum("eai,ea->ei", Je, ee).reshape(-1, 6)]
    )
    g = (layout.gscatter @ gpe).ravel()
    if layout.matrix is None:
        layout.matrix = sp.csc_matrix((vals.ravel()[layout.order], layout.indices, layout.indptr), shape=(6 * n, 6 * n))
    else:  # the same pattern: new values
        layout.matrix.data = vals.ravel()[layout.order]
    return layout.matrix, g


def gauss_newton_step(graph: Graph, terms: Terms, damping: float, layout: Layout | None = None) -> tuple:
    """One damped Gauss-Newton step: (the new graph, the increment's largest translation).
    ``layout``: the level's ``Layout`` of these terms (built when None)."""
    from scipy.sparse.linalg import splu

    if layout is None:
        layout = Layout.build(len(graph.g), terms.sk[0], terms.edge)
    H, g = normal_equations(graph, terms, layout)
    dg = H.data[layout.diag]
    H.data[layout.diag] = dg + damping * dg + 1e-9 * max(float(dg.max()) if len(dg) else 1.0, 1e-12)
    # H + D is symmetric positive definite: a symmetric fill-reducing ordering (minimum degree on
    # its pattern), the diagonal as pivots (SuperLU's symmetric mode) factor it with the least fill
    opts = dict(diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))
    try:
        if layout.perm is None:
            lu = splu(H, permc_spec=PERMC_SPEC, **opts)
            x = -lu.solve(g)
            layout.reorder(lu.perm_c)
        else:  # assembled in the first system's order: factored as it is
            x = np.empty_like(g)
            x[layout.perm] = -splu(H, permc_spec="NATURAL", **opts).solve(g[layout.perm])
    except RuntimeError:  # singular (spsolve's nan)
        return graph, 0.0
    if not np.all(np.isfinite(x)):
        return graph, 0.0
    return updated(graph, x), float(np.abs(x.reshape(-1, 6)[:, 3:]).max())


# ---- non-rigid ICP of one direction ------------------------------------------------------


def normals(points, knn: int = 12) -> np.ndarray:
    """Unit normals (m, 3) of points by Open3D's PCA over ``knn`` neighbours (unoriented)."""
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, np.float64)))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn))
    n = np.asarray(pc.normals)
    return n if len(n) == len(points) else np.tile([0.0, 0.0, 1.0], (len(points), 1))


def _sqrt_metric(n, beta):
    """Rows c (m, 3, 3) with Σ_d (c_d · e)² = (n · e)² + beta |e|²: the symmetric square root of
    n nᵀ + beta I."""
    nn = n[:, :, None] * n[:, None, :]
    return np.sqrt(1.0 + beta) * nn + np.sqrt(beta) * (np.eye(3)[None] - nn)


def _huber_w(r, delta):
    a = np.abs(r)
    return np.where(a <= delta, 1.0, delta / np.maximum(a, 1e-300))


def fit_direction(src, dst, o: NonrigidOptions, prior=None, rng=None, dst_normals=None, info=None, init=None) -> Graph:
    """The deformation graph carrying ``src`` (N, 3) onto ``dst`` (M, 3): coarse-to-fine
    non-rigid ICP. ``prior``: (flow (N, 3), confidence (N,)) correspondences src_i -> src_i +
    flow_i held with weight corr_weight x confidence. ``init``: a flow (N, 3) the coarsest
    graph starts from (its nodes translated by it; rotations the identity)."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(o.seed) if rng is None else rng
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    si = np.sort(rng.choice(len(src), o.max_points, replace=False)) if len(src) > o.max_points else np.arange(len(src))
    di = np.sort(rng.choice(len(dst), o.max_points, replace=False)) if len(dst) > o.max_points else np.arange(len(dst))
    S, Dp = src[si], dst[di]
    nd = normals(dst) if dst_normals is None else dst_normals
    nS = normals(S)
    Dn = nd[di]
    tree_d = cKDTree(dst)
    pri_p = np.zeros((0, 3))
    if prior is not None:
        F, cf = prior
        m = np.flatnonzero(np.asarray(cf) > 0)
        if len(m) > o.max_points:
            m = np.sort(rng.choice(m, o.max_points, replace=False))
        pri_p, pri_y, pri_c = src[m], src[m] + np.asarray(F, np.float64)[m], np.asarray(cf, np.float64)[m]
    graph = None
    steps = 0
    # the early exit only where correspondences (the colour flow's) hold the graph: surface to surface
    # alone, a limb that swings far needs every step (the walking body's tracks: BENCHMARKS.md)
    early = len(pri_p) > 0
    for level, s in enumerate(o.spacings):
        finest = level == len(o.spacings) - 1
        nodes, ni = sample_nodes(src, s, return_index=True)
        while len(nodes) > o.max_nodes:  # a large scene (a room, its walls): a coarser graph
            s *= 1.25
            nodes, ni = sample_nodes(src, s, return_index=True)
        if graph is None:
            graph = Graph.identity(nodes, s, o.k)
            if init is not None:
                graph.t = np.asarray(init, np.float64)[ni].copy()
        else:
            graph = graph.refined(nodes, s)
        edges = node_edges(graph.g, o.node_neighbours)
        stay = o.stay > 0 and finest  # the finest level only (movers have arrived): W(g_j) held at g_j
        pts = np.concatenate([S, pri_p, graph.g] if stay else [S, pri_p])
        sk = skin(pts, graph.g, o.k, s)
        ng_ = len(graph.g)
        stay_rows = len(S) + len(pri_p) + np.repeat(np.arange(ng_), 3)
        skS = (sk[0][: len(S)], sk[1][: len(S)])
        radius = float(np.clip(o.radius_factor * s, o.corr, o.max_motion))
        ec = np.tile(np.eye(3), (len(edges), 1))
        er = np.repeat(edges, 3, 0)
        layout = Layout.build(ng_, sk[0], er)
        last = 0.0
        for it in range(o.iterations):
            v = graph.warp(S, skS)
            # rotate source normals with their nodes' blended rotation (compatibility test)
            Rb = (skS[1][..., None, None] * graph.R[skS[0]]).sum(1)
            nv = np.einsum("mab,mb->ma", Rb, nS)
            rows_p, rows_q, rows_n = [], [], []
            d, j = tree_d.query(v, distance_upper_bound=radius)
            ok = np.isfinite(d)
            ok[ok] = np.abs((nv[ok] * nd[j[ok]]).sum(1)) >= o.normal_cos
            rows_p.append(np.flatnonzero(ok))
            rows_q.append(dst[j[ok]])
            rows_n.append(nd[j[ok]])
            if o.symmetric:
                d2, i2 = cKDTree(v).query(Dp, distance_upper_bound=radius)
                ok2 = np.isfinite(d2)
                ok2[ok2] = np.abs((nv[i2[ok2]] * Dn[ok2]).sum(1)) >= o.normal_cos
                rows_p.append(i2[ok2])
                rows_q.append(Dp[ok2])
                rows_n.append(Dn[ok2])
            rp, rq, rn = np.concatenate(rows_p), np.concatenate(rows_q), np.concatenate(rows_n)
            npair = max(len(rp), 1)
            # Huber weights of each pair on its point-to-plane + point-to-point distance
            e = v[rp] - rq
            dist = np.sqrt((rn * e).sum(1) ** 2 + o.point * (e**2).sum(1))
            hw = _huber_w(dist, o.huber) / npair
            C = _sqrt_metric(rn, o.point).reshape(-1, 3)  # 3 rows per pair
            row_point = np.repeat(rp, 3)
            row_s = (C * np.repeat(rq, 3, 0)).sum(1)
            row_w = np.repeat(hw, 3)
            if len(pri_p):
                vp = graph.warp(pri_p, (sk[0][len(S) : len(S) + len(pri_p)], sk[1][len(S) : len(S) + len(pri_p)]))
                pw = o.corr_weight * pri_c * _huber_w(np.linalg.norm(vp - pri_y, axis=1), radius) / npair
                row_point = np.concatenate([row_point, len(S) + np.repeat(np.arange(len(pri_p)), 3)])
                C = np.concatenate([C, np.tile(np.eye(3), (len(pri_p), 1))])
                row_s = np.concatenate([row_s, pri_y.ravel()])
                row_w = np.concatenate([row_w, np.repeat(pw, 3)])
            if stay:  # weight stay per node
                row_point = np.concatenate([row_point, stay_rows])
                C = np.concatenate([C, np.tile(np.eye(3), (ng_, 1))])
                row_s = np.concatenate([row_s, graph.g.ravel()])
                row_w = np.concatenate([row_w, np.full(3 * ng_, o.stay / ng_)])
            terms = Terms(pts, sk, row_point, C, row_s, row_w, er, ec, np.full(len(er), o.reg / max(len(edges), 1)))
            r = residuals(graph, terms)
            cost = float(np.einsum("i,i->", r, r))  # not r @ r: BLAS's dot wakes its threads, which then spin
            if early and it > 0 and last - cost < MIN_DECREASE * last:  # the energy has stopped falling
                break
            last = cost
            graph, dx = gauss_newton_step(graph, terms, o.damping, layout)
            steps += 1
            if dx < 1e-3 * o.corr:
                break
    if info is not None:
        info.update(nodes=len(graph.g), spacing=float(graph.sigma), steps=steps)
    return graph


# ---- the guide ---------------------------------------------------------------------------


def nonrigid_guide(frames, options: NonrigidOptions, prior: Guide | None = None, report: dict | None = None) -> Guide:
    """The guide of a list of T >= 2 frames (N_t, 3) in model units. ``prior``: a Guide of the
    same frames (the appearance or the rigid guide) whose guesses are held as correspondences
    with its weights as confidences. ``report``: filled with per-direction nodes, steps,
    seconds ("directions") and the pairs fitted again ("revisits": pair, the fraction that
    failed the check, whether each direction took the second fit, seconds)."""
    from scipy.spatial import cKDTree

    frames = [np.asarray(p, np.float64).reshape(-1, 3) for p in frames]
    T = len(frames)
    if T < 2:
        raise ValueError(f"a non-rigid guide needs at least 2 frames, got {T}")
    for t, p in enumerate(frames):
        if len(p) < 4:
            raise ValueError(f"a non-rigid guide needs at least 4 points per frame; frame {t} has {len(p)}")
    if prior is not None and [len(f) for f in prior.forward] != [len(p) for p in frames]:
        raise ValueError(
            f"the prior guide has {[len(f) for f in prior.forward]} points per frame, "
            f"the frames {[len(p) for p in frames]}"
        )
    o = options
    rng = np.random.default_rng(o.seed)
    nrm = [normals(p) for p in frames]
    trees = [cKDTree(p) for p in frames]
    fw = [np.zeros_like(p) for p in frames]
    bw = [np.zeros_like(p) for p in frames]
    wf = [np.zeros(len(p), np.float32) for p in frames]
    wb = [np.zeros(len(p), np.float32) for p in frames]
    rep = []
    checks = {}  # (frame, direction) -> the other direction's graph its weights were checked against
    for t in range(T - 1):
        a, b = frames[t], frames[t + 1]
        graphs = []
        for src, dst, nd, pri, d in (
            (a, b, nrm[t + 1], None if prior is None else (prior.forward[t], prior.wf[t]), +1),
            (b, a, nrm[t], None if prior is None else (prior.backward[t + 1], prior.wb[t + 1]), -1),
        ):
            t0 = time.perf_counter()
            info = {"frame": t if d > 0 else t + 1, "direction": d}
            # constant velocity: the forward motion t -> t+1 starts as the reverse of t -> t-1; the
            # backward graph starts from zero (independent of the forward one: the consistency check)
            init = -bw[t] if (o.velocity and d > 0 and t > 0) else None
            graphs.append(fit_direction(src, dst, o, pri, rng, nd, info, init=init))
            info["seconds"] = time.perf_counter() - t0
            rep.append(info)
        gf, gb = graphs
        Wa = gf.warp(a)
        Wb = gb.warp(b)
        if o.static_region > 0:
            Wa = _static_regions(a, Wa, trees[t + 1], o)
            Wb = _static_regions(b, Wb, trees[t], o)
        fw[t], bw[t + 1] = Wa - a, Wb - b
        wf[t] = _weights(a, Wa, gb, trees[t + 1], o)
        wb[t + 1] = _weights(b, Wb, gf, trees[t], o)
        checks[(t, 1)], checks[(t + 1, -1)] = gb, gf
    revisits = []
    for t in range(T - 3, -1, -1):  # the later pairs first: each one starts from the next pair's final motion
        failed = max(float(np.mean(wf[t] == 0)), float(np.mean(wb[t + 1] == 0)))
        if failed > o.revisit:
            t0 = time.perf_counter()
            pri = None if prior is None else ((prior.forward[t], prior.wf[t]), (prior.backward[t + 1], prior.wb[t + 1]))
            taken = _revisit(frames, t, fw, bw, wf, wb, nrm, trees, o, pri, rng, checks)
            revisits.append({"pair": t, "failed": failed, "taken": taken, "seconds": time.perf_counter() - t0})
    orphans = []
    if o.orphans and prior is None:
        for t in range(T - 1):
            orphans += [
                dict(pair=t, **m) for m in _orphans(frames[t], frames[t + 1], t, fw, bw, wf, wb, o, trees[t + 1])
            ]
    if o.fb_soft > 1 and prior is None:  # with a prior, its guesses fill the points that fail (make_guide)
        for t in range(T - 1):
            wf[t] = _softened(frames[t], frames[t] + fw[t], wf[t], checks[(t, 1)], trees[t + 1], o)
            wb[t + 1] = _softened(frames[t + 1], frames[t + 1] + bw[t + 1], wb[t + 1], checks[(t + 1, -1)], trees[t], o)
    if report is not None:
        report["directions"] = rep
        report["revisits"] = revisits
        report["orphans"] = orphans
    return Guide(forward=fw, backward=bw, wf=wf, wb=wb, clusters=[])


def _revisit(frames, t, fw, bw, wf, wb, nrm, trees, o: NonrigidOptions, prior, rng, checks=None) -> list:
    """Pair t fitted again from the next pair's motion (``fw``, ``bw``, ``wf``, ``wb`` updated in
    place at t and t+1). The first fit of a pair starts from zero or from the previous pair's
    motion, and non-rigid ICP's nearest neighbours then carry a limb that swings past another
    (a walking body's legs) onto the other one; the next pair's motion, reversed, brings the
    later frame's points back near their true places (constant velocity, backwards in time).
    The backward graph (t+1 -> t) starts from the reverse of pair t+1's forward guesses; the
    forward graph from the inverse of that graph's warp (each point of frame t takes the motion
    of the frame t+1 point warped nearest to it). Both at the finest level alone: a coarser
    graph would blend again the limbs the start separated. Per direction, the second fit's
    guesses replace the first's when fewer of them fail the check (returned: whether they did).
    (Taking the more consistent guess point by point mixes two motions of one limb.)"""
    from dataclasses import replace

    from scipy.spatial import cKDTree

    a, b = frames[t], frames[t + 1]
    fine = replace(o, spacings=(o.spacings[-1],))
    gb2 = fit_direction(b, a, fine, None if prior is None else prior[1], rng, nrm[t], init=-fw[t + 1])
    Wb2 = gb2.warp(b)
    j = cKDTree(Wb2).query(a)[1]
    gf2 = fit_direction(a, b, fine, None if prior is None else prior[0], rng, nrm[t + 1], init=b[j] - Wb2[j])
    Wa2 = gf2.warp(a)
    if o.static_region > 0:
        Wa2 = _static_regions(a, Wa2, trees[t + 1], o)
        Wb2 = _static_regions(b, Wb2, trees[t], o)
    taken = []  # per direction, whether the second fit's guesses replaced the first's
    for src, moved2, g_other2, tree, flows, weights, i in (
        (a, Wa2, gb2, trees[t + 1], fw, wf, t),
        (b, Wb2, gf2, trees[t], bw, wb, t + 1),
    ):
        w2 = _weights(src, moved2, g_other2, tree, o)
        take = bool(np.mean(w2 == 0) < np.mean(weights[i] == 0))
        if take:
            flows[i], weights[i] = moved2 - src, w2
            if checks is not None:
                checks[(i, 1 if i == t else -1)] = g_other2
        taken.append(take)
    return taken


def _groups(points, radius, min_size):
    """``points`` (n, 3) grouped by proximity: DBSCAN at ``radius`` with every point a core point
    (``engine.clusters.dbscan_labels``, as the rigid guide clusters), i.e. the connected components
    of links within ``radius``; index arrays of at least ``min_size`` points, largest first."""
    from taichi_flow.engine.clusters import dbscan_labels

    if len(points) < min_size:
        return []
    lab = dbscan_labels(points, radius, 1)
    comps = [np.flatnonzero(lab == k) for k in np.unique(lab[lab >= 0])]
    return sorted((c for c in comps if len(c) >= min_size), key=len, reverse=True)


def _rigid_icp(P, Q, tree_q, start, iterations):
    """Point-to-point ICP of ``P`` (n, 3) onto ``Q`` (m, 3) (``tree_q``: its k-d tree) from the
    translation ``start`` (3,): (R, t, the mean distance of R P + t to its nearest Q point)."""
    from taichi_flow.fitting.guides.rigid import _kabsch

    R, t = np.eye(3), np.asarray(start, np.float64).copy()
    for _ in range(iterations):
        d, j = tree_q.query(P @ R.T + t)
        keep = d <= np.quantile(d, 0.8)  # the 20 % farthest pairs out: a partial overlap
        R, t = _kabsch(P[keep], Q[j[keep]])
    d = tree_q.query(P @ R.T + t)[0]
    return R, t, float(d.mean())


def _orphans(a, b, t, fw, bw, wf, wb, o: NonrigidOptions, tree_b=None) -> list:
    """Pair t's orphans matched rigidly (``fw``, ``bw``, ``wf``, ``wb`` updated in place): the
    points of frame t whose forward guess fails the check and that no frame t+1 point's consistent
    backward guess comes back to (within ``corr``), and the points of frame t+1 whose backward
    guess fails and that no consistent forward guess reaches: a limb that moved further than the correspondences reach (a
    swing foot 40 cm from where the graph put it) leaves one such group in each frame. Each group
    of frame t (connected at ``orphan_link`` x corr, at least ``orphan_min`` points) is registered
    rigidly, unless frame t+1 still has points where it is (within ``corr`` on average: a still
    surface) or it is flat (``orphan_flat``: a background patch going out of view fits one coming
    into view anywhere in their plane), (point-to-point ICP) onto each group
    of frame t+1 whose centroid lies within
    ``orphan_reach`` x ``max_motion`` of its own, from the translation between their centroids; a match whose mean distance is
    under ``corr`` and that covers half of both groups (within ``corr``) gives both groups its
    motion (frame t forward, frame t+1 backward by the inverse) at weight ``unmatched_weight``.
    ``tree_b``: frame t+1's k-d tree, when the caller has it. Returns per match: points of each
    group, mean distance, the length of the new guess."""
    from scipy.spatial import cKDTree

    fa = np.flatnonzero(wf[t] == 0)
    fb = np.flatnonzero(wb[t + 1] == 0)
    if len(fa) < o.orphan_min or len(fb) < o.orphan_min:
        return []
    ga, gb = np.flatnonzero(wf[t] > 0), np.flatnonzero(wb[t + 1] > 0)  # the consistent guesses claim their ends
    reached_b = np.isfinite(cKDTree((a + fw[t])[ga]).query(b[fb], distance_upper_bound=o.corr)[0]) if len(ga) else False
    reached_a = (
        np.isfinite(cKDTree((b + bw[t + 1])[gb]).query(a[fa], distance_upper_bound=o.corr)[0]) if len(gb) else False
    )
    fa, fb = fa[~reached_a], fb[~reached_b]
    link = o.orphan_link * o.corr
    ca = [fa[c] for c in _groups(a[fa], link, o.orphan_min)]
    cb = [fb[c] for c in _groups(b[fb], link, o.orphan_min)]
    out, used = [], set()
    tree_b = cKDTree(b) if tree_b is None else tree_b
    for ia in ca:
        P = a[ia]
        if tree_b.query(P)[0].mean() < o.corr:  # still where it was: its guesses fail for another reason
            continue
        ev = np.linalg.eigvalsh(np.cov(P.T))
        if ev[0] < o.orphan_flat * ev[1]:  # flat: ICP slides it anywhere in its plane (a wall going out of view)
            continue
        best = None
        for k, ib in enumerate(cb):
            if k in used:
                continue
            Q = b[ib]
            if np.linalg.norm(Q.mean(0) - P.mean(0)) > o.orphan_reach * o.max_motion:
                continue
            tq = cKDTree(Q)
            R, tr, dist = _rigid_icp(P, Q, tq, Q.mean(0) - P.mean(0), 10)
            if dist >= o.corr:
                continue
            PQ = P @ R.T + tr
            cover_a = np.mean(tq.query(PQ, distance_upper_bound=o.corr)[0] < np.inf)
            cover_b = np.mean(cKDTree(PQ).query(Q, distance_upper_bound=o.corr)[0] < np.inf)
            if min(cover_a, cover_b) < 0.5:
                continue
            if best is None or dist < best[0]:
                best = (dist, k, R, tr)
        if best is None:
            continue
        dist, k, R, tr = best
        used.add(k)
        ib = cb[k]
        fw[t][ia] = P @ R.T + tr - P
        wf[t][ia] = o.unmatched_weight
        Q = b[ib]
        bw[t + 1][ib] = (Q - tr) @ R - Q
        wb[t + 1][ib] = o.unmatched_weight
        out.append(
            {"points": [len(ia), len(ib)], "distance": dist, "guess": float(np.linalg.norm(fw[t][ia], axis=1).mean())}
        )
    return out


def _static_regions(src, moved, tree_dst, o: NonrigidOptions) -> np.ndarray:
    """``moved`` with the points of static regions put back where they were: per voxel of edge
    ``static_region``, zero motion fits the other frame (the mean distance of the points to
    their nearest other-frame point, capped at 3 corr) within ``static_margin`` of the warp."""
    cap = 3.0 * o.corr
    d0 = np.minimum(tree_dst.query(src, distance_upper_bound=cap)[0], cap)
    d1 = np.minimum(tree_dst.query(moved, distance_upper_bound=cap)[0], cap)
    _, inv = np.unique(np.floor(src / o.static_region).astype(np.int64), axis=0, return_inverse=True)
    inv = inv.ravel()
    n = np.bincount(inv)
    still = np.bincount(inv, d0) / n <= np.bincount(inv, d1) / n + o.static_margin
    out = moved.copy()
    out[still[inv]] = src[still[inv]]
    return out


def _fb_error(src, moved, other: Graph, o: NonrigidOptions) -> np.ndarray:
    """Per point, how far the other direction's graph carries ``moved`` back from ``src``, as a
    fraction of the forward-backward tolerance (<= 1: consistent)."""
    err = np.linalg.norm(other.warp(moved) - src, axis=1)
    return err / np.maximum(o.fb_tol, o.fb_rel * np.linalg.norm(moved - src, axis=1))


def _weights(src, moved, other: Graph, tree_dst, o: NonrigidOptions) -> np.ndarray:
    """Per-point weights of the guesses moved - src: forward-backward consistency under the other
    direction's graph, and whether the moved point has a partner within ``corr``."""
    ok = _fb_error(src, moved, other, o) <= 1.0
    matched = np.isfinite(tree_dst.query(moved, distance_upper_bound=o.corr)[0])
    return np.where(ok, np.where(matched, 1.0, o.unmatched_weight), 0.0).astype(np.float32)


def _softened(src, moved, weights, other: Graph, tree_dst, o: NonrigidOptions) -> np.ndarray:
    """``weights`` (from ``_weights``) where the check failed by less than ``fb_soft`` x its
    tolerance, for a guess long enough that its tolerance is relative (``fb_rel`` |G| > ``fb_tol``):
    (fb_soft - e) / (fb_soft - 1) for a forward-backward error e (in tolerances), x
    ``unmatched_weight`` for a guess without a partner within ``corr``. A long guess carried back
    short of its start by a fraction of its length has its direction and most of its length right
    (a fast foot guessed short); a short one that fails (a still point near an occluding hand, or at
    the image's edge, guessed 8 cm off) tells nothing."""
    out = np.asarray(weights, np.float32).copy()
    f = np.flatnonzero((out == 0) & (o.fb_rel * np.linalg.norm(moved - src, axis=1) > o.fb_tol))
    if o.fb_soft <= 1 or not len(f):
        return out
    e = _fb_error(src[f], moved[f], other, o)
    matched = np.isfinite(tree_dst.query(moved[f], distance_upper_bound=o.corr)[0])
    out[f] = np.clip((o.fb_soft - e) / (o.fb_soft - 1.0), 0.0, 1.0) * np.where(matched, 1.0, o.unmatched_weight)
    return out


def coverage(guide: Guide) -> float:
    """Fraction of the points that can have a guess (frames 0..T-2 forward, 1..T-1 backward)
    with a weight > 0. (``Guide.coverage`` is the mean weight over every frame and direction,
    the last frame's forward and the first frame's backward included: at most 1/2 for two
    frames.)"""
    ws = guide.wf[:-1] + guide.wb[1:]
    n = sum(len(w) for w in ws)
    return sum(int((w > 0).sum()) for w in ws) / max(n, 1)


# node spacing of the levels, metres, coarse to fine (a garment, a limb: tens of cm to a few cm)
SPACINGS_M = (0.24, 0.12, 0.06)
# the widest correspondence radius, metres, by preset (the rigid guide's reach)
MAX_MOTION_M = {"tabletop": 0.3, "lidar": 4.0}
# lengths relative to the fitted points' spacing (median nearest-neighbour distance in a frame)
# (the Huber scale above the depth noise of Kinect-class sensors at 2-4 m)
CORR_SPACING, HUBER_SPACING = 3.0, 3.0
# the forward-backward tolerance relative to the finest node spacing (a guess carried back to within
# a node spacing of its start, or half its length, as the rigid guide's check: on the deforming
# test surfaces the points failing a tighter test were guessed about as well as those passing it)
FB_NODE = 1.0
LENGTHS = ("corr", "max_motion", "huber", "fb_tol", "static_region", "static_margin")
# the static test's region edge (metres; 0: off) and margin (x the points' spacing). Off: it helps
# the static EPE of a walking body's scene but judges the regions around a lifted garment's hands
# still (docs/history.md, "Notes moved out of the code")
STATIC_REGION_M, STATIC_MARGIN_SPACING = 0.0, 1.0


def options_for(frames, preset: str, scale: float, **overrides) -> NonrigidOptions:
    """The non-rigid guide's options for frames (model units) of a recording fitted with
    ``preset`` at ``scale``: node spacings from ``SPACINGS_M`` (never under 3 x the points'
    spacing), the correspondence and robust lengths from the points' spacing, the
    forward-backward tolerance from the finest node spacing, the reach from the preset. ``overrides``: NonrigidOptions fields, lengths (spacings, corr,
    max_motion, huber, fb_tol) in METRES, others as they are."""
    h = point_spacing(frames)
    o = dict(
        corr=CORR_SPACING * h,
        huber=HUBER_SPACING * h,
        max_motion=MAX_MOTION_M.get(preset, 0.3) * scale,
        static_region=STATIC_REGION_M * scale,
        static_margin=STATIC_MARGIN_SPACING * h,
    )
    sp = overrides.pop("spacings", None)
    sp = SPACINGS_M if sp is None else sp
    if not (isinstance(sp, (tuple, list)) and len(sp) >= 1):
        raise ValueError(f"non-rigid guide option spacings must be a non-empty list of lengths (metres), got {sp!r}")
    # a spacing under 3 x the points' own would leave nodes without points to hold them
    o["spacings"] = tuple(
        max(float(v) * scale, 3.0 * h) if isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0 else v
        for v in sp
    )
    for k, v in overrides.items():
        o[k] = v * scale if k in LENGTHS and isinstance(v, (int, float)) and not isinstance(v, bool) else v
    if "fb_tol" not in o:
        f = o["spacings"][-1]
        o["fb_tol"] = FB_NODE * f if isinstance(f, (int, float)) else f
    return NonrigidOptions(**o)
