"""The flow confidence (taichi_flow/analysis/confidence.py) against exact answers: a field that
is exactly right on a synthetic pair is confident everywhere, one perturbed on a region is not
there; the free-space test on a plane; AUROC against a brute-force pair count; sparsification
against a sort; track confidence accumulated from the query frame."""

import itertools

import numpy as np
import pytest

from capture.sequence import Sequence
from taichi_flow.analysis import confidence as C
from taichi_flow.units import Units

UNITS = Units(scale=35.0)
TAU = 0.01  # the tabletop preset's relaxed threshold
RADIUS = 0.04
V = np.array([0.004, -0.002, 0.002])  # m per frame (half the tabletop relaxed threshold)


class NumpyField:
    """f(x, t, d) = d V (+ an error ``bump`` on the forward flow where x > ``edge``), model units."""

    def __init__(self, bump=None, edge=0.0):
        self.bump = None if bump is None else np.asarray(bump, np.float64)
        self.edge = edge

    def evaluate(self, x, t, d):
        x = np.asarray(x, np.float64)
        f = np.tile(np.sign(d) * V * UNITS.scale, (len(x), 1))
        if self.bump is not None and d > 0:
            f[UNITS.to_metres(x)[:, 0] > self.edge] += self.bump * UNITS.scale
        return f


def plane_points(n=40, z=1.0, spacing=0.004):
    g = (np.arange(n) - n / 2) * spacing
    xx, yy = np.meshgrid(g, g, indexing="ij")
    return np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, z)], 1)


def pair_sequence(frames=2, K=None):
    p0 = plane_points()
    pts = [(p0 + k * V).astype(np.float32) for k in range(frames)]
    return Sequence(points=pts, times=np.arange(frames) / 10.0, intrinsics=K)


def test_exact_field_is_confident_everywhere():
    seq = pair_sequence()
    (conf,), (sig,) = C.sequence_confidence(NumpyField(), UNITS, seq, tau=TAU, radius=RADIUS, with_signals=True)
    assert conf.shape == (len(seq.points[0]),) and conf.dtype == np.float32
    np.testing.assert_allclose(sig["cycle"], 0.0, atol=1e-6)
    np.testing.assert_allclose(sig["chamfer"], 0.0, atol=1e-5)
    np.testing.assert_allclose(sig["spread"], 0.0, atol=1e-6)
    assert np.all(sig["count"] >= 1)
    assert conf.min() > 0.9


def test_perturbed_region_is_not_confident_there():
    seq = pair_sequence()
    field = NumpyField(bump=[0.0, 0.0, 0.05], edge=0.02)  # 5 cm off the surface where x > 2 cm
    (conf,), (sig,) = C.sequence_confidence(field, UNITS, seq, tau=TAU, radius=RADIUS, with_signals=True)
    bad = seq.points[0][:, 0] > 0.02
    assert bad.any() and (~bad).any()
    np.testing.assert_allclose(sig["cycle"][bad], 0.05, atol=1e-5)  # the backward field does not undo it
    assert conf[bad].max() < 0.5
    far = seq.points[0][:, 0] < 0.0  # away from the region's border (the spread rises there)
    assert conf[far].min() > 0.9
    assert C.auroc(1.0 - conf, bad) > 0.99


def test_free_space_states_on_a_plane():
    K = np.array([[300.0, 0, 32], [0, 300.0, 24], [0, 0, 1]])
    depth = np.full((48, 64), 1.0)
    depth[:, :8] = 0.0  # no return on the left
    pts = np.array([[0, 0, 0.9], [0, 0, 1.005], [0, 0, 1.1], [5.0, 0, 1.0], [-0.09, 0, 1.0]])
    gap, state = C.free_space(pts, depth, K, tol=0.02)
    np.testing.assert_array_equal(state, [-1, 0, 1, 2, 2])
    np.testing.assert_allclose(gap[:3], [-0.1, 0.005, 0.1], atol=1e-9)
    assert np.isnan(gap[3:]).all()
    _, none = C.free_space(pts, None, None)
    assert np.all(none == 2)


