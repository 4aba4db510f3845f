"""A fitted run's recording.rrd, opened in the real Rerun viewer (``rerun --headless`` on
127.0.0.1, software Vulkan on a machine without a GPU), looks right at the first and last frame:
no view reports a problem, the 3-D view is the RGB point cloud (its hues are the colour images',
not a depth colormap's), the colour view shows the colour image, the per-frame plot has curves.

The viewer needs a Vulkan driver; ``make test`` installs Mesa's (Debian ``mesa-vulkan-drivers``).
The test is skipped only when no Vulkan driver is installed at all (a set-up without root); with
one, a viewer that does not start fails the test.
"""

import os

import numpy as np
import pytest

pytestmark = pytest.mark.slow


def vulkan_drivers():
    """The Vulkan ICD files installed (Mesa's lavapipe among them once mesa-vulkan-drivers is)."""
    import glob

    return [p for d in ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d") for p in glob.glob(os.path.join(d, "*.json"))]


def hue_hist(rgb, bins=18):
    """Normalised histogram of the hues of the clearly coloured pixels (saturation and value >=
    0.25) of an (N, 3) or (H, W, 3) uint8 RGB array; also returns how many pixels counted."""
    import cv2

    px = np.asarray(rgb, np.uint8).reshape(-1, 1, 3)
    hsv = cv2.cvtColor(px, cv2.COLOR_RGB2HSV_FULL).reshape(-1, 3).astype(np.float64)
    keep = (hsv[:, 1] >= 64) & (hsv[:, 2] >= 64)
    h, _ = np.histogram(hsv[keep, 0], bins=bins, range=(0, 256))
    return h / max(h.sum(), 1), int(keep.sum())


def image_region(shot, background_tol=12):
    """Bounding box (r0, r1, c0, c1) of the pixels of a 2-D view screenshot that differ from its
    background (the colour of the corner pixel)."""
    bg = shot[0, 0].astype(int)
    diff = np.abs(shot.astype(int) - bg).max(-1) > background_tol
    rows, cols = np.nonzero(diff.any(1))[0], np.nonzero(diff.any(0))[0]
    return rows[0], rows[-1] + 1, cols[0], cols[-1] + 1


@pytest.fixture(scope="module")
def truth_run(small_recording, tmp_path_factory):
    """recording.rrd of the 6-frame synthetic recording, written by ``viz.write_recording`` from
    its exact ground truth: the flow is the true flow at the fitted points plus seeded 1 mm noise
    (scored against the truth for the per-frame EPE), the tracks are gt/tracks.npz. NumPy only:
    no fit, so the test looks at the viewer, not at the optimiser."""
    import capture
    from capture.groundtruth import load_gt
    from taichi_flow.scoring import metrics as M
    from taichi_flow.viz.recording import write_recording

    rec = capture.open(small_recording)
    seq = rec.to_sequence(seed=0)
    gt = load_gt(small_recording)
    rng = np.random.default_rng(5)
    T = len(seq)
    flow, labels, pred, true, lab = {}, [], [], [], []
    for i in range(T):
        f, l = gt.sample(i, seq.pixels[i])
        labels.append(l.astype(np.int32))
        if i < T - 1:
            ok = np.isfinite(f).all(1)
            noisy = np.where(ok[:, None], f, 0) + rng.normal(0, 0.001, f.shape)
            flow[f"points_{i:06d}"], flow[f"flow_{i:06d}"] = seq.points[i], noisy.astype(np.float32)
            pred.append(noisy[ok])
            true.append(f[ok])
            lab.append(l[ok])
    metrics = {"flow": M.score_flow(pred, true, lab, fps=seq.fps, objects=gt.objects)}
    tracks = {k: gt.tracks[k] for k in ("points", "visible", "label")}
    history = {
        "step_cost": list(np.linspace(5, 2, 40)),
        "epoch_cost": list(np.linspace(4.8, 2.1, 20)),
        "epoch_steps": [2] * 20,
        "stop_reason": "max_steps",
    }
    path = write_recording(
        tmp_path_factory.mktemp("viewer") / "recording.rrd",
        seq,
        flow=flow,
        tracks=tracks,
        history=history,
        recording=rec,
        labels=labels,
        class_names=gt.object_names(),
        metrics=metrics,
    )
    return path, rec


@pytest.fixture(scope="module")
def fitted_run(small_recording, tmp_path_factory):
    """A 30-step grid fit of the 6-frame synthetic recording with its results (flow, tracks,
    metrics, cost.png, recording.rrd) as `taichi-flow fit` writes them."""
    import taichi_flow
    from taichi_flow.app import pipeline
    from taichi_flow.fitting.loop import FitConfig, fit

    out = str(tmp_path_factory.mktemp("fit") / "run")
    seq, rec = pipeline.open_input(small_recording)
    fit(
        seq,
        FitConfig(preset="tabletop", field="grid", max_steps=30, max_points=2000, progress=False, arch="cpu"),
        out=out,
    )
    run = taichi_flow.load_run(out)
    said = []
    pipeline.write_results(run, rec, gt_path=small_recording, say=said.append)
    return out, said


def test_fit_writes_summary_and_cost_curve(fitted_run):
    import cv2

    out, said = fitted_run
    text = said[0]
    assert "stopped by max_steps, 30 steps" in text and "of points move" in text and "visible in the last frame" in text
    assert "EPE" in text  # the input has ground truth
    img = cv2.imread(os.path.join(out, "cost.png"))
    assert img is not None and img.shape == (360, 640, 3)
    orange = np.abs(img[..., ::-1].astype(int) - [255, 170, 40]).max(-1) < 40  # the per-epoch curve
    assert orange.sum() > 300
    assert os.path.exists(os.path.join(out, "recording.rrd"))


def test_recording_in_the_real_viewer(truth_run):
    from taichi_flow.viz.viewer import HeadlessViewer, ViewerUnavailable, recording_frames
    from taichi_flow.viz.recording import SERIES

    path, rec = truth_run
    try:
        viewer = HeadlessViewer(size="1280x720")
    except ViewerUnavailable as e:
        if vulkan_drivers():  # a driver is there: the viewer must start, or something is wrong
            raise
        pytest.skip(f"no Vulkan driver here (the set-up of `make test` installs mesa-vulkan-drivers as root): {e}")
    with viewer:
        st = viewer.open(path)
        first, last = recording_frames(st)
        assert (first, last) == (0, len(rec) - 1)
        for frame in (first, last):
            viewer.seek(frame)
            viewer.screenshot()  # the software renderer's first frame after a seek may lag
            st = viewer.state()
            assert st.recordings[0].current_timeline == "frame" and st.recordings[0].current_time == frame
            views = {v.name: v for v in st.views if v.visible}
            assert {"scene", "colour", "about"} | {SERIES[k][0] for k in SERIES} <= set(views)
            for v in views.values():
                assert not v.reports, f"frame {frame}: view {v.name!r} reports {[r.summary for r in v.reports]}"
            color = np.asarray(rec[frame].color)

            # 3-D: the hues of the RGB points, not those of a depth colormap (the back-projected
            # depth is hidden by default).
            shot = viewer.screenshot(views["scene"].view_id)
            h3, n3 = hue_hist(shot)
            hc, _ = hue_hist(color)
            import cv2

            d = np.asarray(rec[frame].depth, np.float64)
            turbo = cv2.applyColorMap(
                np.clip((d - d[d > 0].min()) / np.ptp(d[d > 0]) * 255, 0, 255).astype(np.uint8), cv2.COLORMAP_TURBO
            )[..., ::-1]
            ht, _ = hue_hist(turbo)
            dist_color, dist_turbo = np.abs(h3 - hc).sum(), np.abs(h3 - ht).sum()
            assert n3 > 5000, f"frame {frame}: the 3-D view has only {n3} coloured pixels"
            assert dist_color < 0.6 and dist_color < dist_turbo - 0.3, (frame, dist_color, dist_turbo)

            # Colour view: the colour image, scaled to fit.
            # The software renderer may hand back a frame taken mid-layout (seen once on a fresh
            # clone: a region 411 x 246 for a 4:3 image): up to 5 screenshots, until the image's
            # region has the image's aspect; the assertions below are unchanged.
            for _attempt in range(5):
                shot = viewer.screenshot(views["colour"].view_id)
                r0, r1, c0, c1 = image_region(shot)
                if abs((c1 - c0) / (r1 - r0) - color.shape[1] / color.shape[0]) < 0.05:
                    break
            crop = cv2.resize(shot[r0:r1, c0:c1], (color.shape[1], color.shape[0]), interpolation=cv2.INTER_AREA)
            err = np.abs(crop.astype(int) - color.astype(int)).mean()
            corr = np.corrcoef(crop.mean(-1).ravel(), color.mean(-1).ravel())[0, 1]
            assert abs((c1 - c0) / (r1 - r0) - color.shape[1] / color.shape[0]) < 0.05
            assert err < 20 and corr > 0.9, (frame, err, corr)

            # Per-frame plots, one view each: each series' colour draws a curve in its own view.
            for key in ("epe_mm", "moving_pct", "visible_tracks_pct"):
                shot = viewer.screenshot(views[SERIES[key][0]].view_id)
                n = int((np.abs(shot.astype(int) - SERIES[key][1]).max(-1) < 40).sum())
                assert n > 150, f"frame {frame}: the per-frame plot's {key} curve has {n} pixels"


# ---- a table-removed scene at the default camera: the motion is visible, each plot has its scale

MAGENTA = np.array([255, 0, 255], np.uint8)


def flow_pixels(shot):
    """Pixels in the flow arrows' colours (the cyan ramp of viz.speed_colors: teal to near-white)."""
    r, g, b = (shot[..., k].astype(int) for k in range(3))
    return (g > r + 35) & (b > r + 35) & (np.abs(g - b) < 70) & (g > 80)


def magenta_pixels(shot):
    r, g, b = (shot[..., k].astype(int) for k in range(3))
    return (r > 150) & (b > 150) & (g < 100)


@pytest.fixture(scope="module")
def table_removed(small_recording, tmp_path_factory):
    """Two recordings of the 6-frame synthetic scene fitted as the plain `fit` reads RGB-D (the
    table plane removed): ``motion.rrd`` with the true flow (+1 mm noise), tracks, scores and a
    cost history, and ``movers.rrd``, the same points with no flow and the moving points painted
    magenta, which shows where the movers are on screen at the same default camera."""
    import capture
    from capture.groundtruth import load_gt
    from capture.sequence import Sequence
    from taichi_flow.scoring import metrics as M
    from taichi_flow.analysis.summary import MIN_SPEED
    from taichi_flow.viz.recording import write_recording

    rec = capture.open(small_recording)
    seq = rec.to_sequence(seed=0, remove_plane=True)
    assert seq.meta["preprocessing"]["remove_plane"]
    gt = load_gt(small_recording)
    rng = np.random.default_rng(5)
    T = len(seq)
    flow, pred, true, lab, moving, colors = {}, [], [], [], [], []
    for i in range(T):
        f, l = gt.sample(i, seq.pixels[i])
        ok = np.isfinite(f).all(1)
        mv = ok & (np.linalg.norm(np.where(ok[:, None], f, 0), axis=1) >= MIN_SPEED)
        moving.append(mv)
        c = np.array(seq.colors[i])
        c[mv] = MAGENTA
        colors.append(c)
        if i < T - 1:
            noisy = np.where(ok[:, None], f, 0) + rng.normal(0, 0.001, f.shape)
            flow[f"points_{i:06d}"], flow[f"flow_{i:06d}"] = seq.points[i], noisy.astype(np.float32)
            pred.append(noisy[ok])
            true.append(f[ok])
            lab.append(l[ok])
    metrics = {"flow": M.score_flow(pred, true, lab, fps=seq.fps, objects=gt.objects)}
    tracks = {k: gt.tracks[k] for k in ("points", "visible", "label")}
    history = {
        "step_cost": list(np.linspace(5, 2, 40)),
        "epoch_cost": list(np.linspace(4.8, 2.1, 20)),
        "epoch_steps": [2] * 20,
        "stop_reason": "max_steps",
    }
    root = tmp_path_factory.mktemp("removed")
    a = write_recording(
        root / "motion.rrd", seq, flow=flow, tracks=tracks, history=history, recording=rec, metrics=metrics
    )
    painted = Sequence(
        points=seq.points,
        times=seq.times,
        colors=colors,
        pixels=seq.pixels,
        intrinsics=seq.intrinsics,
        image_size=seq.image_size,
        poses=seq.poses,
        source=seq.source,
        meta=seq.meta,
    )
    b = write_recording(root / "movers.rrd", painted, recording=rec, metrics=metrics)
    return a, b, moving, flow, metrics


def _open_viewer():
    from taichi_flow.viz.viewer import HeadlessViewer, ViewerUnavailable

    try:
        return HeadlessViewer(size="1280x720")
    except ViewerUnavailable as e:
        if vulkan_drivers():
            raise
        pytest.skip(f"no Vulkan driver here (the set-up of `make test` installs mesa-vulkan-drivers as root): {e}")


def _scene_shot(viewer, path, frame):
    st = viewer.open(path)
    viewer.seek(frame)
    viewer.screenshot()
    views = {v.name: v for v in viewer.state().views if v.visible}
    for _ in range(2):  # the software renderer may lag a seek by a frame
        viewer.screenshot(views["scene"].view_id)
    return viewer.screenshot(views["scene"].view_id), views, st


def test_motion_visible_at_the_default_camera_of_a_table_removed_scene(table_removed):
    """At the default camera (nothing moved by hand), the moving points' flow arrows are on
    screen over the movers: many pixels in the flow's colours that the same scene without flow
    does not have, nearly all where the movers are (found from the painted twin recording).
    The removed table is drawn (dimmed): the scene without it has far fewer lit pixels."""
    import cv2

    motion, movers, moving, _, _ = table_removed
    frame = 2
    assert moving[frame].sum() > 100  # the scene has movers at this frame
    with _open_viewer() as viewer:
        shot_a, views, _ = _scene_shot(viewer, motion, frame)
        shot_b, _, _ = _scene_shot(viewer, movers, frame)
    assert shot_a.shape == shot_b.shape
    where = magenta_pixels(shot_b)
    assert where.sum() > 200, f"the painted movers cover only {where.sum()} pixels at the default camera"
    near = cv2.dilate(where.astype(np.uint8), np.ones((25, 25), np.uint8)) > 0
    new = flow_pixels(shot_a) & ~flow_pixels(shot_b)  # what the flow adds in its colours
    n_new, n_over = int(new.sum()), int((new & near).sum())
    assert n_new > 300, f"only {n_new} flow-coloured pixels at the default camera"
    assert n_over >= 0.8 * n_new, f"{n_over} of {n_new} flow pixels lie over the movers"
    # and they read as arrows, not a tint: they stick out of the movers' silhouettes (measured:
    # 976 such pixels with the drawn arrow gain, 422 with arrows as long as the motion)
    sil = cv2.dilate(where.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert (new & ~sil).sum() > 650, f"only {(new & ~sil).sum()} flow pixels stick out of the movers"
    # the removed table is drawn: pixels lit in A that are not the movers' (the points, the table)
    lit = shot_a.astype(int).max(-1) > 40
    assert (lit & ~near).sum() > 5 * where.sum(), "the scene has almost nothing but the movers: no table"


def test_each_per_frame_plot_has_its_own_scale(table_removed):
    """Each per-frame series is in a view of its own whose y axis follows that series: a curve
    that varies spans a good part of its plot's height (on one shared 0-100 axis the ~1.6 mm EPE
    would be a flat line on the bottom)."""
    from taichi_flow.analysis.summary import MIN_SPEED
    from taichi_flow.viz.recording import SERIES

    motion, _, _, flow, metrics = table_removed
    epe = np.array([v for _, v in sorted(metrics["flow"]["per_frame"].items(), key=lambda kv: int(kv[0]))]) * 1000
    speeds = [np.linalg.norm(flow[f"flow_{i:06d}"], axis=1) for i in range(len(epe))]
    values = {
        "epe_mm": epe,
        "mean_speed_mm": np.array([1000 * s[s >= MIN_SPEED].mean() for s in speeds]),
        "moving_pct": np.array([100 * (s >= MIN_SPEED).mean() for s in speeds]),
    }
    with _open_viewer() as viewer:
        viewer.open(motion)
        viewer.seek(0)
        viewer.screenshot()
        views = {v.name: v for v in viewer.state().views if v.visible}
        for key, v in values.items():
            assert np.ptp(v) > 0.02 * np.abs(v).mean(), (key, v)  # the series varies
            shot = viewer.screenshot(views[SERIES[key][0]].view_id)
            curve = np.abs(shot.astype(int) - SERIES[key][1]).max(-1) < 40
            rows = np.nonzero(curve.sum(1) >= 1)[0]
            assert len(rows), f"{key}: no curve in its view"
            span = (rows[-1] - rows[0] + 1) / shot.shape[0]
            assert span > 0.3, f"{key}: the curve spans {span:.0%} of its plot's height"
        assert "training cost" in {v.name for v in viewer.state().views}


def show_tab(viewer, view_id):
    """Make ``view_id`` the active tab of its Tabs container (as a click on the tab would)."""
    import uuid

    bp = viewer.client.get_blueprint().blueprint
    key = f"view/{uuid.UUID(str(view_id))}"
    for arch in bp.values():
        cb = arch.get("ContainerBlueprint") if isinstance(arch, dict) else None
        if cb and cb.get("container_kind") == "Tabs" and key in cb.get("contents", []):
            cb["active_tab"] = key
    viewer.client.set_blueprint(bp, of="recording")


def test_about_fits_and_depth_has_its_colour_scale(table_removed):
    """At 1280x720 the about tab shows its whole text (it ends above the view's bottom edge, the
    view is most of the window's width), and the depth tab shows a colour bar beside the image:
    a column of turbo colours from blue (near) to red (far)."""
    import cv2

    motion = table_removed[0]
    with _open_viewer() as viewer:
        viewer.open(motion)
        viewer.seek(1)
        viewer.screenshot()
        views = {v.name: v for v in viewer.state().views}
        show_tab(viewer, views["about"].view_id)
        show_tab(viewer, views["depth"].view_id)
        for _ in range(3):
            viewer.screenshot()
        views = {v.name: v for v in viewer.state().views}
        about = viewer.screenshot(views["about"].view_id)
        depth = viewer.screenshot(views["depth"].view_id)
    H, W = about.shape[:2]
    assert W >= 600 and H >= 400, about.shape
    text_rows = np.nonzero((about.max(-1) > 150).sum(1) > 2)[0]
    assert len(text_rows) > 100, "the about view shows almost no text"
    assert text_rows[-1] < H - 20, f"the about text runs to the view's bottom edge (row {text_rows[-1]} of {H})"
    # the colour bar: columns whose rows run through turbo's hues, blue at the top, red at the bottom
    hsv = cv2.cvtColor(depth, cv2.COLOR_RGB2HSV_FULL).astype(int)
    sat = (hsv[..., 1] > 150) & (hsv[..., 2] > 100)
    found = False
    for c in range(depth.shape[1]):
        rows = np.nonzero(sat[:, c])[0]
        if len(rows) < 0.3 * depth.shape[0]:
            continue
        top, bottom = depth[rows[: len(rows) // 10], c].mean(0), depth[rows[-len(rows) // 10 :], c].mean(0)
        if top[2] > top[0] + 40 and bottom[0] > bottom[2] + 40:
            found = True
            break
    assert found, "no depth colour bar (blue at the top to red at the bottom) in the depth tab"


# ---- the confidence in the viewer: unsure vectors orange in world/flow_unsure, and its toggle


def orange_pixels(shot):
    """Pixels in the unsure arrows' colour (recording.FLOW_UNSURE, orange, dimmed down to a
    quarter as the confidence falls): red over green over blue, green about half the red."""
    r, g, b = (shot[..., k].astype(int) for k in range(3))
    return (r > 60) & (r > g + 25) & (g > b + 15) & (g > 0.3 * r) & (g < 0.75 * r)


def hide_entity(viewer, view_id, entity):
    """Hide ``entity`` in the view ``view_id`` as its eye icon in the blueprint panel does (an
    ``EntityBehavior(visible=False)`` override in the view's contents); returns the blueprint read
    back from the viewer."""
    import uuid

    bp = viewer.client.get_blueprint(of="recording").blueprint
    key = f"/view/{uuid.UUID(str(view_id))}/ViewContents/overrides/{entity.strip('/')}/visualizers"
    bp[key] = {"EntityBehavior": {"visible": False}}
    viewer.client.set_blueprint(bp, of="recording")
    return viewer.client.get_blueprint(of="recording").blueprint


def test_unsure_flow_is_orange_and_its_toggle_hides_it(fitted_run, small_recording, tmp_path):
    """The fitted run's flow.npz holds the fit's confidence, and its recording.rrd (written by
    ``write_results``) draws every moving vector as a cyan arrow: the fit is sure of all of them
    on this small scene. With the confidence of the moving vectors on one side of the scene
    lowered to 0.3 in flow.npz (a copy of the run), the recording that ``pipeline.write_rrd``
    writes from it shows those vectors, in the real viewer, as orange arrows of
    ``world/flow_unsure`` that the all-sure recording does not have (and fewer cyan ones); hiding
    ``world/flow_unsure`` in the scene view, as its eye icon does, removes the orange and leaves
    the cyan arrows as they were. A confidence that did not reach the viewer fails it."""
    import shutil

    import capture
    import taichi_flow
    from taichi_flow.analysis.confidence import CONFIDENT
    from taichi_flow.analysis.summary import MIN_SPEED
    from taichi_flow.app import pipeline

    out, _ = fitted_run
    with np.load(os.path.join(out, "flow.npz")) as z:
        flow = {k: z[k] for k in z.files}
    T = taichi_flow.load_run(out).num_frames
    assert all(f"confidence_{i:06d}" in flow for i in range(T - 1)), "flow.npz has no confidence"
    speed = [np.linalg.norm(flow[f"flow_{i:06d}"], axis=1) for i in range(T - 1)]
    frame = int(np.argmax([(s >= MIN_SPEED).sum() for s in speed]))
    moving = np.nonzero(speed[frame] >= MIN_SPEED)[0]
    assert len(moving) >= 40, f"only {len(moving)} moving vectors at frame {frame}"
    assert (flow[f"confidence_{frame:06d}"][moving] >= CONFIDENT).all()  # measured: the fit is sure of them all

    # the copy: the moving vectors right of their median x unsure
    copy = str(tmp_path / "run")
    shutil.copytree(out, copy)
    pts = flow[f"points_{frame:06d}"][moving]
    unsure = moving[pts[:, 0] > np.median(pts[:, 0])]
    conf = flow[f"confidence_{frame:06d}"].copy()
    conf[unsure] = 0.3
    np.savez(os.path.join(copy, "flow.npz"), **{**flow, f"confidence_{frame:06d}": conf})
    rec = capture.open(small_recording)
    sure_rrd = os.path.join(out, "recording.rrd")
    unsure_rrd = pipeline.write_rrd(taichi_flow.load_run(copy), rec, path=str(tmp_path / "unsure.rrd"))

    with _open_viewer() as viewer:
        shot_sure, _, _ = _scene_shot(viewer, sure_rrd, frame)
        shot_unsure, views, _ = _scene_shot(viewer, unsure_rrd, frame)
        schema = viewer.client.get_recording_schema(entity_path="/world/flow_unsure")
        assert any(
            e.entity_path == "/world/flow_unsure" and any(c.component == "Arrows3D:vectors" for c in e.components)
            for e in schema.entities
        ), "the viewer holds no world/flow_unsure arrows"
        bp = hide_entity(viewer, views["scene"].view_id, "world/flow_unsure")
        assert any("flow_unsure" in k and v.get("EntityBehavior", {}).get("visible") is False for k, v in bp.items())
        for _ in range(2):  # the software renderer may lag a change by a frame
            viewer.screenshot(views["scene"].view_id)
        shot_hidden = viewer.screenshot(views["scene"].view_id)
    assert shot_sure.shape == shot_unsure.shape == shot_hidden.shape
    o_sure, o_unsure, o_hidden = (orange_pixels(s) for s in (shot_sure, shot_unsure, shot_hidden))
    c_sure, c_unsure, c_hidden = (flow_pixels(s) for s in (shot_sure, shot_unsure, shot_hidden))
    new_orange = int((o_unsure & ~o_sure).sum())
    # measured (software Vulkan, 1280x720, 59 of 118 arrows unsure): 2,848 new orange pixels, cyan
    # 3,595 -> 2,017, 8 orange pixels left once hidden, cyan 2,123 then (uncovered by the orange)
    assert new_orange > 1000, f"only {new_orange} orange pixels for {len(unsure)} unsure arrows"
    assert c_sure.sum() - c_unsure.sum() > 500, (int(c_sure.sum()), int(c_unsure.sum()))  # they left the cyan
    left = int((o_hidden & ~o_sure).sum())
    assert left < 0.1 * new_orange, (
        f"{left} of {new_orange} orange pixels are still there with world/flow_unsure hidden"
    )
    assert abs(int(c_hidden.sum()) - int(c_unsure.sum())) < 0.1 * c_unsure.sum() + 20  # the sure arrows stay
