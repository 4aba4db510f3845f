"""Questions asked of a fitted field: ``query`` (flow of a frame, of an image), ``tracks`` (points
carried through every frame, visibility), ``summary`` (the end-of-fit report).
"""

__all__ = ["query", "tracks", "summary"]
