"""Per-point capture times (taichi_flow.fitting.deskew): a mover seen by two LiDARs at different
times within each sweep, brought to one instant by its motion; checked against brute-force
nearest neighbours, and the AV2 reader's offset_ns and scorer that carry it."""

import numpy as np
import pytest

from capture.geometry import rigid_transform
from capture.sequence import Sequence
from taichi_flow.fitting import deskew
from taichi_flow.fitting.guides.rigid import Guide


def _nn(a, b):
    """Brute force: each row of a's distance to its nearest row of b."""
    return np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)).min(1)


def _two_lidar_pair(v, dt=0.1, seed=0):
    """The back face of a car (a 1.8 x 1.5 m plane across its motion v, m per frame interval) in
    two frames, sampled by one LiDAR ~80 ms after frame 0's timestamp and by the other ~30 ms
    after frame 1's (the first one's view blocked then), plus a static wall sampled over the whole
    interval. A point captured tau after frame t's timestamp lies where the face is at t * dt + tau.
    Returns (points per frame, offsets per frame, the face's points per frame)."""
    rng = np.random.default_rng(seed)
    wall = np.stack([np.full(300, 8.0), rng.uniform(-5, 5, 300), rng.uniform(0, 2, 300)], 1)
    pts, offs = [], []
    for t, tau0 in ((0, 0.08), (1, 0.03)):
        face = np.stack([np.zeros(400), rng.uniform(-0.9, 0.9, 400), rng.uniform(0, 1.5, 400)], 1)
        tau = tau0 + rng.uniform(-0.003, 0.003, len(face))
        pts.append(np.concatenate([face + v[None, :] * (t + tau / dt)[:, None], wall]).astype(np.float32))
        offs.append(np.concatenate([tau, rng.uniform(0, dt, len(wall))]).astype(np.float32))
    return pts, offs, 400


def _guide(flows):
    """A two-frame Guide whose forward guess of frame 0 and backward guess of frame 1 are given."""
    n0, n1 = len(flows[0]), len(flows[1])
    return Guide(
        forward=[flows[0], np.zeros((n1, 3))],
        backward=[np.zeros((n0, 3)), flows[1]],
        wf=[np.ones(n0), np.zeros(n1)],
        wb=[np.zeros(n0), np.ones(n1)],
        clusters=[],
    )


def test_fractions_and_has_times():
    seq = Sequence(
        points=[np.zeros((3, 3), np.float32), np.zeros((2, 3), np.float32)],
        times=np.array([0.0, 0.1]),
        point_data={"time_offset": [np.array([0.0, 0.05, 0.1]), np.array([0.02, 0.08])]},
    )
    assert deskew.has_times(seq)
    fr = deskew.fractions(seq)  # median of all five offsets: 0.05 s
    np.testing.assert_allclose(fr[0], [-0.5, 0.0, 0.5])
    np.testing.assert_allclose(fr[1], [-0.3, 0.3])
    np.testing.assert_allclose(deskew.fractions(seq, ref=0.0)[1], [0.2, 0.8])
    same = Sequence(points=seq.points, times=seq.times, point_data={"time_offset": [np.zeros(3), np.zeros(2)]})
    assert not deskew.has_times(same)
    assert not deskew.has_times(Sequence(points=seq.points, times=seq.times))


def test_velocities_mean_of_the_guesses():
    fw = np.array([[1.0, 0, 0], [2.0, 0, 0], [0, 0, 0]])
    bw = np.array([[-3.0, 0, 0], [0, 0, 0], [0, 1.0, 0]])
    g = Guide(forward=[fw], backward=[bw], wf=[np.array([1.0, 1.0, 0.0])], wb=[np.array([1.0, 0.0, 1.0])], clusters=[])
    np.testing.assert_allclose(deskew.velocities(g)[0], [[2.0, 0, 0], [2.0, 0, 0], [0, -1.0, 0]])
    g0 = Guide(forward=[fw], backward=[bw], wf=[np.zeros(3)], wb=[np.zeros(3)], clusters=[])
    np.testing.assert_array_equal(deskew.velocities(g0)[0], 0.0)


