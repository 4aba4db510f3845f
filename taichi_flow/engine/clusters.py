"""Per-frame point structure for the rigidity priors (docs/objective.md §11), built once per
sequence before fitting, on the NumPy side (no Taichi):

* ``dbscan_labels``: an over-segmentation of one frame by Open3D's DBSCAN
  (``PointCloud.cluster_dbscan``; Floxels, CVPR 2025), the clusters of the cluster-consistency
  prior. Labels (N,) int, -1 for noise. ``density_dbscan_labels``: the same with a radius that
  grows where the sampling thins out (LiDAR at range; the rigid guide's clusters).
* ``knn_edges``: the undirected k-nearest-neighbour edges of one frame (scipy cKDTree), the edges
  of the local-rigidity (as-rigid-as-possible) prior.
* ``cluster_table`` / ``edge_table``: those of every frame of a sequence packed into the flat
  index arrays the prior kernels read (``engine/priors.py``).

All coordinates are model units (the fitted frames), so ``eps`` and ``radius`` are model units.
"""

from __future__ import annotations

import numpy as np


def dbscan_labels(points: np.ndarray, eps: float, min_points: int) -> np.ndarray:
    """DBSCAN labels of points (N, 3) -> (N,) int32, clusters 0..C-1, noise -1.

    eps: neighbourhood radius (same units as points); min_points: the neighbourhood size that
    makes a core point. Open3D's ``cluster_dbscan``, called once per frame."""
    import open3d as o3d

    p = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    if len(p) == 0:
        return np.zeros(0, np.int32)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    return np.asarray(
        pc.cluster_dbscan(eps=float(eps), min_points=int(min_points), print_progress=False), dtype=np.int32
    )


