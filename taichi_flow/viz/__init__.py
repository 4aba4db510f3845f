"""Looking at a run: ``recording`` (the Rerun ``.rrd``: points, flow arrows, tracks, plots),
``viewer`` (``taichi-flow view``: the Rerun viewer, a web viewer, screenshots).
"""

__all__ = ["recording", "viewer"]
