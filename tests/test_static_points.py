"""Static points stay static (docs/objective.md §12): with the point cap
sampled on one voxel lattice (``cap_sampling="lattice"``), a small grid fit keeps the static
EPE under a stated bound that the per-frame random cap exceeds (the renderer's exact ground
truth, at the fitted points)."""

import os

import numpy as np

STATIC_BOUND_M = 0.001  # 1 mm per frame


def _static_epe(res, rec_path):
    from taichi_flow.units import time_feature

    seq, units, T = res.sequence, res.units, len(res.sequence)
    errs = []
    for i in range(T - 1):
        px = seq.pixels[i]
        g = np.load(os.path.join(rec_path, "gt", f"flow_{i:06d}.npy"))[px[:, 0], px[:, 1]]
        pred = res.field.evaluate(units.to_model(seq.points[i]), time_feature(i, T), +1.0) / units.scale
        ok = np.isfinite(g).all(1) & (np.linalg.norm(g, axis=1) < 0.002)
        errs.append(np.linalg.norm(pred[ok] - g[ok], axis=1))
    return float(np.concatenate(errs).mean())


def test_lattice_cap_keeps_static_points_static(ti32, small_recording):
    import capture
    from taichi_flow.fitting.loop import FitConfig, fit

    seq = capture.open(small_recording).to_sequence()
    epe = {}
    for mode in ("random", "lattice"):
        cfg = FitConfig(
            preset="tabletop",
            field="grid",
            max_points=800,
            max_steps=100,
            stop="epochs",
            patience=10000,
            cap_sampling=mode,
            progress=False,
        )
        res = fit(seq, cfg)
        assert max(res.sequence.num_points) <= 800
        epe[mode] = _static_epe(res, small_recording)
    print("static EPE (m):", epe)
    assert epe["lattice"] < STATIC_BOUND_M < epe["random"], epe


def test_lattice_cap_is_one_voxel_downsampling_for_all_frames():
    """Every frame is down-sampled at the same voxel size (the smallest within 2 % that meets the
    cap), so a static part identical in two frames keeps exactly the same points."""
    from capture.preprocess import voxel_downsample_indices
    from taichi_flow.fitting.sampling import lattice_cap_indices

    rng = np.random.default_rng(0)
    static = rng.uniform([0, 0, 0], [1.0, 1.0, 0.01], (6000, 3))
    frames = [np.concatenate([static, rng.uniform([2, 0, 0], [2.3, 0.3, 0.3], (n, 3))]) for n in (1500, 2500)]
    idx, v = lattice_cap_indices(frames, 1000, seed=0)
    for f, k in zip(frames, idx):
        np.testing.assert_array_equal(k, voxel_downsample_indices(f, v))
    assert max(len(k) for k in idx) <= 1000
    assert max(len(voxel_downsample_indices(f, v / 1.03)) for f in frames) > 1000  # the smallest, within 2 %
    s0, s1 = (k[k < len(static)] for k in idx)
    np.testing.assert_array_equal(s0, s1)
    idx, v = lattice_cap_indices(frames, 10000)  # under the cap: every point, no lattice
    assert v == 0.0 and [len(k) for k in idx] == [len(f) for f in frames]
