"""Opening a recording: ``detect`` its layout, open it with its reader (``open_recording``, what
``capture.open`` calls), and say how it was read (``recording_table``, ``taichi-flow info``).

Layouts, in the order they are tried (each read by one module of ``capture.readers``):

- ``.bag`` / ``.mcap`` / ``.db3`` files and ROS 2 bag folders (``metadata.yaml``): ``rosbag``,
  except the RealSense SDK's own ``.bag`` layout: ``realsense_bag`` (Open3D's reader).
- ``.mkv``: ``kinect_mkv`` (Azure Kinect).
- Argoverse 2 logs (``sensors/lidar/*.feather``, or a folder holding one such log): ``argoverse``.
- ``rgb.txt`` + ``depth.txt``: ``tum`` (TUM RGB-D).
- ``depth/`` (+ ``color/``): ``open3d_folder``.
- ``.ply``/``.pcd``/``.npy``/``.npz`` frames: ``point_folder``.
"""

from __future__ import annotations

import glob
import os

import numpy as np

from capture.errors import CaptureError, LayoutError
from capture.readers.common import list_files
from capture.readers.kinect_mkv import KinectRecording
from capture.readers.open3d_folder import Open3DRecording
from capture.readers.point_folder import POINT_EXT, PointsRecording
from capture.readers.realsense_bag import RealSenseRecording
from capture.readers.tum import TUMRecording
from capture.recording import Recording


