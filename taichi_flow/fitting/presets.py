"""Presets: one table of the defaults that depend on the kind of recording.

Used alike by ``FitConfig`` (the Python API), the CLI and the metrics, so that
``taichi_flow.fit(seq, FitConfig(preset=...))`` and ``taichi-flow fit --preset ...`` fit the
same way. Lengths are metres unless they say model units (metres x scale).

- ``tabletop``: depth cameras over a table. Scale 35 (the authors' choice: their LiDAR constants
  then carry over; the truncation radius sqrt(2) model units is 4 cm), at most 6,000 points per
  frame (a seeded sample, as the PyTorch reference samples).
- ``lidar``: Argoverse-2-like sweeps. Scale 1 (truncation 1.41 m), every point, the grid
  field's cells 2, 1, 0.5 m (chosen on the shared Argoverse 2 pair: docs/history.md §6).
- ``auto`` (the CLI's default): not a row of the table but a rule (``resolve``): the sensor kind
  from the input (point clouds without pixels, or an Argoverse 2 log: ``lidar``; RGB-D:
  ``tabletop``), then that row, with the motion estimate of ``taichi_flow.fitting.motion`` setting the
  coarse-to-fine truncation radii (``motion``: the factor over the estimate, the widest radius
  allowed in metres besides the scene-size bound of ``motion.choose``, the least first-stage
  width as a multiple of the preset's radius) and ``preprocess``
  the RGB-D preprocessing (the table plane removed).

``fit_field`` is the field a plain fit uses (the quality suite's winner for the preset,
benchmarks/quality_suite.py); ``objective`` holds ObjectiveConfig overrides the preset applies.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Preset:
    name: str
    scale: float  # model units per metre
    max_points: int | None  # default cap on fitted points per frame; None = every point
    grid_cells: tuple | None  # grid field cell sizes (model units) at the preset's scale; None = the field's own
    metrics: dict = field(default_factory=dict)  # thresholds (see metrics.score_flow)
    fit_field: str = "grid"  # the default field of a plain fit (--field auto)
    motion: dict = field(default_factory=dict)  # coarse-to-fine rule (taichi_flow.fitting.motion.choose)
    objective: dict = field(default_factory=dict)  # ObjectiveConfig overrides
    preprocess: dict = field(default_factory=dict)  # RGB-D preprocessing under --preset auto
    guide: str = "rigid"  # the guide(s) under --preset auto (FitConfig.guide; see guide_for)


PRESETS = {
    "tabletop": Preset(
        "tabletop",
        scale=35.0,
        max_points=6000,
        grid_cells=None,
        metrics={
            # thresholds in metres; dynamic_speed in m/s; bucket_width in m/frame
            "strict": 0.005,
            "relaxed": 0.01,
            "dynamic_speed": 0.03,
            "bucket_width": 0.004,
            "num_buckets": 25,
        },
        # the widest radius follows the motion (2 x the estimate), within a quarter of the scene's size
        # (motion.MAX_SCENE_FRACTION): a fixed cap sat below a real garment's motion per frame
        fit_field="grid",
        motion={"factor": 2.0, "max_radius": float("inf"), "min_wide": 1.0, "coarse_cell": False},
        # the table plane traps small movers: their nearest next-frame neighbours are table points;
        # RANSAC inliers within 1 cm (a tighter 4 mm, which keeps a cloth lying flat on the table,
        # leaves table speckle that raises the static EPE; the figures: docs/history.md §13)
        preprocess={"remove_plane": True, "plane_distance": 0.01},
        # RGB-D with colour: the rigid clusters' guesses, the colour flow's where they have none (on
        # rendered scenes the rigid guide is the more accurate; on a real garment the colour flow
        # covers more of the shirt: docs/history.md, "Notes moved out of the code"; the colour flow goes
        # first where the rigid guide fragments the scene, fit_loop.FRAGMENTED: docs/objective.md
        # §13); without colour guesses: the rigid guide alone (guide_for)
        guide="rigid+appearance",
    ),
    "lidar": Preset(
        "lidar",
        scale=1.0,
        max_points=None,
        grid_cells=(2.0, 1.0, 0.5),
        metrics={"strict": 0.05, "relaxed": 0.10, "dynamic_speed": 0.5, "bucket_width": 0.04, "num_buckets": 50},
        fit_field="grid",
        motion={"factor": 2.0, "max_radius": 4.0, "min_wide": 1.0, "coarse_cell": False},
        # the static hold (engine/priors.py static_hold): points the rigid guide calls still with a
        # next-sweep point within 0.2 m held at zero flow (docs/objective.md §12; BENCHMARKS.md, "LiDAR: static points")
        objective={"static_weight": 30.0, "static_margin": 0.2},
    ),
}
CHOICES = (*PRESETS, "auto")

# The guides a fit can use (FitConfig.guide, --guide), chained with "+" in the order they run: a
# later guide fills the points an earlier one left without a confident guess (fit_loop.make_guide).
# appearance: the colour optical flow lifted through the depth (capture/appearance.py, computed
# when an RGB-D recording with colour is read); rigid: DBSCAN clusters registered by ICP
# (taichi_flow/fitting/guides/rigid.py); nonrigid: an embedded deformation graph fitted by non-rigid ICP,
# the guesses so far held as its correspondences (taichi_flow/fitting/guides/nonrigid.py).
GUIDE_KINDS = ("appearance", "rigid", "nonrigid")
GUIDE_CHOICES = (
    "auto",
    "off",
    "rigid",
    "appearance",
    "appearance+rigid",
    "rigid+appearance",
    "nonrigid",
    "appearance+nonrigid",
    "rigid+nonrigid",
)

# The guide's pull under --preset auto (FitConfig.guide_weight and guide_final_weight, when left
# at their default 3), by the guide chosen, where the motion estimate's bound is over PULL_MOTION
# times the preset's truncation radius (motion the Chamfer terms cannot see). The colour flow
# spread over a deforming surface by the deformation graph (appearance+nonrigid: a garment at
# room scale on Kinect-class depth, moving 15-40 cm a frame) is pulled harder: the Chamfer terms
# of a noisy, fragmented surface otherwise pull it onto the nearest next-frame points and undo
# guesses better than the fit. A slow scene keeps 3 (the real static room seen by a moving
# camera, 3 cm a frame, lost 30 % at 30), and so do the rendered tabletops' rigid+appearance
# (a harder pull costs the deforming cloth). Depth only (nonrigid alone: a walking body) the same:
# the deformation graph's guesses chained along a track end closer to the truth than the fit pulled at
# 3, which lays a fast limb on the nearest surface. Where that pull is raised, the plateau test of the
# grid field comes every PULL_PLATEAU steps (FitConfig.plateau_steps, when left unset) instead of 100:
# the fit then refines a guess instead of finding the motion, and the walking body's tracks and dynamic
# EPE stop changing within a few hundred steps. The figures: BENCHMARKS.md, "Quality of the plain fit"
# and "The walking body".
GUIDE_PULL, PULL_MOTION = {"appearance+nonrigid": 30.0, "nonrigid": 30.0}, 2.0
PULL_PLATEAU = {"nonrigid": 50}


def guide_parts(value: str) -> list:
    """The guides of a FitConfig.guide value, in order ([] for "off"); a ValueError naming the
    choices for anything else ("auto" must be resolved first)."""
    if value == "off":
        return []
    parts = value.split("+") if isinstance(value, str) else []
    if value not in GUIDE_CHOICES or value == "auto" or not parts or any(p not in GUIDE_KINDS for p in parts):
        raise ValueError(f"guide (--guide) must be one of {', '.join(GUIDE_CHOICES)}, got {value!r}")
    return parts


def has_appearance(seq) -> bool:
    """Whether ``seq`` carries the appearance guide's guesses (capture/appearance.py)."""
    return all(k in seq.point_data for k in ("guide_fw", "guide_fw_w", "guide_bw", "guide_bw_w"))