def test_deskew_by_the_true_motion_makes_the_true_motion_match():
    v = np.array([0.8, 0.1, 0.0])
    pts, offs, n = _two_lidar_pair(v)
    seq = Sequence(points=pts, times=np.array([0.0, 0.1]), point_data={"time_offset": offs})
    P0, P1 = (p.astype(np.float64) for p in pts)
    flows = [np.where(np.arange(len(p))[:, None] < n, v, 0.0) for p in pts]
    fr = deskew.fractions(seq)
    (D0, D1), sh = deskew.deskew([P0, P1], _guide([flows[0], -flows[1]]), fr)
    # brute force over motions s * v: on the raw points the face of one LiDAR matches the other
    # LiDAR's face best at s = 1 + (30 - 80) ms / 100 ms = 0.5; de-skewed, at the true motion
    scales = np.linspace(0.2, 1.4, 25)
    raw = [np.median(_nn(P0[:n] + s_ * v, P1[:n])) for s_ in scales]
    fixed = [np.median(_nn(D0[:n] + s_ * v, D1[:n])) for s_ in scales]
    assert scales[int(np.argmin(raw))] == pytest.approx(0.5, abs=0.051)
    assert scales[int(np.argmin(fixed))] == pytest.approx(1.0, abs=0.051)
    assert np.median(_nn(D0[:n] + v, D1[:n])) < 0.1 * np.median(_nn(P0[:n] + v, P1[:n]))
    # the static wall does not move, whatever its capture times
    np.testing.assert_array_equal(D0[n:], P0[n:])
    np.testing.assert_array_equal(sh[1][n:], 0.0)
    # each point moved to the common instant (the median offset), by its own capture time
    ref = float(np.median(np.concatenate(offs)))
    np.testing.assert_allclose(D0[:n], P0[:n] - v * ((offs[0][:n] - ref) / 0.1)[:, None], atol=1e-6)


def test_guided_passes_use_each_pass_on_the_deskewed_frames():
    v = np.array([0.8, 0.0, 0.0])
    pts, offs, n_car = _two_lidar_pair(v, seed=1)
    seq = Sequence(points=pts, times=np.array([0.0, 0.1]), point_data={"time_offset": offs})
    seen = []

    def make(frames):  # a guide that knows the car: the same motion at every pass
        seen.append([f.copy() for f in frames])
        return _guide([np.where(np.arange(len(p))[:, None] < n_car, s * v, 0.0) for p, s in zip(frames, (1, -1))])

    out, g, sh, info = deskew.guided_passes([p.astype(np.float64) for p in pts], seq, make, passes=3)
    assert len(seen) == 3 and info["passes"] == 3
    np.testing.assert_array_equal(seen[0][0], pts[0].astype(np.float64))  # the first pass: the raw frames
    np.testing.assert_allclose(seen[1][0], out[0])  # later passes: the de-skewed ones
    # the two faces' captures 50 ms apart in time less one interval: after it, no gap along x
    gap = np.median(out[1][:n_car, 0]) - np.median(out[0][:n_car, 0])
    assert gap == pytest.approx(v[0], abs=0.01)
    assert 0 < info["moved"] < 1 and info["max_shift"] == pytest.approx(
        max(np.linalg.norm(s, axis=1).max() for s in sh)
    )


