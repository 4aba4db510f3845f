"""Writes real ROS 1 / ROS 2 (sqlite3, MCAP) bags with rosbags' own writers and typestores, from
a recording that ``capture.open`` reads (the synthetic renderer's), for the bag reader's tests.

Stamps: frame i's depth header stamp is T0 + round(times[i] * 1e9) ns; colour stamps are offset
by ``color_dt_ns``; receive (record) times lag the stamps by ``LATENCY_NS`` plus i ms, so that a
reader pairing by receive time instead of header stamp gets different times.
"""

from __future__ import annotations

import os
import shutil
import struct

import cv2
import numpy as np

T0 = 1_700_000_000_123_456_789  # ns: an absolute stamp like a real camera's
LATENCY_NS = 7_000_000


def typestore(ros2: bool):
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)


def header(ts, ros2, stamp_ns, i, frame="camera_color_optical_frame"):
    Time = ts.types["builtin_interfaces/msg/Time"]
    Header = ts.types["std_msgs/msg/Header"]
    t = Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
    return Header(stamp=t, frame_id=frame) if ros2 else Header(seq=i, stamp=t, frame_id=frame)


def image(ts, ros2, stamp_ns, i, arr, encoding, *, big_endian=False, pad=0):
    """sensor_msgs/Image from an (H, W[, C]) array, rows padded by ``pad`` bytes."""
    H, W = arr.shape[:2]
    a = np.ascontiguousarray(arr)
    if a.dtype.itemsize > 1:
        a = a.astype(a.dtype.newbyteorder(">" if big_endian else "<"))
    rows = a.view(np.uint8).reshape(H, -1)
    step = rows.shape[1] + pad
    buf = np.zeros((H, step), np.uint8)
    buf[:, : rows.shape[1]] = rows
    return ts.types["sensor_msgs/msg/Image"](
        header=header(ts, ros2, stamp_ns, i),
        height=H,
        width=W,
        encoding=encoding,
        is_bigendian=int(big_endian),
        step=step,
        data=buf.reshape(-1),
    )


def compressed(ts, ros2, stamp_ns, i, data: bytes, fmt):
    return ts.types["sensor_msgs/msg/CompressedImage"](
        header=header(ts, ros2, stamp_ns, i), format=fmt, data=np.frombuffer(data, np.uint8).copy()
    )


