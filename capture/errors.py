"""Exceptions of the RGB-D front end.

Every ``CaptureError`` message names the file (or folder) and the problem, so that a user can
fix the recording without reading code. ``CaptureError`` derives from ``ValueError``: bad input
is a value problem, and callers that catch ``ValueError`` keep working.
"""

from __future__ import annotations


class CaptureError(ValueError):
    """A recording, frame, intrinsics file or capture device could not be used."""


class LayoutError(CaptureError):
    """The path is missing, empty, or not a recording layout that ``capture.open`` knows."""


class FrameError(CaptureError):
    """One frame file is unreadable, corrupt, of the wrong type or of the wrong size."""


class IntrinsicsError(CaptureError):
    """An intrinsics file or matrix is malformed or does not match the images."""


class NoDeviceError(CaptureError):
    """No capture device (RealSense) was found."""


class OptionError(CaptureError):
    """An option value given to a capture function (the synthetic renderer's frames, image size,
    scene, sensor, ...) that is out of range or unknown; the message names the option."""