def test_free_space_lowers_the_confidence_of_a_point_in_front():
    K = np.array([[300.0, 0, 32], [0, 300.0, 24], [0, 0, 1]])
    seq = pair_sequence(K=K)
    field = NumpyField(bump=[0.0, 0.0, -0.2], edge=0.02)  # pulled 20 cm towards the camera
    depth = np.full((48, 64), 1.0 + V[2])
    (c_with,), (sig,) = C.sequence_confidence(
        field, UNITS, seq, tau=TAU, radius=RADIUS, depths=[depth, depth], with_signals=True
    )
    (c_without,) = C.sequence_confidence(field, UNITS, seq, tau=TAU, radius=RADIUS)
    bad = seq.points[0][:, 0] > 0.02
    seen = bad & (sig["free_space"] == -1)
    assert seen.sum() > 0.5 * bad.sum()
    assert np.all(c_with[seen] <= c_without[seen])


def test_aperture_is_near_zero_on_a_line_and_near_one_on_a_patch():
    line = np.stack([np.zeros(300), np.arange(300) * 0.002, np.ones(300)], 1)
    patch = plane_points()
    strip = patch[np.abs(patch[:, 0]) < 0.003]  # 2 points wide, 16 cm long
    probe = np.array([[0.0, 0.3, 1.0]])
    assert C.aperture(probe, line)[0] < 1e-6
    assert C.aperture(np.array([[0.0, 0.0, 1.0]]), patch)[0] > 0.8
    assert C.aperture(np.array([[0.0, 0.0, 1.0]]), strip)[0] < 0.05
    assert np.isnan(C.aperture(probe, line[:4])).all()  # every second point: 2 < 3


def test_a_vector_on_a_thin_pole_is_less_sure_than_one_on_an_open_patch():
    """Both exactly right and alike in every other signal; along the pole a Chamfer objective
    cannot pin the motion, so its vectors lose the aperture term's share of the confidence."""
    plane = plane_points()
    pole = np.stack([np.full(200, 0.5), (np.arange(200) - 100) * 0.002, np.ones(200)], 1)
    p0 = np.vstack([plane, pole])
    seq = Sequence(points=[p0.astype(np.float32), (p0 + V).astype(np.float32)], times=np.array([0.0, 0.1]))
    (conf,), (sig,) = C.sequence_confidence(NumpyField(), UNITS, seq, tau=TAU, radius=RADIUS, with_signals=True)
    on_pole = np.arange(len(p0)) >= len(plane)
    inner = ~on_pole & (np.abs(p0[:, :2]).max(1) < 0.04)
    assert sig["aperture"][on_pole].max() < 0.01 and sig["aperture"][inner].min() > 0.5
    assert conf[on_pole].max() < conf[inner].min()
    neutral = dict(sig, aperture=np.ones(len(p0)))  # the same signals with a round neighbourhood
    assert np.all(C.confidence(sig, TAU)[on_pole] < C.confidence(neutral, TAU)[on_pole])


def test_aperture_from_given_points_takes_the_nearest_ones():
    seq = pair_sequence()
    p = seq.points[0].astype(np.float64)
    given = (np.array([[-1.0, 0.0, 1.0], [0.999, 0.0, 1.0]]), np.array([0.1, 0.9]))  # x = 0: the second
    sig = C.pair_signals(NumpyField(), UNITS, 2, 0, p, seq.points[1], radius=RADIUS, aperture_from=given)
    np.testing.assert_array_equal(sig["aperture"], np.where(p[:, 0] < 0, 0.1, 0.9))


def test_track_occlusion_marks_points_behind_the_surface():
    K = np.array([[300.0, 0, 32], [0, 300.0, 24], [0, 0, 1]])
    depth = np.full((48, 64), 1.0)
    tr = np.array([[[0, 0, 1.0], [0, 0, 1.2], [0, 0, 0.7]], [[0, 0, 1.3], [0, 0, 1.01], [np.nan] * 3]])
    occ = C.track_occlusion(tr, [depth, depth], K)
    np.testing.assert_array_equal(occ, [[False, True, False], [True, False, False]])


