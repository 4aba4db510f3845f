"""ROS recordings as RGB-D Recordings, read through ``rosbags`` (pure Python, no ROS install).

Containers: a ROS 1 ``.bag``; a ROS 2 bag folder (``metadata.yaml`` with sqlite3 ``.db3`` or
``.mcap`` storage); a bare ``.mcap`` or ``.db3`` file. The RealSense SDK's own ``.bag`` (topics
under ``/device_0/``) is left to Open3D's reader (``realsense_bag.RealSenseRecording``).

Messages understood:
- depth: ``sensor_msgs/Image`` 16UC1 / mono16 (depth units, 1000 per metre unless ``depth_scale``
  says otherwise; 0 = invalid) or 32FC1 (metres; NaN, inf and <= 0 = invalid), row ``step`` and
  ``is_bigendian`` honoured; ``sensor_msgs/CompressedImage`` "compressedDepth" (a 12-byte
  header ``int32 format, float32 quant_a, float32 quant_b``, then PNG or RVL; 32FC1 payloads are
  quantised inverse depth, depth = quant_a / (value - quant_b));
- colour: ``Image`` rgb8, bgr8, rgba8, bgra8, mono8, and ``CompressedImage`` JPEG/PNG;
- intrinsics: the first ``sensor_msgs/CameraInfo`` of the info topic (ROS 2 ``k``, ROS 1 ``K``,
  row-major 3x3); its distortion model and coefficients are kept in ``rec.distortion`` (frames are
  NOT undistorted).

Frames are paired by ``header.stamp`` (not the time the recorder received them): each depth
frame takes the nearest colour frame within ``PAIR_MAX_DT`` (closest pairs first, each used
once, as TUM's associate.py); depth frames with no colour partner are dropped when a colour
topic is used. ``times`` are header stamps in seconds from the first kept frame. One frame per
stamp: a message repeating an earlier message's stamp on its topic is dropped, and so is one
stamped 0 among stamped ones; each drop is a note (``notes``: the topic, the counts, the stamps),
and a drop that leaves fewer than 2 frames (all stamps 0, say) is a one-line ``LayoutError``.

Opening scans the chosen depth and colour topics once for an index of (receive time, connection,
header stamp) per message; a frame's images are read and decoded when it is asked for.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass, field

import numpy as np

from capture.errors import CaptureError, FrameError, IntrinsicsError, LayoutError
from capture.intrinsics import Intrinsics, resolve_intrinsics, validate_K
from capture.recording import DEFAULT_RGBD_FPS, Frame, Recording, check_fps

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
COLOR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")
PAIR_MAX_DT = 0.02  # seconds: a colour frame pairs with a depth frame at most this far apart in stamp
SCAN_MARGIN = 2.0  # seconds of receive time scanned beyond --start/--end (stamps lag receive times)
ROS1_MAGIC = b"#ROSBAG V2.0\n"
REGISTERED = ("aligned_depth_to_color", "depth_registered", "registered")
TRANSPORTS = ("compressedDepth", "compressed", "theora", "zstd")
OPTION_NAMES = ("depth_topic", "color_topic", "info_topic", "start", "end", "every")


# ---- containers ------------------------------------------------------------------------------


def is_ros1_bag(path) -> bool:
    """True when ``path`` is a file that starts with the ROS 1 bag magic ``#ROSBAG V2.0``."""
    try:
        with open(path, "rb") as f:
            return f.read(len(ROS1_MAGIC)) == ROS1_MAGIC
    except OSError:
        return False


def is_ros_path(path) -> bool:
    """A ROS 1 .bag, a ROS 2 bag folder (metadata.yaml), or a bare .mcap / .db3 file."""
    path = os.fspath(path)
    if os.path.isdir(path):
        return os.path.isfile(os.path.join(path, "metadata.yaml"))
    ext = os.path.splitext(path)[1].lower()
    return ext in (".mcap", ".db3") or (ext == ".bag" and is_ros1_bag(path))


def is_realsense_sdk_bag(path) -> bool:
    """A ROS 1 bag in the RealSense SDK's own layout (``/device_0/sensor_*`` topics)."""
    try:
        with _Bag(path) as bag:
            return any(t.startswith("/device_") for t in bag.topics)
    except CaptureError:
        return False