def detect(path) -> str:
    """The layout of ``path``: "open3d", "tum", "realsense", "rosbag", "kinect", "points" or "av2".

    Raises LayoutError for a missing path, an empty folder, or an unknown layout.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise LayoutError(f"{path}: no such file or folder")
    if os.path.isfile(path):
        ext = os.path.splitext(path)[1].lower()
        if ext == ".bag":
            from capture.readers.rosbag import is_realsense_sdk_bag, is_ros1_bag

            # A ROS 1 bag goes through rosbags, unless it is the RealSense SDK's own layout.
            return "rosbag" if is_ros1_bag(path) and not is_realsense_sdk_bag(path) else "realsense"
        if ext in (".mcap", ".db3"):
            return "rosbag"
        if ext == ".mkv":
            return "kinect"
        raise LayoutError(
            f"{path}: unknown recording file type {ext or '(none)'!r}; expected a folder, a "
            f"ROS or RealSense .bag, an .mcap or .db3 file, or an Azure Kinect .mkv"
        )
    entries = [e for e in os.listdir(path) if not e.startswith(".")]
    if not entries:
        raise LayoutError(f"{path}: the folder is empty")
    if os.path.isfile(os.path.join(path, "metadata.yaml")):
        return "rosbag"  # a ROS 2 bag folder
    if _is_av2_log(path) or _single_av2_log(path, entries):
        return "av2"
    tum = [n for n in ("rgb.txt", "depth.txt") if os.path.isfile(os.path.join(path, n))]
    if len(tum) == 2:
        return "tum"
    if tum:
        missing = "depth.txt" if tum == ["rgb.txt"] else "rgb.txt"
        raise LayoutError(
            f"{os.path.join(path, missing)}: missing; a TUM RGB-D folder needs both rgb.txt and "
            f"depth.txt (found only {tum[0]})"
        )
    if os.path.isdir(os.path.join(path, "depth")):
        return "open3d"
    if list_files(path, POINT_EXT):
        return "points"
    raise LayoutError(
        f"{path}: unknown recording layout; expected depth/ (+ color/) with an intrinsics JSON (Open3D), "
        f"rgb.txt + depth.txt (TUM RGB-D), .ply/.pcd/.npy/.npz frames, or sensors/lidar/*.feather "
        f"(Argoverse 2); found {', '.join(sorted(entries)[:8])}"
    )


def _is_av2_log(path) -> bool:
    return bool(glob.glob(os.path.join(path, "sensors", "lidar", "*.feather")))


def _single_av2_log(path, entries) -> str | None:
    """A folder holding exactly one Argoverse 2 log folder (as the AV2 downloads are laid out)."""
    if len(entries) == 1 and _is_av2_log(os.path.join(path, entries[0])):
        return os.path.join(path, entries[0])
    return None


READERS = {
    "open3d": Open3DRecording,
    "tum": TUMRecording,
    "points": PointsRecording,
    "realsense": RealSenseRecording,
    "kinect": KinectRecording,
}


def open_recording(path, *, depth_scale=None, intrinsics=None, fps=None, **options) -> Recording:
    """Detect the layout of ``path`` and open it lazily (see ``capture.open``).

    options: those of ROS bags and MCAP files only (``capture.readers.rosbag.OPTION_NAMES``: depth_topic,
    color_topic, info_topic, start, end, every); None values are ignored.
    """
    kind = detect(path)
    options = {k: v for k, v in options.items() if v is not None}
    if kind == "rosbag":
        from capture.readers.rosbag import RosbagRecording

        return RosbagRecording(path, depth_scale=depth_scale, intrinsics=intrinsics, fps=fps, **options)
    if options:
        raise CaptureError(
            f"{path}: the option(s) {', '.join(sorted(options))} apply to ROS bags and MCAP "
            f"files only, not to a {kind} recording"
        )
    if kind == "av2":
        try:
            import pyarrow  # noqa: F401
        except ImportError:
            raise CaptureError(f"{path}: an Argoverse 2 log needs pyarrow (pip install 'taichi-flow[av2]')") from None
        try:
            from capture.readers.argoverse import AV2Recording
        except ImportError as e:
            raise CaptureError(
                f"{path}: an Argoverse 2 log needs capture.readers.argoverse, which could not be imported ({e})"
            ) from None
        path = os.fspath(path)
        if not _is_av2_log(path):
            path = _single_av2_log(path, [e for e in os.listdir(path) if not e.startswith(".")])
        return AV2Recording(path)
    return READERS[kind](path, depth_scale=depth_scale, intrinsics=intrinsics, fps=fps)


# ---- what a recording was read as (``taichi-flow info``) ---------------------------------------


def recording_table(rec) -> list:
    """Rows (what, value, source) describing how ``rec`` is read: frames, image size, intrinsics,
    depth scale, the depth range a plain fit uses, fps, duration, poses, ground truth. ``source``
    says where a value came from: a file found beside the frames, an option, the data, or
    "assumed" (a default nobody stated)."""
    from capture.preprocess import Preprocessing, describe_depth_range

    rows = [("layout", rec.kind, ""), ("frames", str(len(rec)), "")]
    K = rec.intrinsics
    if rec.is_rgbd:
        rows.append(
            ("image size", "-" if K is None else f"{K.width} x {K.height} (width x height)", "the depth images")
        )
        ksrc = getattr(rec, "intrinsics_source", None) or (
            f"CameraInfo {rec.info_topic}" if getattr(rec, "info_topic", None) else "the recording's metadata"
        )
        rows.append(
            (
                "intrinsics",
                "none" if K is None else f"fx {K.fx:g}, fy {K.fy:g}, cx {K.cx:g}, cy {K.cy:g}",
                "missing" if K is None else ksrc,
            )
        )
        rows.append(
            (
                "depth scale",
                f"{rec.depth_scale:g} units per metre",
                getattr(rec, "depth_scale_source", None) or "the recording's metadata or reader",
            )
        )
        pre = Preprocessing(rec.path, True)
        n = len(rec)
        sample = np.unique(np.linspace(0, n - 1, min(5, n)).round().astype(int)) if n else []
        pre.choose_depth_range([rec[int(k)].depth for k in sample])
        d = pre.depth_range_data or {}
        rows.append(
            (
                "depth range",
                f"{pre.depth_range[0]:.2f}-{pre.depth_range[1]:.2f} m",
                describe_depth_range(pre.to_dict()).split(" (", 1)[-1].rstrip(")"),
            )
        )
        if "valid_m" in d:
            rows.append(
                ("valid depth", f"{d['valid_m'][0]:.3f}-{d['valid_m'][1]:.3f} m", f"{d['frames']} sampled frame(s)")
            )
    else:
        rows.append(("depth range", "off", "point clouds: only depth_range= (--depth-range) sets one"))
    rows.append(("fps", f"{rec.fps:g}", getattr(rec, "fps_source", None) or "the recording's timestamps"))
    rows.append(("duration", f"{float(rec.times[-1]) if len(rec) else 0.0:.3f} s", ""))
    rows.append(("poses", "yes" if rec.poses is not None else "no", ""))
    rows.append(("ground truth", "yes" if getattr(rec, "has_gt", False) else "no", ""))
    return rows


def format_table(rows) -> str:
    """``recording_table``'s rows as aligned text, one row a line."""
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    return "\n".join(f"  {a:<{w0}}  {b:<{w1}}  {c}".rstrip() for a, b, c in rows)
