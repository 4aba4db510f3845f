"""The run folder on disk: ``folder`` (``RunFolder``: which files a fit writes, atomically),
``locks`` (one writer per folder), ``names`` (free names for new runs).
"""

__all__ = ["folder", "locks", "names"]
