"""The commands: ``cli`` (``taichi-flow``), ``jobs`` (one fit: read once, resolve, fit, write; what
``fit``, ``batch``, ``demo`` and ``taichi_flow.fit`` share), ``pipeline`` (a fit's outputs: flow,
tracks, metrics, ``.rrd``), ``demo``, ``batch`` (many recordings, locally or on Ray), ``live``.
"""

__all__ = ["cli", "jobs", "pipeline", "demo", "batch", "live"]