def test_auroc_matches_a_brute_force_pair_count():
    rng = np.random.default_rng(3)
    for n in (2, 7, 40):
        score = rng.integers(0, 5, n).astype(float)  # ties on purpose
        pos = rng.random(n) < 0.4
        pos[0], pos[1] = True, False
        wins = sum(1.0 if a > b else 0.5 if a == b else 0.0 for a, b in itertools.product(score[pos], score[~pos]))
        assert C.auroc(score, pos) == pytest.approx(wins / (pos.sum() * (~pos).sum()))
    assert np.isnan(C.auroc([1.0, 2.0], [True, True]))


def test_sparsification_against_a_sort():
    rng = np.random.default_rng(0)
    err = rng.random(100)
    sp = C.sparsification(err, -err)  # confidence ordered exactly as the oracle
    np.testing.assert_allclose(sp["kept"], sp["oracle"])
    np.testing.assert_allclose(sp["oracle"], [np.sort(err)[:50].mean(), np.sort(err)[:80].mean(), err.mean()])
    worst = C.sparsification(err, err)
    assert worst["kept"][0] > worst["oracle"][0] and worst["kept"][2] == pytest.approx(err.mean())


def test_logistic_is_bounded_and_fit_recovers_the_side():
    X = np.linspace(-5, 5, 201)[:, None]
    wrong = X[:, 0] > 0.5
    b = C.fit_coefficients(X, wrong)
    assert b[1] < 0  # larger feature -> less confident
    c = C.logistic(np.array([[-1e6], [1e6]]), b)
    assert np.all((c >= 0) & (c <= 1)) and c[0] > 0.99 and c[1] < 0.01


def test_track_confidence_is_one_at_the_query_frame_and_falls_along_bad_steps():
    seq = pair_sequence(frames=4)
    T, Q = 4, 5
    q = np.array([0, 1, 3, 2, 0])
    tr = np.stack([seq.points[k][[0, 10, 20, 30, 1599]] for k in range(T)])  # the exact tracks
    good = C.track_confidence(NumpyField(), UNITS, seq, tr, q, tau=TAU, radius=RADIUS)
    assert good.shape == (T, Q) and good.dtype == np.float32
    np.testing.assert_array_equal(good[q, np.arange(Q)], 1.0)
    assert good.min() > 0.5
    for j in range(Q):  # non-increasing away from the query frame
        assert np.all(np.diff(good[q[j] :, j]) <= 1e-6) and np.all(np.diff(good[: q[j] + 1, j]) >= -1e-6)
    bad = C.track_confidence(NumpyField(bump=[0, 0, 0.05], edge=-1.0), UNITS, seq, tr, q, tau=TAU, radius=RADIUS)
    assert bad[-1, 0] < 0.5 * good[-1, 0]
    np.testing.assert_array_equal(bad[q, np.arange(Q)], 1.0)


# ---- a fitted run: flow.npz, tracks.npz, the API ---------------------------------------------
@pytest.fixture(scope="module")
def fitted(small_recording, tmp_path_factory):
    import taichi_flow
    from taichi_flow.app import pipeline
    from taichi_flow.fitting.loop import FitConfig

    seq, rec = pipeline.open_input(small_recording, fit_cap=600)
    res = taichi_flow.fit(seq, FitConfig(preset="tabletop", field="grid", max_steps=20, progress=False, arch="cpu"))
    out = str(tmp_path_factory.mktemp("conf") / "run")
    res.save(out)
    return taichi_flow.load_run(out), rec


