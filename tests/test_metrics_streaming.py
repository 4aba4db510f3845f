"""FlowScorer: metrics accumulated one frame at a time equal the pooled definitions (the
array-based building blocks of taichi_flow.scoring.metrics, applied to every point at once, and NumPy),
and its memory does not grow with the arrays' sizes beyond the float32 errors kept for the median."""

import numpy as np
import pytest

from taichi_flow.scoring import metrics as M


def _frames(rng, T=5, n=4000):
    out = []
    for _ in range(T):
        gt = rng.normal(scale=0.01, size=(n, 3))
        gt[: n // 3] *= 0.01  # a static-ish third
        label = rng.integers(-1, 4, n)
        gt[rng.random(n) < 0.05] = np.nan  # no ground truth
        pred = gt + rng.normal(scale=0.003, size=(n, 3))
        pred[~np.isfinite(gt)] = 0.0
        out.append((pred, gt, label))
    return out


def test_streamed_frames_equal_pooled_definitions():
    rng = np.random.default_rng(3)
    frames = _frames(rng)
    objects = {"names": {"0": "table", "1": "ball", "2": "cloth", "3": "box"}, "static": ["box"]}
    sc = M.FlowScorer(fps=30, objects=objects)
    for i, (p, g, lab) in enumerate(frames):
        sc.add(p, g, lab, i)
    got = sc.result()

    # the pooled reference: every point at once through the array-based definitions
    P = np.concatenate([f[0] for f in frames])
    G = np.concatenate([f[1] for f in frames])
    L = np.concatenate([f[2] for f in frames])
    F = np.concatenate([np.full(len(f[0]), i) for i, f in enumerate(frames)])
    ok = np.isfinite(G).all(1) & (L >= 0)
    P, G, L, F = P[ok], G[ok], L[ok], F[ok]
    err, speed = np.linalg.norm(P - G, axis=1), np.linalg.norm(G, axis=1)
    cfg = M.presets.get("tabletop").metrics
    thr = cfg["dynamic_speed"] / 30
    fg = ~np.isin(L, [0, 3])
    moving = speed >= M.REFERENCE_DYNAMIC
    assert got["num_points"] == len(err)
    assert got["epe"] == pytest.approx(err.mean(), rel=1e-12)
    assert got["epe_median"] == pytest.approx(np.median(err), rel=1e-6)  # float32-rounded errors
    assert got["acc_strict"] == pytest.approx(M.accuracy(err, speed, cfg["strict"], M.RELATIVE_STRICT), rel=1e-12)
    assert got["acc_relaxed"] == pytest.approx(M.accuracy(err, speed, cfg["relaxed"], M.RELATIVE_RELAXED), rel=1e-12)
    assert got["epe_dynamic"] == pytest.approx(err[moving].mean(), rel=1e-12)
    assert got["epe_static"] == pytest.approx(err[~moving].mean(), rel=1e-12)
    assert got["rel_dynamic"] == pytest.approx((err[moving] / speed[moving]).mean(), rel=1e-12)
    tw = M.threeway_epe(err, speed, fg, thr)
    for k in ("BS", "FS", "FD", "threeway"):
        assert got["threeway"][k] == pytest.approx(tw[k], rel=1e-12), k
    assert got["threeway"]["counts"] == tw["counts"]
    names = {0: "table", 1: "ball", 2: "cloth", 3: "box"}
    bk = M.bucketed_epe(err, speed, L, M.bucket_edges(cfg["bucket_width"], cfg["num_buckets"]), names)
    assert got["dynamic_normalized_epe"] == pytest.approx(bk["mean_dynamic_normalized"], rel=1e-12)
    for name, c in bk["classes"].items():
        g = got["buckets"]["classes"][name]
        assert g["count"] == c["count"] and g["dynamic_count"] == c["dynamic_count"]
        assert g["static_epe"] == pytest.approx(c["static_epe"], rel=1e-12)
        np.testing.assert_allclose([r["epe"] for r in g["buckets"]], [r["epe"] for r in c["buckets"]], rtol=1e-12)
        assert [r["count"] for r in g["buckets"]] == [r["count"] for r in c["buckets"]]
    for i in range(4):
        m = L == i
        o = got["per_object"][str(i)]
        assert o["count"] == m.sum() and o["epe"] == pytest.approx(err[m].mean(), rel=1e-12)
        assert o["epe_dynamic"] == pytest.approx(err[m & (speed >= thr)].mean(), rel=1e-12)
        assert o["foreground"] == (i not in (0, 3))
    for f in range(len(frames)):
        assert got["per_frame"][str(f)] == pytest.approx(err[F == f].mean(), rel=1e-12)
    # score_flow over the pooled arrays gives the same numbers as the stream
    pooled = M.score_flow(
        np.concatenate([f[0] for f in frames]),
        np.concatenate([f[1] for f in frames]),
        np.concatenate([f[2] for f in frames]),
        fps=30,
        objects=objects,
        frame=np.concatenate([np.full(len(f[0]), i) for i, f in enumerate(frames)]),
    )
    for k in ("epe", "epe_median", "acc_strict", "epe_dynamic", "dynamic_normalized_epe"):
        assert pooled[k] == pytest.approx(got[k], rel=1e-12), k


def test_scorer_keeps_no_per_point_arrays_but_the_errors():
    """What a scorer holds after many frames: group sums (bounded by ids x buckets x 4) and the
    float32 errors: 4 bytes a point, not the pooled float64 predictions and ground truth."""
    rng = np.random.default_rng(0)
    sc = M.FlowScorer(fps=30)
    n = 0
    for i, (p, g, lab) in enumerate(_frames(rng, T=8, n=20000)):
        sc.add(p, g, lab, i)
        n += int((np.isfinite(g).all(1) & (lab >= 0)).sum())
    assert len(sc.groups) <= 5 * 26 * 4
    assert sum(e.nbytes for e in sc.errors) == 4 * n
    assert sc.result()["num_points"] == n
