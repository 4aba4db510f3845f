"""The plain fit's guide choice on RGB-D (presets.guide_for): the rigid guide where DBSCAN keeps
the scene's objects whole, the deformation graph where it would cut the surfaces into fragments
(rigid_guide.fragmentation). No Taichi: point sets whose clusters are known by construction."""

import numpy as np

from capture.sequence import Sequence
from taichi_flow.fitting import presets
from taichi_flow.fitting.guides.rigid import fragmentation


def _blobs(rng, centres, n_each, spread):
    return np.concatenate([c + rng.uniform(-spread, spread, (n_each, 3)) for c in centres]).astype(np.float32)


def _whole(rng):
    """Four dense, separated objects (metres): DBSCAN keeps each in one piece."""
    return _blobs(rng, [np.array([x, 0.0, 1.0]) for x in (-0.3, -0.1, 0.1, 0.3)], 1200, 0.03)


def _fragmented(rng):
    """120 small patches 8 cm apart, 25 points each (a surface cut apart by holes and noise)."""
    g = np.stack(np.meshgrid(np.arange(12), np.arange(10), indexing="ij"), -1).reshape(-1, 2) * 0.08
    centres = np.column_stack([g, np.full(len(g), 1.5)])
    return _blobs(rng, centres, 25, 0.004)


def _seq(frames, pixels=True):
    px = [np.zeros((len(p), 2), np.int32) for p in frames] if pixels else None
    return Sequence(
        points=frames,
        times=np.arange(len(frames), dtype=float),
        pixels=px,
        intrinsics=np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]) if pixels else None,
        image_size=(480, 640) if pixels else None,
    )


def test_fragmentation_counts_the_clusters_the_guide_would_register():
    rng = np.random.default_rng(0)
    p = presets.get("tabletop")
    whole = fragmentation([_whole(rng), _whole(rng)], "tabletop", p.scale, p.max_points)
    # four objects, maybe a few stray corner points of a cube clustered apart: far from fragmented
    assert 4 <= whole["clusters_per_frame"] <= 8
    assert 500 <= whole["points_per_cluster"] <= 1200
    frag = fragmentation([_fragmented(rng)] * 2, "tabletop", p.scale, p.max_points)
    assert frag["clusters_per_frame"] >= 100
    assert frag["points_per_cluster"] <= 30


def test_guide_for_keeps_rigid_on_whole_objects_and_deforms_fragments():
    rng = np.random.default_rng(1)
    p = presets.get("tabletop")
    info = {}
    assert presets.guide_for(p, _seq([_whole(rng), _whole(rng)]), info) == "rigid"  # no colour guesses here
    assert info["guide_clusters"]["clusters_per_frame"] < presets.FRAGMENTED_CLUSTERS
    info = {}
    assert presets.guide_for(p, _seq([_fragmented(rng), _fragmented(rng)]), info) == "nonrigid"
    assert info["guide_clusters"]["points_per_cluster"] < presets.FRAGMENTED_SIZE


def test_guide_for_leaves_point_clouds_to_their_preset():
    rng = np.random.default_rng(2)
    lidar = presets.get("lidar")
    seq = _seq([_fragmented(rng), _fragmented(rng)], pixels=False)
    assert presets.guide_for(lidar, seq) == presets.guide_for(lidar, seq, {}) == "rigid"


def _with_colour_guesses(seq):
    """``seq`` with the appearance guide's point data (zero guesses, full confidence)."""
    for k in ("guide_fw", "guide_bw"):
        seq.point_data[k] = [np.zeros((len(p), 3), np.float32) for p in seq.points]
        seq.point_data[k + "_w"] = [np.ones(len(p), np.float32) for p in seq.points]
    return seq


