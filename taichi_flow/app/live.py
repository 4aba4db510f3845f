"""``taichi-flow live``: flow and tracks while the frames still arrive (``taichi_flow.Stream``).

Sources: ``--play REC`` (any layout ``capture.open`` reads, played at ``--fps`` or its own frame
rate: a frame whose time has passed before it could be read is skipped and counted as dropped), a
FOLDER that another program writes frames into (watched: ``depth/*.png`` with an intrinsics file
beside it, the Open3D layout, or point-cloud files ``*.npy``/``*.ply``; a file is taken once it
reads completely), ``realsense`` (a connected camera through ``pyrealsense2``, an optional
extra), or a RealSense SDK recording (``REC.bag``, or ``REC.db3`` as SDK 2.56 and later write)
played through ``pyrealsense2`` as if it were the camera, at its own frame times. A producer thread offers each frame to the stream; the main thread refines and writes.

The run folder, written as it goes (atomic writes: a reader never sees half a file):

- ``flow.npz``: every finished frame's arrays as ``taichi-flow fit`` writes them (docs/formats.md),
  keyed by the source's frame index: ``points_%06d``, ``pixels_%06d`` (depth frames),
  ``flow_back_%06d`` (towards the previous refined frame), ``flow_%06d`` (towards the next one; the
  newest frame has none yet). Rebuilt from the per-frame files in ``.taichi-flow-live/`` every
  ``--save-every`` seconds at least (longer when rebuilding takes long), and at the end;
- ``live.json``: the refined frames in order (``frames``; a frame's forward flow is towards the
  next entry), per frame ``latency_s`` (arrival to flow) and ``steps``, ``dropped``, the options;
- ``tracks.npz`` (at the end): the tracks from the first frame, one row per refined frame, with
  their ``confidence`` and, from depth frames, ``visible`` and ``occluded`` as ``taichi-flow track``
  writes them (analysis/stream_tracks.py).

Ctrl-C (SIGINT) stops the sources and writes what the stream has before exiting 0.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
import time

import numpy as np

from taichi_flow.errors import UserError

SPOOL = ".taichi-flow-live"
REALSENSE_FILES = (".bag", ".db3")  # RealSense SDK recordings: played through pyrealsense2


class LiveError(UserError, ValueError):
    """Bad input to ``taichi-flow live`` (one line, exit 2)."""


# ---- sources ------------------------------------------------------------------------------
class _Source:
    def __init__(self):
        self.done = threading.Event()
        self.stop_event = threading.Event()
        self.dropped = 0
        self.error = None
        self.intrinsics = None
        self._thread = None

    def start(self, offer):
        def run():
            try:
                self._run(offer)
            except Exception as e:  # noqa: BLE001 - reported by the main thread
                self.error = e
            finally:
                self.done.set()

        self._thread = threading.Thread(target=run, name="taichi-flow-live-source", daemon=True)
        self._thread.start()

    def stop(self):
        self.stop_event.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def _run(self, offer):  # pragma: no cover - every source overrides it
        raise NotImplementedError


class PlaySource(_Source):
    """A recording played at ``fps`` (default: its own): frame i is due at start + i / fps."""

    def __init__(self, path, fps=None, frames=None):
        super().__init__()
        import capture

        self.rec = capture.open(path)
        self.fps = float(fps or self.rec.fps)
        if not self.fps > 0:
            raise LiveError(f"{path}: --fps must be > 0, got {fps!r}")
        self.intrinsics = None if self.rec.intrinsics is None else self.rec.intrinsics.K
        self.count = len(self.rec) if frames is None else min(len(self.rec), int(frames))

    def _run(self, offer):
        t0 = time.perf_counter()
        i = 0
        while i < self.count and not self.stop_event.is_set():
            due = t0 + i / self.fps
            wait = due - time.perf_counter()
            if wait > 0:
                self.stop_event.wait(wait)
            fr = self.rec[i]
            late = int((time.perf_counter() - due) * self.fps)  # frames whose time passed while reading
            offer(fr, due)
            if late > 0:
                skip = min(late, self.count - i - 1)
                self.dropped += skip
                i += skip
            i += 1


class WatchSource(_Source):
    """A folder another program writes frames into: new files taken in name order."""

    POLL = 0.02

    def __init__(self, folder, fps=None, idle=None, frames=None, depth_scale=None, intrinsics=None):
        super().__init__()
        if not os.path.isdir(folder):
            raise LiveError(f"{folder}: no such folder to watch")
        self.folder, self.idle, self.limit = folder, idle, frames
        self.fps_opt, self.depth_scale_opt, self.K_opt = fps, depth_scale, intrinsics

    def _files(self):
        from capture.readers.common import list_files

        d = os.path.join(self.folder, "depth")
        if os.path.isdir(d):
            kind, files = "depth", list_files(d, (".png",))
        else:
            kind, files = "points", list_files(self.folder, (".npy", ".ply", ".pcd", ".npz"))
        return kind, [f for f in files if not os.path.basename(f).startswith(".")]  # a writer's temp files

    def _setup_depth(self):
        from capture.intrinsics import load_intrinsics
        from capture.readers.common import find_intrinsics_json

        if self.K_opt is not None:
            return np.asarray(self.K_opt, np.float64).reshape(3, 3)
        p = find_intrinsics_json(self.folder)
        if p is None:
            return None
        return load_intrinsics(p).K

    def _run(self, offer):
        from capture.recording import Frame, read_meta
        from capture.errors import CaptureError

        seen, last_new = 0, time.perf_counter()
        fails = {}
        while not self.stop_event.is_set():
            kind, files = self._files()
            took = False
            while seen < len(files) and not self.stop_event.is_set():
                if self.limit is not None and seen >= self.limit:
                    self.done.set()
                    return
                path = files[seen]
                try:
                    meta = read_meta(self.folder)
                    fps = float(self.fps_opt or meta.get("fps") or 30.0)
                    if kind == "depth":
                        from capture.readers.common import read_depth_png

                        if self.intrinsics is None:
                            self.intrinsics = self._setup_depth()
                            if self.intrinsics is None:
                                break  # no intrinsics file yet: wait for it
                        scale = float(self.depth_scale_opt or meta.get("depth_scale") or 1000.0)
                        fr = Frame(index=seen, time=seen / fps, depth=read_depth_png(path, scale), source=path)
                    else:
                        from capture.readers.point_folder import read_point_file

                        pts, cols = read_point_file(path)
                        fr = Frame(index=seen, time=seen / fps, points=pts, colors=cols, source=path)
                except (CaptureError, OSError, ValueError):
                    fails[path] = fails.get(path, 0) + 1  # still being written: again at the next poll
                    if fails[path] > 200:
                        raise LiveError(f"{path}: not a readable frame after {fails[path]} tries") from None
                    break
                offer(fr, time.perf_counter())
                seen += 1
                took = True
            if took:
                last_new = time.perf_counter()
            elif self.idle is not None and time.perf_counter() - last_new > self.idle:
                return
            if self.limit is not None and seen >= self.limit:
                return
            self.stop_event.wait(self.POLL)


class RealSenseSource(_Source):
    """A RealSense camera through pyrealsense2 (depth only, at ``fps``), or with ``file`` a
    recording the RealSense SDK wrote (``.bag``; ``.db3`` from SDK 2.56 on) played through the SDK
    as if it were the camera: its frames in order, each due at start + (its timestamp − the
    first's), or at start + k / ``fps`` when ``fps`` is given; a frame whose time has passed while
    the stream was busy is skipped and counted as dropped, as a camera's would be."""

    def __init__(self, fps=None, frames=None, width=640, height=480, file=None):
        super().__init__()
        what = file if file is not None else "realsense"
        try:
            import pyrealsense2 as rs
        except ImportError:
            raise LiveError(
                f"{what}: no RealSense SDK: pyrealsense2 is not installed (pip install pyrealsense2), "
                "use --play REC or a watched folder"
            ) from None
        if fps is not None and not float(fps) > 0:
            raise LiveError(f"{what}: --fps must be > 0, got {fps!r}")
        self.rs, self.limit, self.fps, self.file = rs, frames, fps, file
        if file is not None:
            self._open_file(rs, file)
            return
        ctx = rs.context()
        if len(ctx.query_devices()) == 0:
            raise LiveError("no RealSense camera found (is it plugged in, on USB 3, and not in use?)")
        self.pipe = rs.pipeline()
        cfg = rs.config()
        cfg.enable_stream(rs.stream.depth, int(width), int(height), rs.format.z16, int(fps or 30))
        prof = self.pipe.start(cfg)
        self.units = prof.get_device().first_depth_sensor().get_depth_scale()  # metres per unit
        i = prof.get_stream(rs.stream.depth).as_video_stream_profile().get_intrinsics()
        self.intrinsics = _rs_K(i)

    def _open_file(self, rs, file):
        if not os.path.isfile(file):
            raise LiveError(f"{file}: no such file")
        try:
            dev = rs.context().load_device(os.fspath(file))
        except RuntimeError as e:
            raise LiveError(f"{file}: not a recording the RealSense SDK can play ({_first_line(e)})") from None
        self.playback = dev.as_playback()
        self.playback.set_real_time(False)  # every frame, in order; the pacing is ours
        sensor = prof = None
        for s in dev.query_sensors():
            for p in s.get_stream_profiles():
                if p.stream_type() == rs.stream.depth and p.format() == rs.format.z16:
                    sensor, prof = s, p
                    break
            if prof is not None:
                break
        if prof is None:
            raise LiveError(f"{file}: the recording has no 16-bit depth stream")
        self.sensor, self.profile = sensor, prof
        self.units = (
            float(sensor.get_option(rs.option.depth_units)) if sensor.supports(rs.option.depth_units) else 0.001
        )
        if not self.units > 0:
            raise LiveError(f"{file}: the recording's depth units are {self.units!r}, not > 0")
        self.intrinsics = _rs_K(prof.as_video_stream_profile().get_intrinsics())

    def _run(self, offer):
        if self.file is not None:
            return self._run_file(offer)
        from capture.recording import Frame

        k, t0 = 0, None
        try:
            while not self.stop_event.is_set() and (self.limit is None or k < self.limit):
                fs = self.pipe.wait_for_frames(5000)
                d = fs.get_depth_frame()
                if not d:
                    continue
                ts = d.get_timestamp() / 1000.0
                t0 = ts if t0 is None else t0
                depth = np.asanyarray(d.get_data()).astype(np.float32) * np.float32(self.units)
                offer(Frame(index=k, time=ts - t0, depth=depth, source="realsense"), time.perf_counter())
                k += 1
        finally:
            self.pipe.stop()

    def _run_file(self, offer):
        import queue

        from capture.recording import Frame

        rs = self.rs
        # The SDK plays the file on its own thread into this callback; a small bounded queue holds
        # it back (non-real-time playback waits for the callback), so every frame is read in order
        # and memory stays bounded. (The SDK's frame_queue with a bound below the file's length
        # drops frames or, keeping them, stalls.)
        frames = queue.Queue(maxsize=4)
        finished = threading.Event()  # this loop has ended: a callback waiting on the full queue returns

        def on_frame(f):
            item = (f.get_timestamp() / 1000.0, np.array(f.get_data(), copy=True))
            while not (self.stop_event.is_set() or finished.is_set()):
                try:
                    frames.put(item, timeout=0.1)
                    return
                except queue.Full:
                    pass

        self.sensor.open(self.profile)
        self.sensor.start(on_frame)
        k, ts0, start = 0, None, None
        try:
            while not self.stop_event.is_set() and (self.limit is None or k < self.limit):
                try:
                    ts, raw = frames.get(timeout=0.2)
                except queue.Empty:
                    if self.playback.current_status() == rs.playback_status.stopped and frames.empty():
                        return  # the end of the recording
                    continue
                if ts0 is None:
                    ts0, start = ts, time.perf_counter()
                t = k / float(self.fps) if self.fps else ts - ts0
                due = start + t
                now = time.perf_counter()
                if now - due > 1.0 / float(self.fps or 30.0):  # its time passed while the stream was busy
                    self.dropped += 1
                    k += 1
                    continue
                if due > now:
                    self.stop_event.wait(due - now)
                depth = raw.astype(np.float32) * np.float32(self.units)
                offer(Frame(index=k, time=t, depth=depth, source=f"{self.file}#{k}"), due)
                k += 1
        finally:
            finished.set()
            try:
                self.sensor.stop()
                self.sensor.close()
            except RuntimeError:
                pass


def _rs_K(i):
    """A pyrealsense2 ``intrinsics`` as a 3×3 pinhole matrix (pixels)."""
    return np.array([[i.fx, 0, i.ppx], [0, i.fy, i.ppy], [0, 0, 1]], np.float64)


def _first_line(e):
    return str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__


# ---- the run folder ------------------------------------------------------------------------
class LiveWriter:
    """Per-frame files in RUN/.taichi-flow-live/, assembled into RUN/flow.npz (see the module
    docstring); memory holds one frame's arrays."""

    def __init__(self, out, overwrite=False, save_every=2.0, options=None):
        self.out = out
        if os.path.isdir(out) and os.listdir(out) and not overwrite:
            raise LiveError(f"{out}: not empty (pass --overwrite to replace its live results)")
        self.spool = os.path.join(out, SPOOL)
        os.makedirs(self.spool, exist_ok=True)
        for name in os.listdir(self.spool):
            os.remove(os.path.join(self.spool, name))
        self.save_every, self.options = float(save_every), dict(options or {})
        self.frames, self.latency, self.steps = [], [], []
        self._pending = None  # the newest frame: its forward flow comes with the next result
        self._last_save, self._save_cost = time.perf_counter(), 0.0
        self.t0 = time.perf_counter()

    def _spool_path(self, index):
        return os.path.join(self.spool, f"frame_{index:06d}.npz")

    def _write_frame(self, d):
        from capture.files import atomic_savez

        atomic_savez(self._spool_path(d["index"]), {k: v for k, v in d.items() if k != "index"})

    def add(self, r):
        if self._pending is None:  # the stream's first frame: its arrays come with the first result
            first = {"index": r.prev_index, "points": r.prev_points}
            if r.prev_pixels is not None:
                first["pixels"] = r.prev_pixels
            self.frames.append(r.prev_index)
            self.latency.append(None)
            self.steps.append(None)
            self._pending = first
        self._pending["flow"] = r.prev_flow
        self._write_frame(self._pending)
        cur = {"index": r.index, "points": r.points, "flow_back": r.flow_back}
        if r.pixels is not None:
            cur["pixels"] = r.pixels
        self._pending = cur
        self.frames.append(r.index)
        self.latency.append(float(r.latency))
        self.steps.append(int(r.steps))

    def _items(self, frames):
        for j in frames:
            with np.load(self._spool_path(j)) as z:
                yield f"points_{j:06d}", z["points"]
                if "pixels" in z:
                    yield f"pixels_{j:06d}", z["pixels"]
                if "flow" in z:
                    yield f"flow_{j:06d}", z["flow"]
                if "flow_back" in z:
                    yield f"flow_back_{j:06d}", z["flow_back"]

    def save(self, stream=None, final=False, extra=None):
        """flow.npz and live.json now (final: the newest frame too, without forward flow)."""
        from capture.files import atomic_write_text
        from taichi_flow.analysis.query import write_flow_stream

        t = time.perf_counter()
        if final and self._pending is not None:
            self._write_frame(self._pending)
            self._pending = None
        done = [j for j in self.frames if os.path.exists(self._spool_path(j))]
        if done:
            write_flow_stream(os.path.join(self.out, "flow.npz"), self._items(done))
        doc = {
            "frames": done,
            "latency_s": self.latency[: len(done)],
            "steps": self.steps[: len(done)],
            "seconds": time.perf_counter() - self.t0,
            "complete": bool(final),
            **self.options,
            **(extra or {}),
        }
        if stream is not None:
            doc.update(
                dropped=int(stream.dropped) + int(doc.get("source_dropped", 0)),
                stream_dropped=int(stream.dropped),
                updates=stream.updates,
                total_steps=stream.steps,
                stream=stream.info,
            )
        atomic_write_text(os.path.join(self.out, "live.json"), json.dumps(doc, indent=1) + "\n")
        self._save_cost = time.perf_counter() - t
        self._last_save = time.perf_counter()
        return done

    def maybe_save(self, stream, extra=None):
        wait = max(self.save_every, 20.0 * self._save_cost)  # rebuilding never takes over the loop
        if self.frames and time.perf_counter() - self._last_save >= wait:
            self.save(stream, extra=extra)

    def finish(self, stream, extra=None):
        done = self.save(stream, final=True, extra=extra)
        tr = stream.tracks()
        if tr is not None:
            from taichi_flow.analysis.tracks import save_tracks

            pts = tr["points"]
            vis = tr.get("visible", np.ones(pts.shape[:2], bool))
            path = os.path.join(self.out, "tracks.npz")
            save_tracks(path, pts, vis, tr["query_frame"], confidence=tr["confidence"], occluded=tr.get("occluded"))
        for j in done:
            os.remove(self._spool_path(j))
        try:
            os.rmdir(self.spool)
        except OSError:
            pass
        return done


# ---- the viewer ----------------------------------------------------------------------------
class LiveViewer:
    """Logs each result to a Rerun stream: the live viewer (spawned) or an .rrd file."""

    def __init__(self, spawn=False, rrd=None, max_arrows=2000):
        import rerun as rr

        self.rr, self.max_arrows = rr, max_arrows
        self.rec = rr.RecordingStream("taichi-flow-live")
        if spawn:
            from taichi_flow.viz.recording import viewer_command

            if sys.platform.startswith("linux") and not (
                os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
            ):
                raise LiveError("no display here for the live viewer: use --no-viewer (or --rrd FILE)")
            if viewer_command() is None:
                raise LiveError("the Rerun viewer is not installed: pip install rerun-sdk, or use --no-viewer")
            self.rec.spawn()
        else:
            self.rec.save(rrd)
        self.trail = []

    def log(self, r):
        from taichi_flow.viz.recording import speed_colors

        rr, rec = self.rr, self.rec
        rec.set_time("frame", sequence=int(r.index))
        rec.log("world/points", rr.Points3D(r.points, radii=-1.0))
        f = np.asarray(r.prev_flow, np.float64)
        s = np.linalg.norm(f, axis=1)
        moving = np.nonzero(s >= 0.002)[0]
        if len(moving) > self.max_arrows:
            moving = np.sort(np.random.default_rng(int(r.index)).choice(moving, self.max_arrows, replace=False))
        rec.log(
            "world/flow",
            rr.Arrows3D(
                origins=r.prev_points[moving],
                vectors=f[moving],
                colors=speed_colors(s[moving], 0.0, max(float(s.max()), 1e-6)),
                radii=-2.0,
            ),
        )
        if r.tracks is not None:
            self.trail = (self.trail + [np.asarray(r.tracks)])[-10:]
            seg = np.stack(self.trail)
            rec.log("world/tracks", rr.LineStrips3D([seg[:, q] for q in range(seg.shape[1])], radii=-1.0))
        rec.log("plots/latency_ms", rr.Scalars(1000.0 * float(r.latency)))
        rec.log("plots/dropped", rr.Scalars(float(r.dropped)))

    def close(self):
        try:
            self.rec.flush()
        except Exception:  # noqa: BLE001 - the viewer may have been closed
            pass


# ---- the command ---------------------------------------------------------------------------
def add_parser(subparsers):
    """The ``live`` subcommand on ``subparsers`` (taichi_flow.app.cli.build_parser)."""
    s = subparsers.add_parser(
        "live",
        help="live flow and tracks while frames arrive (a played recording, a watched folder, a RealSense camera)",
        description=__doc__.split("\n\n")[0],
    )
    s.add_argument(
        "source",
        nargs="?",
        default=None,
        help="a folder another program writes frames into (watched), 'realsense' (a connected camera), or a "
        "RealSense SDK recording (.bag, .db3) played through pyrealsense2 as if it were the camera",
    )
    s.add_argument("--play", metavar="REC", default=None, help="play a recording (any layout) as if it were live")
    s.add_argument("--fps", type=float, default=None, help="frames per second (default: the source's)")
    s.add_argument("--out", required=True, metavar="RUN", help="the run folder written as it goes")
    s.add_argument("--window", type=int, default=5, help="frames in the sliding window")
    s.add_argument("--budget", type=float, default=0.3, help="seconds of optimiser steps per update")
    s.add_argument(
        "--min-steps",
        type=int,
        default=1,
        help="optimiser steps per update at least (and one in each objective window of the new pairs)",
    )
    s.add_argument(
        "--max-update",
        type=float,
        default=0.6,
        help="seconds an update may take: it takes the newest frames it can refine in that time, "
        "the older waiting ones are dropped (0: every waiting frame)",
    )
    s.add_argument("--max-points", type=int, default=None, help="points per frame at most (default: the preset's)")
    s.add_argument(
        "--guide",
        choices=("auto", "appearance", "rigid", "off"),
        default="auto",
        help="the guide on each new pair (auto: the colour flow on RGB-D frames with colour where the fit's guide has it)",
    )
    s.add_argument("--tracks", type=int, default=256, help="track query points from the first frame (0: none)")
    s.add_argument("--frames", type=int, default=None, help="stop after this many source frames")
    s.add_argument("--idle", type=float, default=None, help="a watched folder: stop after S seconds without a frame")
    s.add_argument("--save-every", type=float, default=2.0, help="seconds between flow.npz rewrites (at least)")
    s.add_argument("--viewer", action=argparse.BooleanOptionalAction, default=False, help="the live Rerun viewer")
    s.add_argument("--rrd", default=None, metavar="FILE", help="log to this .rrd file instead of a viewer")
    s.add_argument("--depth-scale", type=float, default=None, help="a watched folder's depth units per metre")
    s.add_argument("--overwrite", action="store_true", help="replace a non-empty RUN's live results")
    s.set_defaults(func=cmd_live)
    return s


def _source(a):
    if (a.play is None) == (a.source is None):
        raise LiveError("live: give one source: --play REC, a FOLDER being written, or 'realsense'")
    if a.play is not None:
        return PlaySource(a.play, a.fps, a.frames)
    if a.source == "realsense" and not os.path.isdir(a.source):
        return RealSenseSource(a.fps, a.frames)
    if a.source.lower().endswith(REALSENSE_FILES) and not os.path.isdir(a.source):
        return RealSenseSource(a.fps, a.frames, file=a.source)
    return WatchSource(a.source, fps=a.fps, idle=a.idle, frames=a.frames, depth_scale=a.depth_scale)


def cmd_live(a):
    """Run ``taichi-flow live``: 0 when the source ended or Ctrl-C stopped it, 2 (one line) on bad
    input (no camera, a bad option, a frame the stream cannot use)."""
    try:
        return _live(a)
    except LiveError as e:
        print(f"taichi-flow: error: {e}", file=sys.stderr)
        return 2


def _live(a):
    if a.window < 2:
        raise LiveError(f"--window must be >= 2 frames, got {a.window}")
    if not a.budget >= 0:
        raise LiveError(f"--budget must be seconds >= 0, got {a.budget}")
    if not a.max_update >= 0:
        raise LiveError(f"--max-update must be seconds >= 0, got {a.max_update}")
    src = _source(a)
    viewer = LiveViewer(spawn=True) if a.viewer else (LiveViewer(rrd=a.rrd) if a.rrd else None)
    writer = LiveWriter(
        a.out,
        overwrite=a.overwrite,
        save_every=a.save_every,
        options={
            "source": a.play or a.source,
            "fps": getattr(src, "fps", a.fps),
            "window": a.window,
            "budget_s": a.budget,
            "max_update_s": a.max_update or None,
        },
    )
    from taichi_flow.fitting.loop import FitConfig
    from taichi_flow.analysis.stream_tracks import Stream
    from taichi_flow.fitting.stream import StreamError

    cfg = FitConfig(progress=False, max_points=a.max_points)
    quiet = getattr(a, "quiet", False)
    interrupted = False

    def extra():
        return {"source_dropped": int(src.dropped), "interrupted": interrupted}

    stream = Stream(
        window=a.window,
        budget=a.budget,
        min_steps=a.min_steps,
        config=cfg,
        guide=None if a.guide == "auto" else a.guide,
        intrinsics=lambda: src.intrinsics,  # a watched folder's: known when its first frame is read
        tracks=a.tracks,
        max_update=a.max_update or None,
    )
    failure = None
    if not quiet:
        print("taichi-flow: compiling the fit's kernels before the source starts", file=sys.stderr)
    stream.warmup()
    try:
        src.start(stream.offer)
        while True:
            results = stream.update()
            for r in results:
                writer.add(r)
                if viewer is not None:
                    viewer.log(r)
                if not quiet:
                    print(
                        f"frame {r.index}: {len(r.points)} points, latency {r.latency:.2f} s, "
                        f"{r.steps} steps, dropped {r.dropped + src.dropped}",
                        file=sys.stderr,
                    )
            writer.maybe_save(stream, extra())
            if src.error is not None:
                raise src.error
            if not results:
                if src.done.is_set() and stream.waiting() == 0:
                    break
                time.sleep(0.005)
    except KeyboardInterrupt:
        interrupted = True
    except StreamError as e:  # a frame the stream cannot use: what it has is kept, then one line
        failure = e
    finally:
        old = (
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            if threading.current_thread() is threading.main_thread()
            else None
        )
        try:
            src.stop()
            stream.close()
            done = writer.finish(stream, extra())
            if viewer is not None:
                viewer.close()
        finally:
            if old is not None:
                signal.signal(signal.SIGINT, old)
    if failure is not None:
        raise LiveError(str(failure))
    lat = [x for x in writer.latency if x is not None]
    dropped = stream.dropped + src.dropped
    med = f", median latency {np.median(lat):.2f} s" if lat else ""
    print(
        f"{'stopped (Ctrl-C): ' if interrupted else ''}{len(done)} frames in {a.out}{med}, {dropped} dropped",
        file=sys.stderr,
    )
    return 0