# a recording the rigid guide's DBSCAN cuts into fragments (rigid_guide.fragmentation: at least
# FRAGMENTED_CLUSTERS registered clusters per frame, of fewer than FRAGMENTED_SIZE points on
# average: a room-scale garment or body on a Kinect-class sensor, the real garment pair; rendered
# tabletops with the table removed fall into a few large clusters): its guide is the deformation
# graph (taichi_flow/fitting/guides/nonrigid.py) fed with the colour flow's guesses where there are
# any, which follows such scenes better; on the tabletop the rigid guide is the better one, so it
# keeps it (the figures: BENCHMARKS.md, "Which guide the plain fit chooses"; docs/history.md §19).
FRAGMENTED_CLUSTERS, FRAGMENTED_SIZE = 20, 100


def guide_for(preset: "Preset", seq, info: dict | None = None) -> str:
    """The guide --preset auto uses on ``seq``: the preset's, without the appearance guide where
    the sequence has no appearance guesses (depth only, or read with appearance=False); for a
    preset whose guide is rigid on RGB-D, the non-rigid guide (after the appearance guide where
    there is one) when the rigid guide would fragment the scene (FRAGMENTED_*). ``info``, when
    given, gets the fragmentation figures ("guide_clusters")."""
    parts = guide_parts(preset.guide)
    if "rigid" in parts and seq.pixels is not None:
        from taichi_flow.fitting.guides.rigid import fragmentation

        fr = fragmentation(seq.points, preset.name, preset.scale, preset.max_points)
        if info is not None:
            info["guide_clusters"] = fr
        if fr["clusters_per_frame"] >= FRAGMENTED_CLUSTERS and fr["points_per_cluster"] < FRAGMENTED_SIZE:
            parts = ["appearance", "nonrigid"]
    if not has_appearance(seq):
        parts = [p for p in parts if p != "appearance"]
    return "+".join(parts) or "off"


def auto_preprocess(is_rgbd: bool) -> dict:
    """The preprocessing options ``--preset auto`` applies to a recording (RGB-D: the tabletop
    row's ``preprocess``; point clouds: none)."""
    return dict(PRESETS["tabletop"].preprocess) if is_rgbd else dict(PRESETS["lidar"].preprocess)


def sensor_kind(seq) -> str:
    """``lidar`` for point clouds (an Argoverse 2 log, or frames without source pixels and
    intrinsics), ``tabletop`` for RGB-D (points back-projected from depth images)."""
    if seq.meta.get("kind") == "av2" or seq.meta.get("preset") == "lidar":
        return "lidar"
    return "tabletop" if seq.pixels is not None or seq.intrinsics is not None else "lidar"


def get(name: str) -> Preset:
    """The preset called ``name``; a ValueError naming the choices otherwise."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {', '.join(CHOICES)}")
    return PRESETS[name]
