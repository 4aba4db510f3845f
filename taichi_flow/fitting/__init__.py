"""Fitting a recording: ``FitConfig`` and its resolution (``presets``), the motion estimate, point
sampling, the guides, the fit loop and its checkpoints, chunked fits of long recordings, the
progress lines. Uses ``engine`` for the numbers and ``store`` to write the run folder.
"""

__all__ = ["loop", "presets", "motion", "sampling", "guides", "chunked", "progress"]
