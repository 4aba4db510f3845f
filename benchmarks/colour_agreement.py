"""A check for a run without ground truth (never a score): how far the fitted forward flow of the
first frame lies from the appearance guide's confident guesses (confidence > 0.5), on all of
them and on those that move more than 10 cm (README "What it does not do yet").

    .venv/bin/python benchmarks/colour_agreement.py RUN
"""

import sys

import numpy as np

from capture.sequence import Sequence


def main(run):
    seq = Sequence.load(f"{run}/sequence.npz")
    if "guide_fw" not in seq.point_data:
        sys.exit(f"{run}: the run's sequence has no appearance guesses (no colour, or appearance off)")
    with np.load(f"{run}/flow.npz") as f:
        flow = f["flow_000000"]
    g = np.asarray(seq.point_data["guide_fw"][0], np.float64)
    w = np.asarray(seq.point_data["guide_fw_w"][0])
    for name, m in (
        ("confident", w > 0.5),
        ("confident, moving > 10 cm", (w > 0.5) & (np.linalg.norm(g, axis=1) > 0.1)),
    ):
        d = np.linalg.norm(flow[m] - g[m], axis=1)
        print(
            f"{name}: {m.sum()} of {len(w)} points; |guess| median {np.median(np.linalg.norm(g[m], axis=1)) * 100:.1f} cm, "
            f"|fitted| median {np.median(np.linalg.norm(flow[m], axis=1)) * 100:.1f} cm, "
            f"fitted - guess median {np.median(d) * 100:.1f} cm, mean {d.mean() * 100:.1f} cm"
        )


if __name__ == "__main__":
    main(sys.argv[1])