class _Bag:
    """An open bag: topics, raw messages by receive time, deserialisation; errors become LayoutErrors."""

    def __init__(self, path):
        from pathlib import Path

        self.path = os.fspath(path)
        try:
            from rosbags.highlevel import AnyReader
            from rosbags.typesys import Stores, get_typestore
        except ImportError:
            raise CaptureError(
                f"{self.path}: reading ROS bags and MCAP needs the rosbags package (pip install rosbags)"
            ) from None
        ros1 = os.path.isfile(self.path) and self.path.lower().endswith(".bag")
        store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
        try:
            self.reader = AnyReader([Path(self.path)], default_typestore=store)
            self.reader.open()
        except Exception as e:  # noqa: BLE001 - whatever rosbags raises, the file is unreadable
            raise LayoutError(
                f"{self.path}: not a readable {'ROS 1 bag' if ros1 else 'ROS 2 bag / MCAP'} "
                f"(truncated or corrupt?): {_why(e)}"
            ) from None
        self.is2 = self.reader.is2
        self.topics = {}  # topic -> (msgtype, count, [connections])
        for c in self.reader.connections:
            mt, n, cs = self.topics.get(c.topic, (c.msgtype, 0, []))
            self.topics[c.topic] = (mt, n + c.msgcount, cs + [c])

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        r, self.reader = getattr(self, "reader", None), None
        if r is not None:
            try:
                r.close()
            except Exception:  # noqa: BLE001 - already closed
                pass

    @property
    def start_ns(self) -> int:
        return int(self.reader.start_time)

    @property
    def end_ns(self) -> int:
        return int(self.reader.end_time)

    def messages(self, topic, start=None, stop=None):
        """(connection, receive time ns, raw bytes) of ``topic`` in receive-time order."""
        try:
            yield from self.reader.messages(connections=self.topics[topic][2], start=start, stop=stop)
        except Exception as e:  # noqa: BLE001
            raise LayoutError(
                f"{self.path}: topic {topic}: cannot read its messages (truncated or corrupt?): {_why(e)}"
            ) from None

    def first(self, topic):
        """(receive time ns, raw bytes) of the first message on ``topic``, or None."""
        gen = self.messages(topic)
        try:
            for _, t, raw in gen:
                return t, raw
        finally:
            gen.close()
        return None

    def deserialize(self, raw, topic):
        try:
            return self.reader.deserialize(raw, self.topics[topic][0])
        except Exception as e:  # noqa: BLE001
            raise FrameError(f"{self.path}: topic {topic}: a message cannot be decoded: {_why(e)}") from None

    def stamp(self, raw) -> int:
        """``header.stamp`` of a raw message in nanoseconds, read without decoding the message.

        ROS 1: uint32 seq, uint32 sec, uint32 nsec lead the message. CDR (ROS 2): a 4-byte
        encapsulation header (byte 1: 1 = little-endian) then int32 sec, uint32 nanosec.
        """
        if self.is2:
            sec, nsec = struct.unpack("<iI" if raw[1] else ">iI", bytes(raw[4:12]))
        else:
            sec, nsec = struct.unpack("<II", bytes(raw[4:12]))
        return sec * 1_000_000_000 + nsec


def _stamp_report(st: np.ndarray, keep: np.ndarray) -> dict:
    """What deduplicating header stamps ``st`` (sorted, ns) with mask ``keep`` dropped: counts, and
    the repeated stamps with how often each occurs (the most frequent first)."""
    vals, counts = np.unique(st, return_counts=True)
    rep = sorted(((int(c), int(v)) for v, c in zip(vals, counts) if c > 1), key=lambda x: (-x[0], x[1]))
    return {
        "total": int(len(st)),
        "dropped": int(len(st) - keep.sum()),
        "zero": int((st == 0).sum()),
        "all_zero": bool(len(st) and not st.any()),
        "repeated": [(v, c) for c, v in rep],
    }


def _describe_stamps(r: dict) -> str:
    parts = []
    if r["all_zero"]:
        parts.append("every header.stamp is 0 (unstamped messages)")
    elif r["zero"]:
        parts.append(f"{r['zero']} with header.stamp 0 (unstamped)")
    rep = [(v, c) for v, c in r["repeated"] if v != 0]
    if rep:
        shown = ", ".join(f"{v / 1e9:.6f} s x{c}" for v, c in rep[:3]) + (
            f", ... ({len(rep)} stamps)" if len(rep) > 3 else ""
        )
        parts.append(f"{sum(c - 1 for _, c in rep)} repeating an earlier frame's header.stamp ({shown})")
    return "; ".join(parts)


def _why(e) -> str:
    s = " ".join(str(e).split()) or type(e).__name__
    return s[:300]


# ---- message decoding --------------------------------------------------------------------------


def image_encoding(msg, msgtype) -> str:
    """'16UC1', 'rgb8', ... for an Image; for a CompressedImage its format string."""
    return str(msg.encoding) if msgtype == IMAGE else str(msg.format)


def depth_encoding(msg, msgtype) -> str | None:
    """The depth encoding of an image message ('16UC1', '32FC1', ...), None when it is not depth."""
    if msgtype == IMAGE:
        return msg.encoding if msg.encoding in DEPTH_ENCODINGS else None
    if msgtype == COMPRESSED and ("compresseddepth" in msg.format.lower() or "rvl" in msg.format.lower()):
        enc = msg.format.split(";")[0].strip()
        return enc if enc in DEPTH_ENCODINGS else "16UC1"
    return None