def test_a_mover_lost_by_a_later_pass_keeps_its_motion():
    v = np.array([[1.0, 0, 0]])
    old = _guide([np.repeat(v, 4, 0) * [[1], [1], [0], [1]], np.repeat(-v, 3, 0)])
    new = _guide([np.repeat(2 * v, 4, 0) * [[1], [0], [0], [0]], np.zeros((3, 3))])
    new.wf[0][3] = 0.0  # point 3: no guess at all now
    k = deskew._kept(new, old)
    # point 0: the new guess; 1 and 3: lost now, the old one; 2: zero in both
    np.testing.assert_array_equal(k.forward[0][:, 0], [2.0, 1.0, 0.0, 1.0])
    np.testing.assert_array_equal(k.wf[0], [1.0, 1.0, 1.0, 1.0])
    np.testing.assert_array_equal(k.backward[1], np.repeat(-v, 3, 0))  # frame 1 lost all: the old ones
    assert k.kf is None and k.kb is None


def test_av2_reader_carries_offset_ns(tmp_path):
    pa = pytest.importorskip("pyarrow")
    import pyarrow.feather as pf

    from test_av2 import _write_log

    from capture.readers.argoverse import AV2Recording

    pts = [[(2.5, 3.5, 1.0), (20.5, 3.5, 0.0), (2.5, 3.5, 0.1)], [(1.5, 3.5, 1.0)]]
    ts = _write_log(tmp_path, pts, [(0, 0, 0), (1, 0, 0)])
    assert "time_offset" not in AV2Recording(str(tmp_path)).to_sequence().point_data  # no offset_ns: off
    lid = tmp_path / "sensors" / "lidar"
    for t, p, off in zip(ts, pts, ([5_000_000, 60_000_000, 7], [90_000_000])):
        p = np.asarray(p, np.float16)
        table = {"x": p[:, 0], "y": p[:, 1], "z": p[:, 2], "offset_ns": np.asarray(off, np.int32)}
        pf.write_feather(pa.table(table), str(lid / f"{t}.feather"))
    seq = AV2Recording(str(tmp_path)).to_sequence()
    np.testing.assert_array_equal(seq.point_data["keep_index"][0], [0, 1])  # the third point is ground
    np.testing.assert_allclose(seq.point_data["time_offset"][0], [0.005, 0.06], rtol=1e-6)
    np.testing.assert_allclose(seq.point_data["time_offset"][1], [0.09], rtol=1e-6)


class _Linear:
    """A field whose forward flow is A x (model units): where it is queried shows in its flow."""

    def __init__(self, A):
        self.A = np.asarray(A, np.float64)

    def evaluate(self, x, t, d):
        return (np.asarray(x, np.float64) @ self.A.T) * d


def test_av2_scorer_queries_a_deskewed_run_where_it_fitted():
    from taichi_flow.runs.run import Run
    from taichi_flow.scoring.av2 import run_flow_to_label_convention
    from taichi_flow.units import Units

    rng = np.random.default_rng(0)
    p0 = rng.uniform(-10, 10, (50, 3))
    p0[:, 2] = rng.uniform(-2, 2, 50)
    E = np.stack([np.eye(4), np.eye(4)])
    E[0, :3, 3] = [0.5, 0.0, 0.0]  # ego0 -> common (= ego1)
    keep = np.arange(0, 50, 2)
    shift = rng.normal(0, 0.3, (len(keep), 3)).astype(np.float32)
    c0 = rigid_transform(E[0], p0[keep])
    meta = {"common_frame": True, "ego_to_common": E.tolist()}
    pd = {"keep_index": [keep, keep]}
    A = np.diag([0.1, -0.05, 0.0])
    labels = {"points0": p0, "ego_motion": np.linalg.inv(E[1]) @ E[0]}
    outs = []
    for deskewed in (False, True):
        pts = (c0 + shift) if deskewed else c0
        extra = {"deskew_shift": [shift, shift]} if deskewed else {}
        s = Sequence(
            points=[pts.astype(np.float32)] * 2,
            times=np.array([0.0, 0.1]),
            point_data={**pd, **extra},
            meta={**meta, **({"deskewed": True} if deskewed else {})},
        )
        run = Run(
            path=".",
            config={},
            field=_Linear(A),
            units=Units(scale=1.0),
            sequence=s,
            num_frames=2,
            poses=None,
            history=None,
            best_epoch=0,
        )
        outs.append(run_flow_to_label_convention(run, labels, keep_index=keep))
    at = rigid_transform(E[0], p0)
    at[keep] += shift
    want = at @ A.T + rigid_transform(E[0], p0) - p0  # common = ego1
    np.testing.assert_allclose(outs[1], want, atol=1e-5)
    plain = rigid_transform(E[0], p0) @ A.T + rigid_transform(E[0], p0) - p0
    np.testing.assert_allclose(outs[0], plain, atol=1e-5)


