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