def is_color(msg, msgtype) -> bool:
    if msgtype == IMAGE:
        return msg.encoding in COLOR_ENCODINGS
    if msgtype == COMPRESSED:
        f = msg.format.lower()
        return "compresseddepth" not in f and "rvl" not in f and any(k in f for k in ("jpeg", "jpg", "png"))
    return False


def _rows(msg, bpp, where):
    """Image data (H, step) -> (H, W*bpp) uint8 view, checked against height, width and step."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if h <= 0 or w <= 0:
        raise FrameError(f"{where}: the image is {w}x{h}")
    if step < w * bpp or data.size < h * step:
        raise FrameError(
            f"{where}: {w}x{h} {msg.encoding} image needs step >= {w * bpp} and {h} rows of "
            f"step bytes, got step {step} and {data.size} bytes"
        )
    return data[: h * step].reshape(h, step)[:, : w * bpp]


def decode_depth(msg, msgtype, where, depth_scale=None) -> np.ndarray:
    """A depth message -> (H, W) float32 metres, 0 = invalid.

    16-bit depth is divided by ``depth_scale`` (default 1000 units per metre); 32FC1 is metres
    (divided by ``depth_scale`` when given).
    """
    enc = depth_encoding(msg, msgtype)
    if enc is None:
        raise FrameError(
            f"{where}: not a depth image: encoding {image_encoding(msg, msgtype)!r} (expected "
            f"{', '.join(DEPTH_ENCODINGS)} or a compressedDepth CompressedImage)"
        )
    if msgtype == IMAGE:
        bpp = 2 if enc != "32FC1" else 4
        rows = np.ascontiguousarray(_rows(msg, bpp, where))
        dt = np.dtype(("<" if not msg.is_bigendian else ">") + ("u2" if bpp == 2 else "f4"))
        raw = rows.view(dt).astype(dt.newbyteorder("="))
    else:
        raw = _decode_compressed_depth(msg, enc, where)
    if enc == "32FC1":
        d = raw.astype(np.float32)
        d[~np.isfinite(d) | (d <= 0)] = 0.0
        return d if depth_scale is None else d / np.float32(depth_scale)
    return raw.astype(np.float32) / np.float32(1000.0 if depth_scale is None else depth_scale)


def _decode_compressed_depth(msg, enc, where) -> np.ndarray:
    """compressedDepth payload -> (H, W) uint16 (16UC1) or float32 metres with NaN invalid (32FC1)."""
    import cv2

    data = np.asarray(msg.data, dtype=np.uint8).tobytes()
    png = b"\x89PNG\r\n\x1a\n"
    if data[:8] == png:  # no config header (very old image_transport)
        body, qa, qb = data, 0.0, 0.0
    elif len(data) > 12:
        _, qa, qb = struct.unpack("<iff", data[:12])
        body = data[12:]
    else:
        raise FrameError(f"{where}: compressedDepth message of {len(data)} bytes is too short")
    if body[:8] == png:
        img = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None or img.ndim != 2 or img.dtype != np.uint16:
            raise FrameError(f"{where}: compressedDepth PNG is corrupt or not 16-bit single-channel")
    elif "rvl" in msg.format.lower():
        if len(body) < 8:
            raise FrameError(f"{where}: RVL payload of {len(body)} bytes is too short")
        w, h = struct.unpack("<II", body[:8])
        img = decode_rvl(body[8:], w * h, where).reshape(h, w)
    else:
        raise FrameError(f"{where}: compressedDepth payload is neither PNG nor RVL (format {msg.format!r})")
    if enc != "32FC1":
        return img
    inv = img.astype(np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.float32(qa) / (inv - np.float32(qb))
    d[img == 0] = np.nan
    return d


def decode_rvl(buf: bytes, num_pixels: int, where="RVL") -> np.ndarray:
    """RVL (Wilson 2017, as in compressed_depth_image_transport) -> (num_pixels,) uint16.

    The stream is little-endian int32 words read from their top nibble down; each nibble holds 3
    value bits and a continuation bit (8). Values come as runs: zeros count, nonzeros count, then
    one zigzag-coded delta per nonzero pixel (the previous nonzero value carries across runs).
    """
    if len(buf) % 4:
        buf = buf + b"\x00" * (4 - len(buf) % 4)
    words = np.frombuffer(buf, dtype="<u4").astype(np.uint64)
    shifts = np.arange(28, -1, -4, dtype=np.uint64)
    nib = ((words[:, None] >> shifts[None, :]) & np.uint64(0xF)).astype(np.int64).ravel()
    ends = np.flatnonzero((nib & 8) == 0)  # a value ends at a nibble without the continuation bit
    if len(ends):
        nib = nib[: ends[-1] + 1]
        starts = np.r_[0, ends[:-1] + 1]
        pos = np.arange(len(nib)) - np.repeat(starts, ends - starts + 1)  # nibble's place in its value
        vals = np.add.reduceat((nib & 7) << (3 * pos), starts)
    else:
        vals = np.zeros(0, np.int64)
    out_nz = np.zeros(num_pixels, dtype=bool)
    deltas = []
    k, p = 0, 0
    while p < num_pixels:
        if k + 2 > len(vals):
            raise FrameError(f"{where}: RVL stream ends after {p} of {num_pixels} pixels")
        zeros, nonzeros = int(vals[k]), int(vals[k + 1])
        k += 2
        p += zeros
        if p + nonzeros > num_pixels or k + nonzeros > len(vals):
            raise FrameError(f"{where}: RVL stream is corrupt (a run passes the image's {num_pixels} pixels)")
        out_nz[p : p + nonzeros] = True
        deltas.append(vals[k : k + nonzeros])
        k += nonzeros
        p += nonzeros
    z = np.concatenate(deltas) if deltas else np.zeros(0, np.int64)
    delta = (z >> 1) ^ -(z & 1)
    out = np.zeros(num_pixels, dtype=np.uint16)
    out[out_nz] = (np.cumsum(delta) & 0xFFFF).astype(np.uint16)
    return out


def decode_color(msg, msgtype, where) -> np.ndarray:
    """A colour message -> (H, W, 3) uint8 RGB."""
    import cv2

    if msgtype == COMPRESSED:
        if not is_color(msg, msgtype):
            raise FrameError(f"{where}: not a colour image: format {msg.format!r} (expected JPEG or PNG)")
        bgr = cv2.imdecode(np.asarray(msg.data, dtype=np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise FrameError(f"{where}: corrupt {msg.format!r} CompressedImage")
        return np.ascontiguousarray(bgr[:, :, ::-1])
    enc = msg.encoding
    if enc not in COLOR_ENCODINGS:
        raise FrameError(f"{where}: unsupported colour encoding {enc!r} (expected {', '.join(COLOR_ENCODINGS)})")
    ch = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}[enc]
    img = _rows(msg, ch, where).reshape(int(msg.height), int(msg.width), ch)
    if enc == "mono8":
        return np.ascontiguousarray(np.repeat(img, 3, axis=2))
    img = img[:, :, :3]
    return np.ascontiguousarray(img[:, :, ::-1] if enc.startswith("bgr") else img)


def image_size(msg, msgtype, where):
    """(H, W) of an image message (a CompressedImage is decoded to learn it)."""
    if msgtype == IMAGE:
        return int(msg.height), int(msg.width)
    if depth_encoding(msg, msgtype) is not None:
        return decode_depth(msg, msgtype, where).shape
    return decode_color(msg, msgtype, where).shape[:2]


def camera_info(msg, where):
    """A CameraInfo -> (Intrinsics, {"model": str, "coefficients": [...]})."""
    k = getattr(msg, "k", None)
    if k is None:
        k = getattr(msg, "K")
    d = getattr(msg, "d", None)
    if d is None:
        d = getattr(msg, "D", [])
    if int(msg.width) <= 0 or int(msg.height) <= 0:
        raise IntrinsicsError(f"{where}: CameraInfo has image size {msg.width}x{msg.height}")
    K = validate_K(np.asarray(k, dtype=np.float64).reshape(3, 3), where, (int(msg.width), int(msg.height)))
    return (
        Intrinsics(K, int(msg.width), int(msg.height)),
        {"model": str(msg.distortion_model), "coefficients": [float(v) for v in np.asarray(d).ravel()]},
    )


# ---- topic choice --------------------------------------------------------------------------------


@dataclass
class TopicRow:
    """One topic as ``taichi-flow info`` lists it."""

    topic: str
    msgtype: str
    count: int
    encoding: str | None = None  # an image's encoding / format, from its first message
    size: tuple | None = None  # (H, W) of an image or CameraInfo
    role: str | None = None  # "depth", "color", "info" or None


@dataclass
class Choice:
    depth: str
    color: str | None
    info: str | None
    notes: list = field(default_factory=list)


def _namespace(topic):
    parts = [p for p in topic.split("/") if p]
    if parts and parts[-1] in TRANSPORTS:
        parts = parts[:-1]
    return parts[:-1]


def _common(a, b) -> int:
    n = 0
    for x, y in zip(a, b):
        if x != y:
            break
        n += 1
    return n


def _registered(topic) -> bool:
    return any(k in topic for k in REGISTERED)


def survey(bag: _Bag) -> dict:
    """topic -> TopicRow; image and CameraInfo topics get their first message's encoding and size."""
    rows = {}
    for t, (mt, n, _) in sorted(bag.topics.items()):
        row = TopicRow(t, mt, n)
        if mt in (IMAGE, COMPRESSED, CAMERA_INFO) and n > 0:
            first = bag.first(t)
            if first is not None:
                msg = bag.deserialize(first[1], t)
                where = f"{bag.path}: topic {t}"
                if mt == CAMERA_INFO:
                    row.size = (int(msg.height), int(msg.width))
                else:
                    row.encoding = image_encoding(msg, mt)
                    row.role = "depth?" if depth_encoding(msg, mt) else ("color?" if is_color(msg, mt) else None)
                    try:
                        row.size = image_size(msg, mt, where)
                    except FrameError:
                        row.size = None
        rows[t] = row
    return rows