def test_flow_file_and_api_carry_the_confidence(fitted):
    from taichi_flow.app import pipeline

    run, rec = fitted
    T = run.num_frames
    with np.load(pipeline.write_flow_file(run, rec)) as f:
        keys = set(f.files)
        assert {f"confidence_{i:06d}" for i in range(T - 1)} <= keys and f"confidence_{T - 1:06d}" not in keys
        for i in (0, T - 2):
            c = f[f"confidence_{i:06d}"]
            assert c.dtype == np.float32 and c.shape == (len(f[f"points_{i:06d}"]),)
            assert np.all((c >= 0) & (c <= 1))
            flow, conf = run.flow(i, with_confidence=True)
            np.testing.assert_allclose(flow, f[f"flow_{i:06d}"], atol=1e-6)
            np.testing.assert_allclose(conf, c, atol=1e-5)
    _, back = run.flow(2, direction=-1, with_confidence=True)
    assert back.shape == (len(run.sequence.points[2]),)
    with pytest.raises(ValueError, match="no frame"):
        run.flow(T - 1, with_confidence=True)


def test_tracks_file_carries_an_accumulated_confidence(fitted, tmp_path):
    from taichi_flow.app import pipeline

    run, rec = fitted
    q = np.array([0, 2, run.num_frames - 1] * 4)
    pts = np.stack([run.sequence.points[int(f)][k] for k, f in enumerate(q)]).astype(np.float64)
    with np.load(pipeline.write_tracks_file(run, pts, q, recording=rec, out=str(tmp_path / "tracks.npz"))) as t:
        c, occ, vis = t["confidence"], t["occluded"], t["visible"]
    assert occ.shape == vis.shape == c.shape and occ.dtype == bool
    assert not np.any(occ & vis)  # behind the surface is never seen
    assert c.shape == (run.num_frames, len(q)) and c.dtype == np.float32
    np.testing.assert_array_equal(c[q, np.arange(len(q))], 1.0)
    assert np.all((c >= 0) & (c <= 1))


def test_export_has_a_confidence_column_and_drops_labels_below_min_confidence(fitted, tmp_path):
    from taichi_flow.app import pipeline
    from taichi_flow.app.cli import build_parser
    from taichi_flow.runs import export as X

    run, rec = fitted
    pipeline.write_flow_file(run, rec)
    with np.load(run.file("flow.npz")) as f:
        c0 = f["confidence_000000"]
    cut = float(np.median(c0))
    out = X.export_run(run.path, str(tmp_path / "all"), fmt="npz", tracks=False)
    with np.load(f"{out}/frame_000000.npz") as t:
        np.testing.assert_array_equal(t["confidence"], c0)
        assert t["flow_is_valid"].all()
    out = X.export_run(run.path, str(tmp_path / "sure"), fmt="npz", tracks=False, min_confidence=cut)
    with np.load(f"{out}/frame_000000.npz") as t:
        np.testing.assert_array_equal(t["flow_is_valid"], c0 >= cut)
        assert np.all(t["flow"][~t["flow_is_valid"]] == 0)
        assert len(t["points"]) == len(c0)  # the points stay, their labels go
    a = build_parser().parse_args(["export", "RUN", "--out", "OUT", "--min-confidence", "0.7"])
    assert a.min_confidence == 0.7


def test_summary_gives_the_fraction_of_confident_vectors():
    from taichi_flow.analysis.summary import format_summary, run_summary

    flow = {
        "flow_000000": np.full((4, 3), 0.01),
        "confidence_000000": np.array([0.9, 0.2, 0.6, 0.7], np.float32),
        "flow_000001": np.zeros((2, 3)),
        "confidence_000001": np.array([0.1, 0.95], np.float32),
    }
    s = run_summary(flow=flow, num_frames=3)
    assert s["confident_fraction"] == pytest.approx(4 / 6) and s["confident_threshold"] == C.CONFIDENT
    assert "66.7 % of the flow vectors above 0.5" in format_summary(s)
    assert "confident_fraction" not in run_summary(flow={"flow_000000": np.zeros((3, 3))}, num_frames=2)


