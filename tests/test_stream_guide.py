"""taichi_flow.Stream's guide on each new pair: the colour flow (capture/appearance.py) on RGB-D
frames with colour, and the new pairs' flows seeded from the guesses before the steps."""

from dataclasses import replace

import numpy as np
import pytest

import capture
from capture.groundtruth import load_gt

from taichi_flow.scoring.metrics import FlowScorer


@pytest.fixture(scope="module")
def rec8(tmp_path_factory):
    from capture import synthetic

    return synthetic.render(str(tmp_path_factory.mktemp("live-guide") / "rec"), frames=8, width=160, height=120)


def _epe(results, gt):
    sc = FlowScorer(fps=gt.fps, objects=gt.objects)
    for r in results:
        g, lab = gt.sample(r.prev_index, r.prev_pixels)
        sc.add(r.prev_flow, g, lab, r.prev_index)
    return sc.result()["epe_dynamic"]


def test_stream_appearance_guide_is_each_pairs_colour_flow(rec8):
    """On RGB-D frames with colour the stream's default guide on the tabletop is the colour flow:
    each pair's guesses (model units, weights in [0, 1]) are capture.appearance.pair_guesses' on the
    two frames' gray images and masked depths at the stream's points (computed in the stream's
    worker thread while the window's field is built)."""
    from capture.appearance import AppearanceOptions, pair_guesses, to_gray
    from capture.geometry import valid_depth_mask
    from taichi_flow import Stream
    from taichi_flow.fitting import stream as S
    from taichi_flow.fitting.loop import FitConfig

    rec = capture.open(rec8)
    s = Stream(
        window=3,
        budget=0.0,
        min_steps=1,
        intrinsics=rec.intrinsics.K,
        config=FitConfig(max_points=800),
        max_update=None,
    )
    items = {}
    window_guide = s._window_guide

    def spy(win):
        for it in win:
            items[it.index] = it
        return window_guide(win)

    s._window_guide = spy
    s.push(rec[0])
    s.push(rec[1])
    for k in range(2, 5):
        s.offer(rec[k])
    s.update()
    s.close()
    assert s.info["guide"] == "appearance" and s.guide == "appearance"
    assert sorted(items) == [0, 1, 2, 3, 4]

    def gray_depth(k):
        d = np.asarray(rec[k].depth, np.float32)
        return to_gray(rec[k].color), np.where(valid_depth_mask(d, None, s._pre.depth_range), d, 0.0)

    opts = AppearanceOptions(preset=S.APPEARANCE_PRESET, workers=1)
    for k in range(4):
        a, b = items[k], items[k + 1]
        (g0, d0), (g1, d1) = gray_depth(k), gray_depth(k + 1)
        fw, fw_w, bw, bw_w, _ = pair_guesses(
            g0, g1, d0, d1, rec.intrinsics.K, a.pixels, a.points, b.pixels, b.points, opts
        )
        for got_g, got_w, g, w in ((a.fw, a.wf, fw, fw_w), (b.bw, b.wb, bw, bw_w)):
            w = np.clip(np.where(np.isfinite(w), w, 0.0), 0.0, 1.0)
            np.testing.assert_allclose(got_w, w, atol=1e-7)
            want = np.where(w[:, None] > 0, g, 0.0) * s.units.scale
            np.testing.assert_allclose(got_g, want, rtol=1e-6, atol=1e-6)
            assert (w > 0).mean() > 0.5


def test_stream_seed_puts_a_uniform_guess_into_the_new_pairs_flow(rec8):
    """Seeding (``seed_level``) spreads the guesses' residual from the warm start onto a level's
    vertices: a guess that moves every point by the same vector, weight 1, becomes the field's
    flow at every point of the new pairs exactly (from a warm start of no motion: each point's cell
    corners all take that residual), and the levels after it get no residual left; the older
    pairs' flows stay as they were."""
    from taichi_flow import Stream
    from taichi_flow.fitting.loop import FitConfig

    rec = capture.open(rec8)
    checked = []

    class Spy(Stream):
        def _seed(self, field, win, n_new, params):
            fwd, back = np.array([0.3, -0.2, 0.1]), np.array([-0.1, 0.25, 0.05])
            fake = [
                replace(it, fw=np.tile(fwd, (len(it.model), 1)), wf=np.ones(len(it.model)))
                if j < len(win) - 1
                else replace(it, bw=np.tile(back, (len(it.model), 1)), wb=np.ones(len(it.model)))
                for j, it in enumerate(win)
            ]
            for j in range(1, len(win) - 1):
                fake[j].bw, fake[j].wb = np.tile(back, (len(win[j].model), 1)), np.ones(len(win[j].model))
            warm = np.zeros_like(params)  # no motion before: the residual is the guess everywhere
            seeded = super()._seed(field, fake, n_new, warm)
            field.load_params(seeded)
            T = len(win)
            js = [j for j in range(T - n_new, T) if j >= 1]
            flows = self._pair_flows(field, fake, js)
            for j in js:
                b, f = flows[j]
                np.testing.assert_allclose(f * self.units.scale, np.broadcast_to(fwd, f.shape), atol=2e-5)
                np.testing.assert_allclose(b * self.units.scale, np.broadcast_to(back, b.shape), atol=2e-5)
            # the older pairs (not new) keep the warm start
            old = [j for j in range(1, T - n_new)]
            if old:
                field.load_params(warm)
                before = self._pair_flows(field, fake, old)
                field.load_params(seeded)
                after = self._pair_flows(field, fake, old)
                for j in old:
                    np.testing.assert_array_equal(before[j][1], after[j][1])
            checked.append((T, n_new))
            return super()._seed(field, win, n_new, params)

    for levels in (1, (0, 1, 2)):
        checked.clear()
        s = Spy(
            window=3,
            budget=0.0,
            min_steps=1,
            intrinsics=rec.intrinsics.K,
            config=FitConfig(max_points=600),
            seed_level=levels,
            tracks=0,
            max_update=None,
        )
        s.push(rec[0])
        s.push(rec[1])
        for k in range(2, 5):
            s.offer(rec[k])
        s.update()
        s.push(rec[5])
        s.close()
        assert checked == [(2, 1), (4, 3), (3, 1)]


def test_stream_seeded_new_pairs_beat_the_unseeded_at_one_step(rec8):
    """A burst of frames with one optimiser step: the new pairs' flows seeded from the colour
    flow are nearer the ground truth than those the step moves from the warm start alone."""
    from taichi_flow import Stream
    from taichi_flow.fitting.loop import FitConfig

    rec, gt = capture.open(rec8), load_gt(rec8)
    epe = {}
    for seed in (None, 1):
        s = Stream(
            window=3,
            budget=0.0,
            min_steps=1,
            intrinsics=rec.intrinsics.K,
            config=FitConfig(max_points=1000),
            seed_level=seed,
            max_update=None,
            tracks=0,
        )
        s.push(rec[0])
        res = []
        for k in range(1, 8):
            s.offer(rec[k])
        res = s.update()
        s.close()
        assert len(res) == 7
        epe[seed] = _epe(res, gt)
    assert epe[1] < 0.9 * epe[None], epe
