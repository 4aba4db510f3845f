"""What a user can fix, in one place (no Taichi here: the CLI imports this before any work).

``UserError`` is the root of taichi_flow's own errors that mean bad input, not a bug: a bad
path, a bad file, a bad option value, a run folder another process holds. Each subclass lives
beside the code that raises it (``store.folder.RunFolderError``, ``fitting.loop.FitError``,
``app.batch.BatchError``, ...). ``BadInput`` is the one for a value the user gave (an option, a
file's contents) where a ``ValueError`` was raised before: it is a ``ValueError`` too, so that
code which caught the ``ValueError`` still does.

The packages below taichi_flow that must not import it (``capture``, the front end, and
``taichi_flow.engine``, the leaf) have their own roots: ``user_errors()`` lists them beside
``UserError``, and is what ``taichi-flow`` (``app.cli.main``) and ``batch`` catch to print one
line and exit 2 (a batch: mark the recording failed). Anything else is a bug and keeps its
traceback.
"""

from __future__ import annotations


class UserError(Exception):
    """Bad input a user can fix; the message names the file or option and the problem, in one line."""


class BadInput(UserError, ValueError):
    """A value the user gave (an option, a file's contents, a recording) that cannot be used."""


def user_errors() -> tuple[type[BaseException], ...]:
    """The exception types that mean bad input rather than a bug: ``UserError``, the front end's
    (``capture.errors.CaptureError``, ``capture.sequence.SequenceError``), the engine's
    (``engine.device.DeviceUnavailable``: ``--arch cuda`` without a GPU), and a path that is
    missing or in the way (``FileNotFoundError``, ``FileExistsError``)."""
    from capture.errors import CaptureError
    from capture.sequence import SequenceError
    from taichi_flow.engine.device import DeviceUnavailable

    return (UserError, CaptureError, SequenceError, DeviceUnavailable, FileNotFoundError, FileExistsError)
