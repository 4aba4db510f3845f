"""The Open3D RGB-D folder: ``color/*.png|jpg`` + ``depth/*.png`` (uint16, 1000 per metre) + the
intrinsics beside them (``common.find_intrinsics``: an Open3D JSON, ``intrinsics.txt`` / ``K.txt``
as a 3x3 or 4x4 text matrix, or a ROS ``camera_info.yaml``); optional ``timestamps.txt``,
``meta.json``, ``trajectory.log``, ``gt/``.
"""

from __future__ import annotations

import os

from capture.errors import LayoutError
from capture.readers.common import (
    K_source,
    folder_intrinsics,
    fps_source,
    list_files,
    read_color,
    read_depth_png,
    resolve_depth_scale,
)
from capture.recording import DEFAULT_RGBD_FPS, Frame, Recording, frame_times, poses_for, read_meta

COLOR_EXT = (".png", ".jpg", ".jpeg")


class Open3DRecording(Recording):
    kind = "open3d"

    def __init__(self, path, *, depth_scale=None, intrinsics=None, fps=None):
        path = os.fspath(path)
        ddir = os.path.join(path, "depth")
        self.depth_files = list_files(ddir, (".png",))
        if not self.depth_files:
            raise LayoutError(f"{ddir}: no depth PNG files")
        cdir = next(
            (os.path.join(path, d) for d in ("color", "image", "rgb") if os.path.isdir(os.path.join(path, d))), None
        )
        self.color_files = list_files(cdir, COLOR_EXT) if cdir else None
        n = len(self.depth_files)
        if self.color_files is not None and len(self.color_files) != n:
            raise LayoutError(
                f"{path}: {len(self.color_files)} colour images in {cdir} but {n} depth "
                f"images in {ddir}: every frame needs one of each"
            )
        meta = read_meta(path)
        scale = resolve_depth_scale(depth_scale if depth_scale is not None else meta.get("depth_scale"), 1000.0, path)
        depth0 = read_depth_png(self.depth_files[0], scale)  # validates type before anything else
        H, W = depth0.shape
        K, k_src = folder_intrinsics(path, intrinsics, H, W, required=True)
        K.check_size(H, W, self.depth_files[0], K_source(path, intrinsics))
        if self.color_files is not None:
            read_color(self.color_files[0], (H, W))
        times, fps_, t0 = frame_times(path, n, fps, DEFAULT_RGBD_FPS)
        super().__init__(
            path,
            num_frames=n,
            times=times,
            fps=fps_,
            intrinsics=K,
            depth_scale=scale,
            poses=poses_for(path, n),
            start_time=t0,
        )
        self.intrinsics_source = k_src
        self.depth_scale_source = (
            "option"
            if depth_scale is not None
            else "meta.json"
            if meta.get("depth_scale") is not None
            else "assumed (16-bit millimetres)"
        )
        self.fps_source = fps_source(path, fps)

    def frame_source(self, i):
        return self.depth_files[i]

    def _read(self, i):
        size = self.intrinsics.image_size
        depth = read_depth_png(self.depth_files[i], self.depth_scale, size)
        color = read_color(self.color_files[i], size) if self.color_files is not None else None
        return Frame(index=i, time=float(self.times[i]), depth=depth, color=color, source=self.depth_files[i])