def choose(bag: _Bag, rows: dict, depth_topic=None, color_topic=None, info_topic=None) -> Choice:
    """The depth, colour and CameraInfo topics to read (overrides first, else automatic).

    Depth: a depth encoding on a topic whose name contains "depth"; registered-to-colour topics
    (aligned_depth_to_color, depth_registered) first, then raw Image before compressed, then the
    most messages. Info: the CameraInfo of the depth's image size sharing the longest namespace
    with it. Colour (automatic) only when the depth is registered, or the colour's CameraInfo has
    the depth's size and K: colour from another viewpoint would paint the wrong points.
    """
    path = bag.path
    notes = []

    def need(topic, what, types):
        if topic not in rows:
            raise LayoutError(f"{path}: {what} topic {topic} is not in the bag (topics: {', '.join(rows) or 'none'})")
        if rows[topic].msgtype not in types:
            raise LayoutError(f"{path}: {what} topic {topic} is a {rows[topic].msgtype}, not a {' or '.join(types)}")
        if rows[topic].count == 0:
            raise LayoutError(f"{path}: {what} topic {topic} has no messages")

    images = [r for r in rows.values() if r.msgtype in (IMAGE, COMPRESSED) and r.count > 0]
    if depth_topic is not None:
        need(depth_topic, "depth", (IMAGE, COMPRESSED))
        if rows[depth_topic].role != "depth?":
            raise FrameError(
                f"{path}: topic {depth_topic}: unsupported depth encoding "
                f"{rows[depth_topic].encoding!r} (expected {', '.join(DEPTH_ENCODINGS)} or "
                f"compressedDepth)"
            )
    else:
        cands = [r for r in images if r.role == "depth?" and "depth" in r.topic.lower()]
        if not cands:
            desc = ", ".join(f"{r.topic} ({r.encoding})" for r in images) or "none"
            raise LayoutError(
                f"{path}: no depth topic (an Image 16UC1/mono16/32FC1 or a compressedDepth "
                f"CompressedImage named '...depth...'); image topics: {desc}; pass --depth-topic"
            )
        cands.sort(
            key=lambda r: (
                0 if "aligned_depth_to_color" in r.topic else 1 if _registered(r.topic) else 2,
                r.msgtype != IMAGE,
                -r.count,
                r.topic,
            )
        )
        depth_topic = cands[0].topic
    dsize = rows[depth_topic].size
    if dsize is None:
        raise FrameError(f"{path}: topic {depth_topic}: its first depth image cannot be decoded")

    infos = [r for r in rows.values() if r.msgtype == CAMERA_INFO and r.count > 0]

    def info_for(topic, size):
        fits = [r for r in infos if r.size == tuple(size)]
        if not fits:
            return None
        ns = _namespace(topic)
        pref_color = _registered(topic)
        fits.sort(
            key=lambda r: (
                -_common(_namespace(r.topic), ns),
                not (pref_color and ("color" in r.topic or "rgb" in r.topic)),
                r.topic,
            )
        )
        return fits[0].topic

    if info_topic is not None:
        need(info_topic, "CameraInfo", (CAMERA_INFO,))
        if rows[info_topic].size != tuple(dsize):
            raise IntrinsicsError(
                f"{path}: topic {info_topic}: mismatched sizes: CameraInfo is for "
                f"{_wh(rows[info_topic].size)} images, depth topic {depth_topic} is {_wh(dsize)}"
            )
    else:
        info_topic = info_for(depth_topic, dsize)
        if info_topic is None and infos:
            raise IntrinsicsError(
                f"{path}: topic {depth_topic}: mismatched sizes: depth is {_wh(dsize)} but the "
                f"CameraInfo topics are " + ", ".join(f"{r.topic} ({_wh(r.size)})" for r in infos)
            )

    if color_topic is not None:
        need(color_topic, "colour", (IMAGE, COMPRESSED))
        if rows[color_topic].role != "color?":
            raise FrameError(
                f"{path}: topic {color_topic}: unsupported colour encoding "
                f"{rows[color_topic].encoding!r} (expected {', '.join(COLOR_ENCODINGS)}, JPEG or PNG)"
            )
        if rows[color_topic].size != tuple(dsize):
            raise FrameError(
                f"{path}: topic {color_topic}: mismatched sizes: colour is "
                f"{_wh(rows[color_topic].size)}, depth topic {depth_topic} is {_wh(dsize)}"
            )
    else:
        cands = [r for r in images if r.role == "color?" and r.size == tuple(dsize)]
        cands.sort(
            key=lambda r: (not any(k in r.topic for k in ("color", "rgb")), r.msgtype != IMAGE, -r.count, r.topic)
        )
        for r in cands:
            if _registered(depth_topic):
                color_topic = r.topic
                break
            ci, di = info_for(r.topic, dsize), info_topic
            if ci is not None and di is not None and ci != di and _same_K(bag, ci, di):
                color_topic = r.topic
                break
        if color_topic is None:
            others = [r.topic for r in images if r.role == "color?"]
            notes.append(
                "no colour registered to the depth (its own CameraInfo with the depth's size and K, or "
                "an aligned_depth_to_color / depth_registered depth topic)"
                + (f"; colour topics: {', '.join(others)}; pass --color-topic to use one anyway" if others else "")
                + ": points are grey"
            )
    return Choice(depth_topic, color_topic, info_topic, notes)


