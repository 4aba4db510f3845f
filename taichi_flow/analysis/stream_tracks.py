"""``taichi_flow.Stream``: the sliding-window fit (``fitting.stream.Stream``) whose tracks carry
the offline tracks.npz's ``confidence``, ``visible`` and ``occluded`` (docs/formats.md).

The stream keeps no field once a window is done, so each track step's confidence is taken while
its window's field is there: ``confidence.pair_signals`` of the tracks' positions against the new
frame's fitted points with that field (the preset's relaxed threshold, the stream's last
truncation radius; no free-space term, as ``confidence.track_confidence``), multiplied along the
track by ``Stream.tracks``. At each depth frame the tracks' positions are tested against its
depth image: ``tracks.visibility`` and ``confidence.track_occlusion``, as ``taichi-flow track``
does.
"""

from __future__ import annotations

import numpy as np

from taichi_flow.fitting import stream as _stream


class Stream(_stream.Stream):
    __doc__ = _stream.Stream.__doc__

    def _track_step(self, field, T: int, frame: int, points, flow, next_points):
        from taichi_flow.analysis.confidence import confidence, pair_signals, relaxed_threshold

        radius = float(np.sqrt(self._tau) / self.units.scale)  # the objective's last truncation radius, metres
        sig = pair_signals(
            field, self.units, T, frame, points, next_points, radius=radius, flow=np.asarray(flow, np.float32)
        )
        return confidence(sig, relaxed_threshold(self.cfg.preset))

    def _track_seen(self, points, depth) -> None:
        if depth is None or self.K is None:
            return
        from taichi_flow.analysis.confidence import track_occlusion
        from taichi_flow.analysis.tracks import visibility

        d = np.asarray(depth, np.float32)
        p = np.asarray(points, np.float64)[None]
        self.track_seen.append((visibility(p, [d], self.K)[0], track_occlusion(p, [d], self.K)[0]))