def test_resolve_pulls_harder_on_the_colour_flow_over_a_fast_deforming_surface():
    """The plain fit's guide pull (loop.resolve, presets.GUIDE_PULL): appearance+nonrigid (a
    fragmented scene with colour) moving beyond PULL_MOTION x the truncation radius gets its pull;
    the same scene still, and the rigid guide, keep the default; weights the caller set are kept."""
    from taichi_flow.fitting.loop import FitConfig, resolve

    rng = np.random.default_rng(3)
    far = presets.PULL_MOTION * np.sqrt(2.0) / presets.get("tabletop").scale + 0.1  # metres
    a = _fragmented(rng)
    fast = _with_colour_guesses(_seq([a, a + np.float32([0.0, 0.0, far])]))
    still = _with_colour_guesses(_seq([a, _fragmented(rng)]))  # the same patches, resampled
    whole = _with_colour_guesses(_seq([_whole(rng), _whole(rng) + np.float32([0.0, 0.0, far])]))
    default = FitConfig().guide_weight
    pull = presets.GUIDE_PULL["appearance+nonrigid"]
    assert pull > default
    cfg = resolve(FitConfig(), fast)
    assert cfg.guide == "appearance+nonrigid"
    assert cfg.auto["motion_m_per_frame"]["bound"] > presets.PULL_MOTION * np.sqrt(2.0) / 35.0
    assert cfg.guide_weight == cfg.guide_final_weight == cfg.auto["guide_weight"] == pull
    cfg = resolve(FitConfig(), still)
    assert cfg.guide == "appearance+nonrigid" and cfg.guide_weight == default and "guide_weight" not in cfg.auto
    cfg = resolve(FitConfig(), whole)
    assert cfg.guide == "rigid+appearance"
    assert cfg.guide_weight == cfg.guide_final_weight == default and "guide_weight" not in cfg.auto
    cfg = resolve(FitConfig(guide_weight=5.0), fast)  # the caller's weights are kept
    assert (cfg.guide_weight, cfg.guide_final_weight) == (5.0, default)
    cfg = resolve(FitConfig(guide="appearance+nonrigid"), fast)  # a guide named, not auto: its weights
    assert cfg.guide_weight == default


def test_resolve_pulls_harder_on_the_depth_only_deformation_graph_and_tests_plateaus_sooner():
    """Depth only (no colour guesses), a fragmented scene moving beyond PULL_MOTION x the truncation
    radius: the non-rigid guide alone, pulled at presets.GUIDE_PULL["nonrigid"], its grid fit's plateau
    test every PULL_PLATEAU["nonrigid"] steps; a plateau window the caller set is kept, the MLP keeps
    its own, and the same scene still keeps the default pull and window."""
    from taichi_flow.fitting.loop import FitConfig, plateau_window, resolve

    rng = np.random.default_rng(4)
    far = presets.PULL_MOTION * np.sqrt(2.0) / presets.get("tabletop").scale + 0.1  # metres
    a = _fragmented(rng)
    fast = _seq([a, a + np.float32([0.0, 0.0, far])])
    still = _seq([a, _fragmented(rng)])
    default = FitConfig().guide_weight
    pull, window = presets.GUIDE_PULL["nonrigid"], presets.PULL_PLATEAU["nonrigid"]
    assert pull > default and 0 < window < 100
    cfg = resolve(FitConfig(), fast)
    assert cfg.guide == "nonrigid" and cfg.field == "grid"
    assert cfg.guide_weight == cfg.guide_final_weight == cfg.auto["guide_weight"] == pull
    assert cfg.plateau_steps == cfg.auto["plateau_steps"] == window
    assert plateau_window(cfg, 1) == window
    cfg = resolve(FitConfig(plateau_steps=200), fast)  # the caller's window is kept, the pull raised
    assert cfg.plateau_steps == 200 and cfg.guide_weight == pull and "plateau_steps" not in cfg.auto
    cfg = resolve(FitConfig(field="mlp"), fast)  # the MLP's own window
    assert cfg.guide_weight == pull and cfg.plateau_steps is None and "plateau_steps" not in cfg.auto
    cfg = resolve(FitConfig(), still)
    assert cfg.guide == "nonrigid" and cfg.guide_weight == default and cfg.plateau_steps is None
    assert "guide_weight" not in cfg.auto and "plateau_steps" not in cfg.auto
    cfg = resolve(FitConfig(guide_weight=5.0), fast)  # the caller's weights: no pull, no window
    assert cfg.guide_weight == 5.0 and cfg.plateau_steps is None
    cfg = resolve(FitConfig(), _with_colour_guesses(_seq([a, a + np.float32([0.0, 0.0, far])])))
    assert cfg.guide == "appearance+nonrigid"  # with colour: its own pull, the default window
    assert cfg.guide_weight == presets.GUIDE_PULL["appearance+nonrigid"] and cfg.plateau_steps is None