def test_off_by_default_and_only_with_times(monkeypatch):
    seq = Sequence(
        points=[np.zeros((2, 3), np.float32)] * 2,
        times=np.array([0.0, 0.1]),
        point_data={"time_offset": [np.array([0.0, 0.05])] * 2},
    )
    assert not deskew.ENABLED and not deskew.applies(seq)
    monkeypatch.setattr(deskew, "ENABLED", True)
    assert deskew.applies(seq)
    assert not deskew.applies(Sequence(points=seq.points, times=seq.times))


def test_a_fit_deskews_where_enabled(monkeypatch, ti32):
    """A fit of a box seen by two 'LiDARs' 20 ms apart: with de-skew on, the run's points are the
    raw ones moved by the shifts it records, the box's by its guessed motion x its capture time
    less the reference, the static slab's not at all; the fitted points are one motion apart."""
    from taichi_flow.fitting.loop import FitConfig, fit

    rng = np.random.default_rng(0)
    move = np.array([0.20, 0.05, 0.0])
    pts, offs = [], []
    for t in range(2):
        p = rng.uniform(-0.05, 0.05, (700, 3))
        ax = rng.integers(0, 3, 700)
        p[np.arange(700), ax] = np.where(rng.random(700) < 0.5, -0.05, 0.05)
        tau = np.where(np.arange(700) % 2 == 0, 0.02, 0.04)
        box = p + np.array([-0.2, 0.0, 0.8]) + np.outer(t + tau / 0.1, move)
        slab = np.column_stack([rng.uniform(-0.3, 0.3, 2300), rng.uniform(-0.2, 0.2, 2300), np.full(2300, 1.0)])
        pts.append(np.concatenate([box, slab]).astype(np.float32))
        offs.append(np.concatenate([tau, rng.uniform(0, 0.1, 2300)]).astype(np.float32))
    seq = Sequence(points=pts, times=np.array([0.0, 0.1]), point_data={"time_offset": offs})
    cfg = dict(preset="tabletop", field="grid", progress=False, arch="cpu", max_steps=20, guide="rigid")
    monkeypatch.setattr(deskew, "ENABLED", True)
    res = fit(seq, FitConfig(**cfg))
    s = res.sequence
    assert s.meta.get("deskewed") and res.history["guide"]["deskew"]["passes"] == deskew.PASSES
    for t in range(2):
        sh = s.point_data["deskew_shift"][t]
        np.testing.assert_allclose(s.points[t], pts[t] + sh, atol=1e-6)
        # the slab: barely moved (its random fragments get small guesses, tests/test_guide_fit.py)
        mag = np.linalg.norm(sh, axis=1)
        assert np.median(mag[700:]) < 0.1 * np.mean(mag[:700]), (np.median(mag[700:]), np.mean(mag[:700]))
    # the box: its two copies 20 ms apart (4 cm in x) are one after the shift
    b0 = s.points[0][:700]
    gap = lambda b: abs(np.median(b[0::2, 0]) - np.median(b[1::2, 0]))  # noqa: E731
    assert gap(pts[0][:700]) > 0.008 and gap(b0) < 0.3 * gap(pts[0][:700])
    monkeypatch.setattr(deskew, "ENABLED", False)
    plain = fit(seq, FitConfig(**cfg))
    assert "deskew" not in plain.history["guide"] and "deskew_shift" not in plain.sequence.point_data
    np.testing.assert_array_equal(plain.sequence.points[0], pts[0])
