"""capture: the RGB-D front end of taichi-flow.

``capture.open(path)`` detects a recording's layout (Open3D folder, TUM RGB-D, RealSense .bag,
Azure Kinect .mkv, a folder of point-cloud frames, an Argoverse 2 log) and returns a lazy
``Recording``; ``Recording.to_sequence(**preprocessing)`` makes the ``capture.Sequence``
that a field is fitted to. Submodules: ``opening`` (the layout detection), ``readers`` (one per
format: ``open3d_folder``, ``tum``, ``point_folder``, ``realsense_bag``, ``kinect_mkv``, ``rosbag``,
``argoverse``), ``timing`` (pairing colour with depth), ``intrinsics``, ``geometry``,
``preprocess``, ``appearance`` (the colour guide), ``record`` (RealSense capture), ``synthetic``
(the renderer with exact ground truth, imported on first use), ``sensor_noise``.
"""

from __future__ import annotations

import importlib
import os

from capture.geometry import backproject_depth  # noqa: F401
from capture.sequence import Sequence, SequenceError  # noqa: F401
from capture.errors import CaptureError, FrameError, IntrinsicsError, LayoutError, NoDeviceError  # noqa: F401
from capture.intrinsics import TUM_DEFAULT, Intrinsics, load_intrinsics  # noqa: F401
from capture.recording import Frame, Recording  # noqa: F401

_LAZY = ("synthetic", "record", "preprocess", "readers")


def open(  # noqa: A001 - the API name
    path: str | os.PathLike,
    *,
    depth_scale: float | None = None,
    intrinsics: object = None,
    fps: float | None = None,
    **options: object,
) -> Recording:
    """Open a recording lazily; frames are read when accessed.

    path: a folder, a .bag/.mcap/.db3/.mkv file, or a ROS 2 bag folder. depth_scale: depth units per metre (default 1000 for the
    Open3D layout, 5000 for TUM, the bag's own for RealSense). intrinsics: an Intrinsics, an
    Open3D JSON path, or a (3, 3) K (the image size then comes from the frames). fps: frames per
    second, overriding what the recording says (times become i / fps). options (ROS bags and
    MCAP only, see ``capture.readers.rosbag``): depth_topic, color_topic, info_topic (topic names), start,
    end (seconds from the first depth frame's header stamp), every (keep every N-th frame).
    Raises a CaptureError subclass naming the file and the problem.
    """
    from capture.opening import open_recording

    return open_recording(path, depth_scale=depth_scale, intrinsics=intrinsics, fps=fps, **options)


def __getattr__(name: str) -> object:
    if name in _LAZY:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module 'capture' has no attribute {name!r}")
