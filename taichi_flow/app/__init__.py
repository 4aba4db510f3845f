"""The commands: ``cli`` (``taichi-flow``), ``pipeline`` (a fit's outputs: flow, tracks, metrics,
``.rrd``), ``demo``, ``batch`` (many recordings, locally or on Ray).
"""

__all__ = ["cli", "pipeline", "demo", "batch"]
