"""An Azure Kinect ``.mkv`` via ``open3d.io.AzureKinectMKVReader`` (needs Microsoft's libk4a)."""

from __future__ import annotations

import os
import warnings

import numpy as np

from capture.errors import CaptureError, FrameError, LayoutError
from capture.intrinsics import resolve_intrinsics
from capture.readers.common import VideoRecording, resolve_depth_scale
from capture.recording import DEFAULT_RGBD_FPS, check_fps


class KinectRecording(VideoRecording):
    kind = "kinect"

    def __init__(self, path, *, depth_scale=None, intrinsics=None, fps=None):
        import open3d as o3d

        path = os.fspath(path)
        if not hasattr(o3d.io, "AzureKinectMKVReader"):
            raise CaptureError(f"{path}: this Open3D build has no Azure Kinect support")
        self._reader = o3d.io.AzureKinectMKVReader()
        try:
            ok = self._reader.open(path)
        except RuntimeError as e:
            raise CaptureError(
                f"{path}: reading Azure Kinect .mkv needs Microsoft's libk4a and libk4arecord "
                f"(Azure Kinect SDK); Open3D said: {str(e).strip()}"
            ) from None
        if not ok:
            raise LayoutError(f"{path}: not a readable Azure Kinect .mkv file")
        md = self._reader.get_metadata()
        fps_ = check_fps(fps, "fps override") if fps is not None else DEFAULT_RGBD_FPS
        n = 0
        while not self._reader.is_eof():
            if self._reader.next_frame() is None:
                break
            n += 1
        if n == 0:
            raise LayoutError(f"{path}: the .mkv holds no frames")
        # The Python binding exposes no per-frame timestamps or calibration: frames are evenly spaced.
        self._t_us = (np.arange(n) * 1e6 / fps_).astype(np.int64)
        self._next = n
        K = (
            resolve_intrinsics(intrinsics, md.height, md.width, "intrinsics override")
            if intrinsics is not None
            else None
        )
        if K is None:
            warnings.warn(
                f"{path}: Open3D does not expose the Kinect calibration; pass intrinsics= to back-project", stacklevel=3
            )
        super().__init__(
            path,
            num_frames=n,
            times=self._t_us / 1e6,
            fps=fps_,
            intrinsics=K,
            depth_scale=resolve_depth_scale(depth_scale, 1000.0, path),
        )

    def _read(self, i):
        rgbd = self._seek_read(i)
        if rgbd is None:
            raise FrameError(f"{self.path}#frame{i}: the reader returned no frame")
        return self._frame_from(i, rgbd)
