"""First guesses of the flow before any fitting: ``rigid`` (DBSCAN clusters registered by ICP),
``nonrigid`` (an embedded deformation graph fitted by non-rigid ICP). The colour guide lives in
``capture.appearance`` (it needs the images).
"""

__all__ = ["rigid", "nonrigid"]
