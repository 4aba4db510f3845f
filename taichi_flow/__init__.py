"""taichi-flow: EulerFlow scene flow and long-horizon point tracks, fitted in Taichi.

Nothing here calls ``ti.init``: call ``taichi_flow.engine.runtime.init()`` (or let ``fit`` do it).
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any, Callable

from capture.sequence import Sequence, SequenceError  # noqa: F401

from taichi_flow._version import __version__  # noqa: F401


if TYPE_CHECKING:
    from capture.recording import Recording
    from taichi_flow.fitting.loop import FitConfig, FitResult
    from taichi_flow.runs.run import Run


def fit(
    data: Sequence | Recording | str | os.PathLike,
    config: FitConfig | None = None,
    *,
    out: str | os.PathLike | None = None,
    resume: bool = False,
    callback: Callable[[int, Any, dict], Any] | None = None,
) -> FitResult:
    """Fit an EulerFlow field -> FitResult; with ``out``, write the run folder there.

    data: a ``Sequence`` (fitted as it is: ``taichi_flow.fitting.loop.fit``), or a recording, as a
    path (any layout ``capture.open`` reads, or a sequence .npz) or an opened ``capture``
    Recording: read and fitted as ``taichi-flow fit`` does (``taichi_flow.app.jobs.FitJob``), so
    that ``FitConfig(preset="auto", field="auto")`` (the default) makes the command's choices,
    preprocessing included (an RGB-D recording's table plane removed). Flow, tracks and metrics
    are the commands' (``taichi-flow flow/track/eval OUT``) or ``load_run(out)``'s."""
    from capture.sequence import Sequence as _Sequence
    from taichi_flow.fitting.loop import FitConfig as _FitConfig, fit as _fit

    if isinstance(data, _Sequence):
        return _fit(data, config, out=out, resume=resume, callback=callback)
    from taichi_flow.app.jobs import FitJob

    cfg = config or _FitConfig()
    job = FitJob(
        input=data,
        config=cfg,
        out=None if out is None else os.fspath(out),
        resume=resume,
        results=False,
        quiet=not cfg.progress,
        messages=False,
    )
    return job.run(callback)


def load_run(path: str | os.PathLike) -> Run:
    """Open a run folder written by ``taichi-flow fit`` (or ``FitResult.save``) -> Run (config, field,
    sequence, units); ``run.flow(frame)`` is a frame's scene flow, ``run.track(points, from_frame)``
    carries points through every frame."""
    from taichi_flow.runs.run import load_run as _load

    return _load(os.fspath(path))


def __getattr__(name: str) -> Any:
    if name in ("FitConfig", "FitResult"):
        from taichi_flow.fitting import loop as fit_loop

        return getattr(fit_loop, name)
    if name == "Stream":  # the sliding-window fit whose tracks carry their confidence and visibility
        from taichi_flow.analysis.stream_tracks import Stream

        return Stream
    if name == "StreamResult":
        from taichi_flow.fitting import stream

        return stream.StreamResult
    raise AttributeError(name)
