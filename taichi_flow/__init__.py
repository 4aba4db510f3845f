"""taichi-flow: EulerFlow scene flow and long-horizon point tracks, fitted in Taichi.

Nothing here calls ``ti.init``: call ``taichi_flow.engine.runtime.init()`` (or let ``fit`` do it).
"""

from capture.sequence import Sequence, SequenceError  # noqa: F401

from taichi_flow._version import __version__  # noqa: F401


def fit(sequence, config=None, *, out=None, resume=False, callback=None):
    """Fit an EulerFlow field to a Sequence -> FitResult; with ``out``, write the run folder there.
    See ``taichi_flow.fitting.loop.fit``."""
    from taichi_flow.fitting.loop import fit as _fit

    return _fit(sequence, config, out=out, resume=resume, callback=callback)


def load_run(path):
    """Open a run folder written by ``taichi-flow fit`` (or ``FitResult.save``) -> Run (config, field,
    sequence, units); ``run.flow(frame)`` is a frame's scene flow, ``run.track(points, from_frame)``
    carries points through every frame."""
    from taichi_flow.runs.run import load_run as _load

    return _load(path)


def __getattr__(name):
    if name in ("FitConfig", "FitResult"):
        from taichi_flow.fitting import loop as fit_loop

        return getattr(fit_loop, name)
    if name in ("Stream", "StreamResult"):
        from taichi_flow.fitting import stream

        return getattr(stream, name)
    raise AttributeError(name)
