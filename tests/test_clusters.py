"""taichi_flow.engine.clusters: DBSCAN labels equal a direct Open3D call; the packed tables hold
exactly those clusters and edges (no Taichi)."""

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from taichi_flow.engine import clusters


def _points(seed=0):
    rng = np.random.default_rng(seed)
    return np.concatenate(
        [rng.normal([0, 0, 0], 0.2, (150, 3)), rng.normal([3, 0, 0], 0.3, (100, 3)), rng.uniform(-5, 5, (30, 3))]
    )


def test_labels_equal_open3d_cluster_dbscan():
    for seed, eps, mp in [(0, 0.25, 5), (1, 0.4, 10), (2, 0.1, 3)]:
        p = _points(seed)
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
        want = np.asarray(pc.cluster_dbscan(eps=eps, min_points=mp, print_progress=False))
        got = clusters.dbscan_labels(p.astype(np.float32), eps, mp)
        np.testing.assert_array_equal(got, want)
        assert got.dtype == np.int32
    assert clusters.dbscan_labels(np.zeros((0, 3)), 0.5, 5).shape == (0,)


def test_cluster_table_groups_each_frame_by_label():
    frames = [_points(0), _points(1)[:200]]
    t = clusters.cluster_table(frames, 0.3, 5)
    for f, p in enumerate(frames):
        lab = clusters.dbscan_labels(p, 0.3, 5)
        np.testing.assert_array_equal(t["labels"][f], lab)
        assert t["nvalid"][f] == (lab >= 0).sum()
        cs = range(t["cfirst"][f], t["cfirst"][f + 1])
        assert len(cs) == lab.max() + 1
        for k, c in enumerate(cs):
            m = t["members"][t["cptr"][c] : t["cptr"][c + 1]]
            np.testing.assert_array_equal(np.sort(m), np.flatnonzero(lab == k))


def test_knn_edges_and_edge_table_against_ckdtree():
    p = _points(3)
    k, r = 4, 0.5
    d, j = cKDTree(p).query(p, k=k + 1)
    want = {(min(i, b), max(i, b)) for i in range(len(p)) for b, dist in zip(j[i, 1:], d[i, 1:]) if dist < r}
    e = clusters.knn_edges(p, k, r)
    assert {tuple(x) for x in e} == want and len(e) == len(want)
    assert np.all(e[:, 0] < e[:, 1])
    frames = [p, p[:50]]
    t = clusters.edge_table(frames, k, r)
    off = [0, len(p)]
    for f, q in enumerate(frames):
        ef = clusters.knn_edges(q, k, r)
        assert t["nedges"][f] == len(ef)
        adj = set()
        for i in range(len(q)):
            g = off[f] + i
            for u in range(t["aptr"][g], t["aptr"][g + 1]):
                adj.add((i, int(t["nbr"][u])))
                assert t["rest"][u] == np.linalg.norm(q[i] - q[t["nbr"][u]])
        assert adj == {(a, b) for a, b in ef} | {(b, a) for a, b in ef}