def _same_K(bag, a, b) -> bool:
    ka = camera_info(bag.deserialize(bag.first(a)[1], a), f"{bag.path}: topic {a}")[0]
    kb = camera_info(bag.deserialize(bag.first(b)[1], b), f"{bag.path}: topic {b}")[0]
    return ka == kb


def _wh(size):
    return "?" if size is None else f"{size[1]}x{size[0]}"


# ---- the recording ----------------------------------------------------------------------------


def _check_options(path, start, end, every):
    for name, v in (("start", start), ("end", end)):
        if v is not None and not (isinstance(v, (int, float)) and np.isfinite(v) and v >= 0):
            raise CaptureError(f"{path}: {name} must be seconds >= 0 from the first depth frame, got {v!r}")
    if start is not None and end is not None and not end > start:
        raise CaptureError(f"{path}: end ({end} s) must be after start ({start} s)")
    if every is not None and (isinstance(every, bool) or not isinstance(every, (int, np.integer)) or every < 1):
        raise CaptureError(f"{path}: every must be a positive whole number of frames, got {every!r}")


class RosbagRecording(Recording):
    """A ROS 1 / ROS 2 bag or MCAP file as an RGB-D recording (see the module docstring).

    Extra attributes: ``depth_topic``, ``color_topic`` (or None: grey points), ``info_topic``,
    ``distortion`` ({"model", "coefficients"} from CameraInfo, or None), ``stamps_ns`` ((T,) int64
    depth header stamps), ``open_options`` (the options to reopen the same frames with), ``notes``.
    """

    kind = "rosbag"

    def __init__(
        self,
        path,
        *,
        depth_scale=None,
        intrinsics=None,
        fps=None,
        depth_topic=None,
        color_topic=None,
        info_topic=None,
        start=None,
        end=None,
        every=None,
    ):
        path = os.fspath(path)
        _check_options(path, start, end, every)
        if depth_scale is not None:
            try:
                depth_scale = float(depth_scale)
            except (TypeError, ValueError):
                raise CaptureError(f"{path}: depth_scale must be a number, got {depth_scale!r}") from None
            if not (np.isfinite(depth_scale) and depth_scale > 0):
                raise CaptureError(f"{path}: depth_scale must be positive, got {depth_scale!r}")
        self._bag = _Bag(path)
        try:
            self._setup(path, depth_scale, intrinsics, fps, depth_topic, color_topic, info_topic, start, end, every)
        except BaseException:
            self._bag.close()
            raise

    def _setup(self, path, depth_scale, intrinsics, fps, depth_topic, color_topic, info_topic, start, end, every):
        bag = self._bag
        rows = survey(bag)
        ch = choose(bag, rows, depth_topic, color_topic, info_topic)
        self.depth_topic, self.color_topic, self.info_topic, self.notes = ch.depth, ch.color, ch.info, ch.notes
        self.rows = rows
        H, W = rows[ch.depth].size
        self.distortion = None
        if intrinsics is not None:
            K = resolve_intrinsics(intrinsics, H, W, "intrinsics override")
            K.check_size(H, W, f"{path}: topic {ch.depth}", "intrinsics override")
        elif ch.info is None:
            raise IntrinsicsError(
                f"{path}: topic {ch.depth}: no sensor_msgs/CameraInfo topic in the bag; pass "
                f"--info-topic or intrinsics= (a JSON path or a 3x3 K)"
            )
        else:
            msg = bag.deserialize(bag.first(ch.info)[1], ch.info)
            K, self.distortion = camera_info(msg, f"{path}: topic {ch.info}")
        first = bag.first(ch.depth)
        r0, s0 = first[0], bag.stamp(first[1])
        lo = None if start is None else int(r0 + (start - SCAN_MARGIN) * 1e9)
        hi = None if end is None else int(r0 + (end + SCAN_MARGIN) * 1e9)
        self._stamp_reports = {}
        d = self._index(ch.depth, lo, hi)
        self._check_stamps(ch.depth, "depth")
        if s0 == 0 and len(d[2]):  # an unstamped first message: times count from the first stamped one
            s0 = int(d[2][0])
        keep = np.ones(len(d[0]), bool)
        t_rel = (d[2] - s0) / 1e9
        if start is not None:
            keep &= t_rel >= start
        if end is not None:
            keep &= t_rel <= end
        d = tuple(x[keep] for x in d)
        if len(d[0]) == 0:
            raise LayoutError(
                f"{path}: topic {ch.depth}: no depth frames between start {start} s and end {end} s "
                f"(the first depth stamp is {s0 / 1e9:.3f} s)"
            )
        if ch.color is not None:
            from capture.timing import associate

            c = self._index(ch.color, lo, hi)
            pairs = associate(d[2] / 1e9, c[2] / 1e9, PAIR_MAX_DT)
            if len(d[0]) >= 2:
                self._check_stamps(ch.color, "colour", n_left=len(pairs))
            if len(pairs) == 0:
                raise LayoutError(
                    f"{path}: topic {ch.color}: no colour frame has a header stamp within "
                    f"{PAIR_MAX_DT * 1000:.0f} ms of a depth frame on {ch.depth}"
                )
            dropped = len(d[0]) - len(pairs)
            if dropped:
                self.notes.append(
                    f"{dropped} depth frame(s) without a colour frame within {PAIR_MAX_DT * 1000:.0f} ms dropped"
                )
            d = tuple(x[pairs[:, 0]] for x in d)
            self._c = tuple(x[pairs[:, 1]] for x in c)
        else:
            self._c = None
        if every is not None:
            d = tuple(x[::every] for x in d)
            self._c = None if self._c is None else tuple(x[::every] for x in self._c)
        self._d = d
        self.stamps_ns = d[2]
        n = len(d[0])
        if fps is not None:
            fps_ = check_fps(fps, "fps override")
            times = np.arange(n) / fps_
        else:
            times = (d[2] - d[2][0]) / 1e9
            fps_ = (
                float(1.0 / np.median(np.diff(times))) if n > 1 and np.median(np.diff(times)) > 0 else DEFAULT_RGBD_FPS
            )
        is_float = rows[ch.depth].encoding is not None and "32FC1" in rows[ch.depth].encoding
        self._depth_scale_arg = depth_scale
        self.open_options = {
            k: v
            for k, v in (
                ("depth_topic", depth_topic),
                ("color_topic", color_topic),
                ("info_topic", info_topic),
                ("start", start),
                ("end", end),
                ("every", every),
            )
            if v is not None
        }
        super().__init__(
            path,
            num_frames=n,
            times=times,
            fps=fps_,
            intrinsics=K,
            depth_scale=depth_scale if depth_scale is not None else (1.0 if is_float else 1000.0),
            start_time=float(d[2][0]) / 1e9,
        )
        self._read(0)  # validates the first frame's depth and colour (encoding, size)

    def _index(self, topic, lo, hi):
        """(receive ns (n,), connection index (n,), header stamp ns (n,)) int64, sorted by stamp."""
        bag = self._bag
        conns = bag.topics[topic][2]
        cid = {id(c): k for k, c in enumerate(conns)}
        rt, ci, st = [], [], []
        for c, t, raw in bag.messages(topic, lo, hi):
            rt.append(t)
            ci.append(cid[id(c)])
            st.append(bag.stamp(raw))
        rt, ci, st = (np.asarray(x, dtype=np.int64) for x in (rt, ci, st))
        order = np.argsort(st, kind="stable")
        rt, ci, st = rt[order], ci[order], st[order]
        keep = np.r_[True, st[1:] != st[:-1]][: len(st)]  # one frame per stamp (the first received)
        zero = st == 0
        if zero.any() and not zero.all():
            keep &= ~zero  # unstamped messages among stamped ones have no place in time
        self._stamp_reports[topic] = _stamp_report(st, keep)
        return rt[keep], ci[keep], st[keep]

    def _check_stamps(self, topic, what, n_left=None):
        """A note naming the frames of ``topic`` that repeated or zero header stamps dropped; a
        one-line error when they leave fewer than 2 frames."""
        r = self._stamp_reports.get(topic)
        if r is None or r["dropped"] == 0:
            return
        left = r["total"] - r["dropped"] if n_left is None else n_left
        msg = (
            f"topic {topic}: {r['dropped']} of {r['total']} {what} message(s) dropped: {_describe_stamps(r)}; "
            f"frames are paired and timed by header.stamp, one frame per stamp"
        )
        if left < 2:
            raise LayoutError(
                f"{self._bag.path}: {msg}, which leaves {left} frame(s); scene flow needs at least 2 "
                "(the publisher must stamp each message with its capture time)"
            )
        self.notes.append(msg)

    def _raw(self, topic, index, i):
        rt, ci, st = index
        conn = self._bag.topics[topic][2][int(ci[i])]
        try:
            gen = self._bag.reader.messages(connections=[conn], start=int(rt[i]), stop=int(rt[i]) + 1)
            for _, _, raw in gen:
                if self._bag.stamp(raw) == st[i]:
                    gen.close()
                    return raw
        except Exception as e:  # noqa: BLE001
            raise FrameError(f"{self.path}: topic {topic}: frame {i} cannot be read: {_why(e)}") from None
        raise FrameError(f"{self.path}: topic {topic}: frame {i} (stamp {st[i] / 1e9:.6f} s) is no longer in the bag")

    def frame_source(self, i):
        return f"{self.path}#{self.depth_topic}@{self._d[2][i] / 1e9:.6f}"

    def _read(self, i):
        bag = self._bag
        if bag.reader is None:
            raise FrameError(f"{self.path}: the recording was closed")
        src = self.frame_source(i)
        dt = bag.topics[self.depth_topic][0]
        msg = bag.deserialize(self._raw(self.depth_topic, self._d, i), self.depth_topic)
        depth = decode_depth(msg, dt, f"{self.path}: topic {self.depth_topic}", self._depth_scale_arg)
        if depth.shape != self.intrinsics.image_size:
            raise FrameError(
                f"{self.path}: topic {self.depth_topic}: mismatched sizes: a depth image is "
                f"{_wh(depth.shape)}, the camera ({self.info_topic or 'intrinsics'}) "
                f"{_wh(self.intrinsics.image_size)}"
            )
        color = None
        if self._c is not None:
            ct = bag.topics[self.color_topic][0]
            cmsg = bag.deserialize(self._raw(self.color_topic, self._c, i), self.color_topic)
            color = decode_color(cmsg, ct, f"{self.path}: topic {self.color_topic}")
            if color.shape[:2] != depth.shape:
                raise FrameError(
                    f"{self.path}: topic {self.color_topic}: mismatched sizes: colour is "
                    f"{_wh(color.shape)}, depth on {self.depth_topic} is {_wh(depth.shape)}"
                )
        return Frame(index=i, time=float(self.times[i]), depth=depth, color=color, source=src)

    def close(self):
        b = getattr(self, "_bag", None)
        if b is not None:
            b.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass


# ---- taichi-flow info ---------------------------------------------------------------------------


def describe(path, **options) -> str:
    """A multi-line description of a bag: its topics (type, count, rate, encoding, size) and what
    ``capture.open`` would read from it with these options."""
    path = os.fspath(path)
    with _Bag(path) as bag:
        rows = survey(bag)
        dur = (bag.end_ns - bag.start_ns) / 1e9
        what = (
            "ROS 2 bag folder"
            if os.path.isdir(path)
            else "MCAP file"
            if path.lower().endswith(".mcap")
            else "ROS 2 sqlite3 file"
            if bag.is2
            else "ROS 1 bag"
        )
        lines = [
            f"{path}: {what}, {len(rows)} topics, {dur:.2f} s (receive times)",
            f"  {'topic':<48} {'type':<32} {'count':>7} {'rate Hz':>8}  encoding / size",
        ]
        for r in rows.values():
            rate = (r.count - 1) / dur if dur > 0 and r.count > 1 else 0.0
            extra = " ".join(x for x in (r.encoding or "", _wh(r.size) if r.size else "") if x)
            lines.append(f"  {r.topic:<48} {r.msgtype:<32} {r.count:>7} {rate:>8.2f}  {extra}")
    with RosbagRecording(path, **options) as rec:
        lines.append(
            f"would read: depth {rec.depth_topic}, colour {rec.color_topic or 'none (grey points)'}, "
            f"camera {rec.info_topic or 'from intrinsics='} {rec.intrinsics!r}"
        )
        lines.append(
            f"  {len(rec)} frames paired by header stamp (colour within {PAIR_MAX_DT * 1000:.0f} ms), "
            f"{rec.times[-1]:.3f} s, {rec.fps:.2f} fps, depth scale {rec.depth_scale:g} per metre"
        )
        if rec.distortion is not None:
            lines.append(
                f"  distortion {rec.distortion['model'] or '(none)'} "
                f"{[round(v, 6) for v in rec.distortion['coefficients']]} (recorded; frames are not "
                f"undistorted)"
            )
        for n in rec.notes:
            lines.append(f"  note: {n}")
    return "\n".join(lines)
