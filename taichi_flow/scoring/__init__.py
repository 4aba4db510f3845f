"""Scores against ground truth: ``metrics`` (EPE, accuracy, buckets), ``av2`` (Argoverse 2's
three-way and bucketed metrics), ``camera_motion``, ``bench_formats`` (TAPVid-3D, DeepDeform),
``evaluate`` (a run folder scored, ``taichi-flow eval``).
"""

__all__ = ["metrics", "av2", "camera_motion", "bench_formats", "evaluate"]