def test_viewer_puts_unsure_arrows_apart_and_keys_them(tmp_path):
    pytest.importorskip("rerun")
    from test_viz import T, _read, _scene
    from taichi_flow.viz.recording import write_recording

    seq, flow, tracks, *_ = _scene(poses=False)
    seq = Sequence(points=seq.points, times=seq.times)
    tracks = {**tracks, "visible": np.ones_like(tracks["visible"])}
    tracks["confidence"] = np.tile(np.linspace(0, 1, tracks["visible"].shape[1], dtype=np.float32), (T, 1))
    conf = {}
    for i in range(T - 1):
        c = np.linspace(0.0, 1.0, len(flow[f"flow_{i:06d}"])).astype(np.float32)
        conf[i] = flow[f"confidence_{i:06d}"] = c
    path = write_recording(tmp_path / "c.rrd", seq, flow=flow, tracks=tracks, min_speed=0.0)
    _, ents = _read(path)
    plain = {k: v for k, v in tracks.items() if k != "confidence"}
    _, ents0 = _read(write_recording(tmp_path / "p.rrd", seq, flow=flow, tracks=plain, min_speed=0.0))

    def rgb(e):
        c = np.asarray(e["/world/tracks"]["LineStrips3D:colors"][1], np.uint32)
        return np.stack([(c >> 24) & 0xFF, (c >> 16) & 0xFF, (c >> 8) & 0xFF], 1).astype(float)

    k = 0.3 + 0.7 * tracks["confidence"][1]
    np.testing.assert_allclose(rgb(ents), np.rint(rgb(ents0) * k[:, None]), atol=1)  # dimmed as unsure
    for i in range(T - 1):
        sure = ents["/world/flow"]["Arrows3D:vectors"][i]
        unsure = ents["/world/flow_unsure"]["Arrows3D:vectors"][i]
        assert len(sure) == int((conf[i] >= C.CONFIDENT).sum()) and len(unsure) == int((conf[i] < C.CONFIDENT).sum())
    about = next(iter(ents["/about"]["TextDocument:text"].values()))
    assert "flow_unsure" in str(about) and "dimmer as its confidence falls" in str(about)


def test_full_res_flow_file_has_a_confidence_image(fitted):
    from taichi_flow.app import pipeline

    run, rec = fitted
    with np.load(pipeline.write_flow_file(run, rec, full_res=True)) as f:
        img, ci = f["flow_image_000000"], f["confidence_image_000000"]
        assert ci.shape == img.shape[:2] and ci.dtype == np.float32
        np.testing.assert_array_equal(np.isfinite(ci), np.isfinite(img).all(-1))
        assert np.all((ci[np.isfinite(ci)] >= 0) & (ci[np.isfinite(ci)] <= 1))
        assert f"confidence_image_{run.num_frames - 1:06d}" not in f.files


def test_ply_and_track_tables_carry_the_confidence(fitted, tmp_path):
    import csv

    from taichi_flow.app import pipeline
    from taichi_flow.runs import export as X

    run, rec = fitted
    pipeline.write_flow_file(run, rec)
    q = np.zeros(6, int)
    pipeline.write_tracks_file(run, run.sequence.points[0][:6].astype(np.float64), q, recording=rec)
    out = X.export_run(run.path, str(tmp_path / "ply"), fmt="ply")
    raw = open(f"{out}/flow_000000.ply", "rb").read()
    head, body = raw.split(b"end_header\n", 1)
    props = [ln.split()[1:] for ln in head.decode().splitlines() if ln.startswith("property")]
    a = np.frombuffer(body, np.dtype([(n, {"float": "<f4", "uchar": "u1"}[ty]) for ty, n in props]))
    with np.load(run.file("flow.npz")) as f, np.load(run.file("tracks.npz")) as t:
        np.testing.assert_array_equal(a["confidence"], f["confidence_000000"])
        conf, occ = t["confidence"], t["occluded"]
    out = X.export_run(run.path, str(tmp_path / "csv"), fmt="csv")
    rows = list(csv.DictReader(open(f"{out}/tracks.csv")))
    got = np.array([[float(r["confidence"]), int(r["occluded"])] for r in rows])
    fr, tk = np.array([int(r["frame"]) for r in rows]), np.array([int(r["track"]) for r in rows])
    np.testing.assert_allclose(got[:, 0], conf[fr, tk], rtol=1e-5)
    np.testing.assert_array_equal(got[:, 1], occ[fr, tk])
