"""The motion estimate (taichi_flow/fitting/motion.py) against recordings whose motion is known: the
synthetic renderer's ball (2.5 cm/frame at 15 fps) rendered at two speeds, a static scene, and
the choice of coarse-to-fine radii it drives."""

import math

import numpy as np
import pytest

from taichi_flow.fitting import motion


@pytest.fixture(scope="module")
def two_speeds(tmp_path_factory):
    """The ball alone (noiseless), 15 fps and 7.5 fps: 2.5 and 5 cm/frame; and the static table."""
    import capture
    from capture import synthetic

    out = {}
    for name, fps, objects in (("slow", 15.0, ("ball",)), ("fast", 7.5, ("ball",)), ("static", 15.0, ())):
        p = synthetic.render(
            tmp_path_factory.mktemp(name) / "rec",
            frames=4,
            fps=fps,
            width=160,
            height=120,
            seed=0,
            noise=0.0,
            objects=objects,
        )
        seq = capture.open(p).to_sequence()
        gt = np.concatenate([np.load(f"{p}/gt/flow_{i:06d}.npy").reshape(-1, 3) for i in range(3)])
        out[name] = (seq, float(np.nanmax(np.linalg.norm(gt, axis=1))))
    return out


def test_estimate_follows_the_known_speed(two_speeds):
    (slow, v_slow), (fast, v_fast) = two_speeds["slow"], two_speeds["fast"]
    assert v_slow == pytest.approx(0.025, rel=0.02) and v_fast == pytest.approx(0.05, rel=0.02)
    e_slow, e_fast = motion.estimate(slow.points), motion.estimate(fast.points)
    # a nearest-neighbour distance never exceeds the true motion: a lower bound (plus 2 mm of
    # sampling spacing), and a usable one: at least half the true speed
    assert 0.5 * v_slow <= e_slow.bound <= v_slow + 0.002
    assert 0.5 * v_fast <= e_fast.bound <= v_fast + 0.002
    # measured 2.3 and 4.2 cm: the mover's distance saturates at the gap to the table under it
    assert e_fast.bound > 1.5 * e_slow.bound


def test_static_scene_reads_as_its_sampling_spacing(two_speeds):
    seq, v = two_speeds["static"]
    assert v == 0.0
    e = motion.estimate(seq.points)
    # noiseless static table at 160x120: the two frames are the same points
    assert e.bound < 0.003 and e.median < 0.003


def test_estimate_checks_its_input():
    with pytest.raises(ValueError, match="2 frames"):
        motion.estimate([np.zeros((5, 3))])
    with pytest.raises(ValueError, match="points"):
        motion.estimate([np.zeros((0, 3)), np.zeros((0, 3))])


def test_choose_widens_only_for_motion_beyond_the_radius():
    tau, scale = 2.0, 35.0
    fine = math.sqrt(tau) / scale  # 4.04 cm
    slow = motion.MotionEstimate(bound=0.005, median=0.002, quantile=0.999, pairs=3)
    fast = motion.MotionEstimate(bound=0.06, median=0.002, quantile=0.999, pairs=3)
    one = motion.choose(slow, scale=scale, tau=tau, factor=2.0, max_radius=0.3)
    assert one.radii == (pytest.approx(fine),)
    c = motion.choose(
        fast, scale=scale, tau=tau, factor=2.0, max_radius=0.3, base_cells=[2.8, 1.4, 0.7], coarse_cell=True
    )
    assert c.radii[0] == pytest.approx(0.12) and c.radii[-1] == pytest.approx(fine)
    assert c.radii[1] == pytest.approx(math.sqrt(0.12 * fine))  # three stages: wide > 2.5 x fine
    assert c.cells == (pytest.approx(2 * 0.12 * 35), 2.8, 1.4, 0.7)
    capped = motion.choose(fast, scale=scale, tau=tau, factor=10.0, max_radius=0.3)
    assert capped.radii[0] == pytest.approx(0.3)
    floor = motion.choose(slow, scale=scale, tau=tau, factor=2.0, max_radius=0.3, min_wide=2.0)
    assert floor.radii == (pytest.approx(2 * fine), pytest.approx(fine))
