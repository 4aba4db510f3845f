"""A RealSense SDK ``.bag`` via ``open3d.t.io.RSBagReader`` (other ROS 1 bags are read by
``capture.readers.rosbag``).
"""

from __future__ import annotations

import os

import numpy as np

from capture.errors import CaptureError, LayoutError
from capture.intrinsics import Intrinsics, resolve_intrinsics
from capture.readers.common import VideoRecording, resolve_depth_scale
from capture.recording import DEFAULT_RGBD_FPS, check_fps


class RealSenseRecording(VideoRecording):
    kind = "realsense"

    def __init__(self, path, *, depth_scale=None, intrinsics=None, fps=None):
        import open3d as o3d

        path = os.fspath(path)
        if not hasattr(o3d.t.io, "RSBagReader"):
            raise CaptureError(f"{path}: this Open3D build has no RealSense support (o3d.t.io.RSBagReader)")
        self._reader = o3d.t.io.RSBagReader()
        if not self._reader.open(path):
            raise LayoutError(f"{path}: not a readable RealSense .bag file")
        md = self._reader.metadata
        t_us = []
        while not self._reader.is_eof():
            rgbd = self._reader.next_frame()
            if rgbd.depth.is_empty():
                break
            t_us.append(self._reader.get_timestamp())
        if len(t_us) == 0:
            raise LayoutError(f"{path}: the .bag holds no depth frames")
        self._t_us = np.asarray(t_us, dtype=np.int64)
        self._next = len(t_us)
        scale = resolve_depth_scale(depth_scale, md.depth_scale, path)
        if intrinsics is not None:
            K = resolve_intrinsics(intrinsics, md.height, md.width, "intrinsics override")
        else:
            K = Intrinsics.from_open3d(md.intrinsics, f"{path} metadata")
        n = len(t_us)
        if fps is not None:
            fps_ = check_fps(fps, "fps override")
            times = np.arange(n) / fps_
        else:
            times = (self._t_us - self._t_us[0]) / 1e6
            fps_ = float(md.fps) if md.fps > 0 else DEFAULT_RGBD_FPS
        super().__init__(
            path,
            num_frames=n,
            times=times,
            fps=fps_,
            intrinsics=K,
            depth_scale=scale,
            start_time=float(self._t_us[0]) / 1e6,
        )

    def _read(self, i):
        return self._frame_from(i, self._seek_read(i))