def density_dbscan_labels(
    points: np.ndarray, eps: float, min_points: int, grow: float, cap: float = 3.0, k: int = 16
) -> np.ndarray:
    """DBSCAN labels whose radius follows the sampling density: (N,) int32, noise -1.

    ``dbscan_labels`` at ``eps`` first; then each point's own radius eps_i = grow x the median,
    over its k nearest neighbours, of their (min_points - 1)-th nearest-neighbour distance, at
    least ``eps`` and at most ``cap`` x eps. Where eps_i > eps, a core point (min_points points,
    itself counted, within eps_i) is joined to the core points among its k nearest neighbours
    within eps_i, and a non-core point within eps_j of such a core neighbour j becomes a border
    point of j's cluster. So clusters are only ever merged (the dense regions cluster exactly as
    at ``eps``), and a sparse object (a car 30 m from a LiDAR, whose ring spacing grows with
    range) is one cluster instead of dozens of fragments. The joins use the k nearest neighbours
    only, so a sparse region is joined where a chain of such neighbours links it."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    p = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    lab0 = dbscan_labels(p, eps, min_points)
    n = len(p)
    k = min(int(k), n)
    if grow <= 0 or n == 0 or k < int(min_points):
        return lab0
    d, j = cKDTree(p).query(p, k=k)
    kd = d[:, int(min_points) - 1]
    r = np.clip(grow * np.median(kd[j], axis=1), eps, cap * eps)
    core = kd <= r
    wide = r > eps
    i = np.repeat(np.arange(n), k)
    jj = j.ravel()
    join = wide[i] & core[i] & core[jj] & (d.ravel() <= r[i]) & (i != jj)
    a, b = [i[join]], [jj[join]]
    inside = lab0 >= 0
    if inside.any():  # each DBSCAN cluster chained to its first point
        first = np.zeros(int(lab0.max()) + 1, np.int64)
        ids = np.flatnonzero(inside)[::-1]
        first[lab0[ids]] = ids
        a.append(ids)
        b.append(first[lab0[ids]])
    a, b = np.concatenate(a), np.concatenate(b)
    _, comp = connected_components(coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n)), directed=False)
    member = inside.copy()
    member[a[a != b]] = True
    member[b[a != b]] = True
    lab = np.where(member, comp, -1)
    rest = np.flatnonzero(~member)
    if len(rest):  # border points of the joined clusters: within a wide core neighbour's radius
        dj, jn = d[rest], j[rest]
        ok = (dj <= r[jn]) & core[jn] & wide[jn] & member[jn]
        has = ok.any(1)
        lab[rest[has]] = comp[jn[has, np.argmax(ok[has], axis=1)]]
    u, inv = np.unique(lab, return_inverse=True)
    out = inv.astype(np.int32) - (1 if u[0] < 0 else 0)
    return out


def knn_edges(points: np.ndarray, k: int, radius: float = np.inf) -> np.ndarray:
    """Undirected edges (E, 2) int64, i < j, each once: j among the k nearest neighbours of i
    (or i of j), and |x_i - x_j| < radius. points (N, 3)."""
    from scipy.spatial import cKDTree

    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = len(p)
    kk = min(int(k), n - 1)
    if kk < 1:
        return np.zeros((0, 2), np.int64)
    d, j = cKDTree(p).query(p, k=kk + 1, distance_upper_bound=radius)
    i = np.repeat(np.arange(n), kk + 1)
    j, d = j.ravel(), d.ravel()
    keep = (j < n) & (j != i) & np.isfinite(d)
    a, b = np.minimum(i[keep], j[keep]), np.maximum(i[keep], j[keep])
    return np.unique(np.stack([a, b], 1), axis=0) if len(a) else np.zeros((0, 2), np.int64)


def cluster_table(frames, eps: float, min_points: int) -> dict:
    """The clusters of every frame (list of (N_t, 3) arrays), packed for the prior kernels.

    Returns ``labels`` (list of (N_t,) int32), ``members`` (M,) int32: frame-local point
    indices grouped by cluster, ``cptr`` (C + 1,) int32: cluster c's members are
    members[cptr[c]:cptr[c+1]] (clusters of all frames numbered in frame order),
    ``cfirst`` (T + 1,) int: frame t's clusters are cfirst[t]..cfirst[t+1]-1, ``nvalid`` (T,)
    int: points of frame t in a cluster (not noise)."""
    labels, members, sizes, cfirst, nvalid = [], [], [], [0], []
    for p in frames:
        lab = dbscan_labels(p, eps, min_points)
        labels.append(lab)
        C = int(lab.max()) + 1 if len(lab) else 0
        ok = np.flatnonzero(lab >= 0)
        order = ok[np.argsort(lab[ok], kind="stable")]
        members.append(order.astype(np.int32))
        sizes.append(np.bincount(lab[ok], minlength=C) if C else np.zeros(0, np.int64))
        cfirst.append(cfirst[-1] + C)
        nvalid.append(len(ok))
    sizes = np.concatenate(sizes) if sizes else np.zeros(0, np.int64)
    cptr = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int32)
    return {
        "labels": labels,
        "members": np.concatenate(members) if members else np.zeros(0, np.int32),
        "cptr": cptr,
        "cfirst": np.asarray(cfirst),
        "nvalid": np.asarray(nvalid),
    }


def edge_table(frames, k: int, radius: float = np.inf) -> dict:
    """The kNN edges of every frame, packed as a symmetric adjacency for the prior kernels.

    Returns ``edges`` (list of (E_t, 2)), ``nbr`` (2 sum E_t,) int32: frame-local neighbour
    indices, ``rest`` (same,) float64: the edge's length in the frame, ``aptr`` (sum N_t + 1,)
    int32: point g of the stacked frames (g = frame offset + i) has neighbours
    nbr[aptr[g]:aptr[g+1]]; ``nedges`` (T,) int: E_t."""
    edges, nbr, rest, counts, nedges = [], [], [], [], []
    for p in frames:
        p = np.asarray(p, dtype=np.float64)
        e = knn_edges(p, k, radius)
        edges.append(e)
        nedges.append(len(e))
        src = np.concatenate([e[:, 0], e[:, 1]])
        dst = np.concatenate([e[:, 1], e[:, 0]])
        order = np.argsort(src, kind="stable")
        src, dst = src[order], dst[order]
        nbr.append(dst.astype(np.int32))
        rest.append(np.linalg.norm(p[src] - p[dst], axis=1))
        counts.append(np.bincount(src, minlength=len(p)))
    counts = np.concatenate(counts) if counts else np.zeros(0, np.int64)
    return {
        "edges": edges,
        "nbr": np.concatenate(nbr) if nbr else np.zeros(0, np.int32),
        "rest": np.concatenate(rest) if rest else np.zeros(0),
        "aptr": np.concatenate([[0], np.cumsum(counts)]).astype(np.int32),
        "nedges": np.asarray(nedges),
    }