def camera_info(ts, ros2, stamp_ns, i, K, W, H, D=(0.01, -0.02, 0.0, 0.0, 0.003)):
    roi = ts.types["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    P = np.zeros((3, 4))
    P[:, :3] = K
    arrs = dict(d=np.array(D, float), k=np.asarray(K, float).reshape(-1), r=np.eye(3).reshape(-1), p=P.reshape(-1))
    if not ros2:
        arrs = {k.upper(): v for k, v in arrs.items()}
    return ts.types["sensor_msgs/msg/CameraInfo"](
        header=header(ts, ros2, stamp_ns, i),
        height=H,
        width=W,
        distortion_model="plumb_bob",
        binning_x=0,
        binning_y=0,
        roi=roi,
        **arrs,
    )


def compressed_depth_png(mm: np.ndarray) -> bytes:
    """compressed_depth_image_transport's 16UC1 wire format: a 12-byte config header, then PNG."""
    ok, png = cv2.imencode(".png", mm.astype(np.uint16))
    assert ok
    return struct.pack("<iff", 0, 0.0, 0.0) + png.tobytes()


def encode_rvl(values: np.ndarray) -> bytes:
    """RVL, transcribed literally from the reference encoder (Wilson 2017, CompressRVL/EncodeVLE)."""
    out, state = [], {"word": 0, "n": 0}

    def vle(v):
        while True:
            nib = v & 7
            v >>= 3
            if v:
                nib |= 8
            state["word"] = ((state["word"] << 4) | nib) & 0xFFFFFFFF
            state["n"] += 1
            if state["n"] == 8:
                out.append(state["word"])
                state["word"], state["n"] = 0, 0
            if not v:
                break

    x = [int(v) for v in values.ravel()]
    i, prev, n = 0, 0, len(x)
    while i < n:
        zeros = 0
        while i < n and x[i] == 0:
            i += 1
            zeros += 1
        vle(zeros)
        nonzeros, j = 0, i
        while j < n and x[j] != 0:
            j += 1
            nonzeros += 1
        vle(nonzeros)
        for _ in range(nonzeros):
            cur = x[i]
            i += 1
            delta = cur - prev
            vle(((delta << 1) ^ (delta >> 31)) & 0xFFFFFFFF)
            prev = cur
    if state["n"]:
        out.append((state["word"] << (4 * (8 - state["n"]))) & 0xFFFFFFFF)
    return np.array(out, dtype="<u4").tobytes()


def compressed_depth_rvl(mm: np.ndarray) -> bytes:
    H, W = mm.shape
    return struct.pack("<iff", 0, 0.0, 0.0) + struct.pack("<II", W, H) + encode_rvl(mm)


class Source:
    """What a bag is written from: raw depth (uint16 mm), RGB colour, K, times of a recording."""

    def __init__(self, rec):
        self.K = rec.intrinsics.K
        self.H, self.W = rec.intrinsics.image_size
        self.times = rec.times.copy()
        self.mm = [cv2.imread(p, cv2.IMREAD_UNCHANGED) for p in rec.depth_files]
        self.rgb = [rec[i].color for i in range(len(rec))]
        self.depth_m = [rec[i].depth for i in range(len(rec))]
        self.stamps = T0 + np.round(self.times * 1e9).astype(np.int64)


def write_bag(
    path,
    src: Source,
    fmt="ros1",
    *,
    depth="16UC1",
    color="rgb8",
    depth_topic="/camera/depth/image_raw",
    color_topic="/camera/color/image_raw",
    info=True,
    color_info=True,
    color_dt_ns=3_000_000,
    big_endian=False,
    pad=0,
    info_size=None,
    color_scale=1,
    extra=None,
):
    """Write ``src`` to a bag at ``path`` (a .bag file for "ros1", a folder for "sqlite3"/"mcap").

    depth: "16UC1", "mono16", "32FC1", "compressedDepth" (PNG), "rvl" or any other encoding string
    (written as 16-bit data under that name); color: an Image encoding, "png" (CompressedImage) or
    None. info_size: (H, W) written in the CameraInfo instead of the images'. color_scale: colour
    images downsampled by this factor (mismatched sizes). extra: callable(writer, add, write)
    for more topics. Returns the path.
    """
    ros2 = fmt != "ros1"
    ts = typestore(ros2)
    ser = (lambda m, t: ts.serialize_cdr(m, t)) if ros2 else (lambda m, t: ts.serialize_ros1(m, t))
    if ros2:
        from rosbags.rosbag2 import StoragePlugin, Writer

        w = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3)
    else:
        from rosbags.rosbag1 import Writer

        w = Writer(path)
    IMG, CMP, INFO = "sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/CameraInfo"
    with w:
        conns = {}

        def add(topic, typ):
            conns[topic] = (w.add_connection(topic, typ, typestore=ts), typ)

        def write(topic, t_ns, msg):
            c, typ = conns[topic]
            w.write(c, int(t_ns), ser(msg, typ))

        dtyp = CMP if depth in ("compressedDepth", "rvl") else IMG
        add(depth_topic, dtyp)
        if color is not None:
            add(color_topic, CMP if color == "png" else IMG)
        base = depth_topic.rsplit("/", 1)[0] if depth_topic.endswith("/compressedDepth") else depth_topic
        ns_d = base.rsplit("/", 1)[0]  # image_transport: /ns/image_raw/compressedDepth beside /ns/camera_info
        ns_c = color_topic.rsplit("/", 1)[0]
        if info:
            add(ns_d + "/camera_info", INFO)
        if color is not None and color_info:
            add(ns_c + "/camera_info", INFO)
        for i in range(len(src.times)):
            st = int(src.stamps[i])
            rt = st + LATENCY_NS + i * 1_000_000
            mm = src.mm[i]
            if depth == "32FC1":
                d = src.depth_m[i].copy()
                d[d == 0] = np.nan
                msg = image(ts, ros2, st, i, d.astype(np.float32), "32FC1", big_endian=big_endian, pad=pad)
            elif depth == "compressedDepth":
                msg = compressed(ts, ros2, st, i, compressed_depth_png(mm), "16UC1; compressedDepth png")
            elif depth == "rvl":
                msg = compressed(ts, ros2, st, i, compressed_depth_rvl(mm), "16UC1; compressedDepth rvl")
            else:
                msg = image(ts, ros2, st, i, mm, depth, big_endian=big_endian, pad=pad)
            write(depth_topic, rt, msg)
            if color is not None:
                rgb = src.rgb[i][::color_scale, ::color_scale]
                cst = st + color_dt_ns
                if color == "png":
                    ok, png = cv2.imencode(".png", np.ascontiguousarray(rgb[:, :, ::-1]))
                    cmsg = compressed(ts, ros2, cst, i, png.tobytes(), "rgb8; png compressed bgr8")
                else:
                    conv = {
                        "rgb8": rgb,
                        "bgr8": rgb[:, :, ::-1],
                        "rgba8": np.dstack([rgb, np.full(rgb.shape[:2], 255, np.uint8)]),
                        "bgra8": np.dstack([rgb[:, :, ::-1], np.full(rgb.shape[:2], 7, np.uint8)]),
                        "mono8": rgb[:, :, 1],
                    }.get(color, rgb)
                    cmsg = image(ts, ros2, cst, i, conv, color, pad=pad)
                write(color_topic, rt + 2_000_000, cmsg)
            H, W = info_size or (src.H, src.W)
            if info and i == 0:
                write(ns_d + "/camera_info", rt, camera_info(ts, ros2, st, i, src.K, W, H))
            if color is not None and color_info and i == 0:
                write(ns_c + "/camera_info", rt, camera_info(ts, ros2, st, i, src.K, W, H))
        if extra is not None:
            extra(w, add, write)
    return os.fspath(path)


def bare_storage_file(bag_dir, ext):
    """The one storage file (.mcap / .db3) inside a ROS 2 bag folder, copied beside it."""
    f = [n for n in os.listdir(bag_dir) if n.endswith(ext)]
    assert len(f) == 1, os.listdir(bag_dir)
    out = os.path.join(os.path.dirname(bag_dir), os.path.basename(bag_dir) + ext)
    shutil.copyfile(os.path.join(bag_dir, f[0]), out)
    return out


_SOURCE = {}


def synthetic_source(tmp_path_factory) -> Source:
    """The bag tests' source: a 4-frame 160x120 synthetic recording (seed 3), rendered once per session."""
    if "src" not in _SOURCE:
        import capture
        from capture import synthetic

        path = synthetic.render(tmp_path_factory.mktemp("rosbag-src") / "rec", frames=4, width=160, height=120, seed=3)
        _SOURCE["rec"] = capture.open(path)
        _SOURCE["src"] = Source(_SOURCE["rec"])
    return _SOURCE["src"]
