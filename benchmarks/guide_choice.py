"""What the plain fit's guide choice sees: rigid_guide.fragmentation of each recording, read as
``--preset auto`` reads it, and the guide presets.guide_for picks (BENCHMARKS.md, "Which guide the plain fit chooses").

    .venv/bin/python benchmarks/guide_choice.py REC [REC ...]
"""

import sys

import capture
from taichi_flow.fitting import presets


def main(paths):
    for path in paths:
        rec = capture.open(path)
        seq = rec.to_sequence(**presets.auto_preprocess(rec.is_rgbd))
        p = presets.get(presets.sensor_kind(seq))
        info = {}
        guide = presets.guide_for(p, seq, info)
        fr = info.get("guide_clusters", {})
        print(
            f"{path}: preset {p.name}, guide {guide}, "
            f"{fr.get('clusters_per_frame', float('nan')):.0f} clusters per frame of "
            f"{fr.get('points_per_cluster', float('nan')):.0f} points"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
