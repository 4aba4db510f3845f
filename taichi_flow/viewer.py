"""The real Rerun viewer, headless: start it on 127.0.0.1, open a .rrd, move the time cursor,
read what each view reports and take screenshots (``rerun --headless`` driven through
``rerun.experimental.ViewerClient``).

It renders with whatever Vulkan driver the machine has; on a machine without a GPU that is
Mesa's software rasteriser (Debian: ``apt-get install mesa-vulkan-drivers``), slow but exact
enough for screenshots. ``ViewerUnavailable`` means the viewer could not start for a reason
outside this package (no binary, no graphics adapter); anything else is an error of ours.
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import tempfile
import time


class ViewerUnavailable(RuntimeError):
    """The Rerun viewer binary is missing or could not start (e.g. no Vulkan adapter)."""


class RecordingUnreadable(ValueError):
    """A .rrd file is truncated, corrupt or not a Rerun recording (the message names it)."""


def verify_rrd(path_rrd, timeout: float = 300.0) -> bool:
    """Check that ``path_rrd`` is a complete Rerun recording with Rerun's own ``rerun rrd verify``.

    Returns True when verified, False when no Rerun binary is installed to ask (nothing checked);
    raises RecordingUnreadable with the verifier's first error (a file cut short has no footer, a
    foreign file no RRD header) otherwise. Every .rrd this package writes ends with a footer."""
    import re

    from .viz import viewer_command
    cmd = viewer_command()
    if cmd is None:
        return False
    try:
        p = subprocess.run([*cmd, "rrd", "verify", os.fspath(path_rrd)], capture_output=True, text=True,
                           timeout=timeout, stdin=subprocess.DEVNULL)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise ViewerUnavailable(f"`rerun rrd verify` could not check {path_rrd} ({e})") from None
    if p.returncode == 0:
        return True
    text = re.sub(r"\x1b\[[0-9;]*m", "", p.stderr + p.stdout)
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    why = next((ln for ln in lines if os.fspath(path_rrd) in ln and "Error: Verification" not in ln), None) or \
        next((ln for ln in lines if "error" in ln.lower()), "not a readable Rerun recording")
    why = why.replace(f'"{os.fspath(path_rrd)}": ', "").replace(f'"{os.fspath(path_rrd)}"', "the file")
    raise RecordingUnreadable(f"{path_rrd}: not a complete Rerun recording ({why[:200]})")


def _free_port(host: str) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _decode_png(png: bytes):
    """PNG bytes -> (H, W, 3) uint8 RGB."""
    import cv2
    import numpy as np

    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise RuntimeError("the viewer returned a screenshot that is not a PNG")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


class HeadlessViewer:
    """A headless Rerun viewer process bound to 127.0.0.1; use as a context manager.

    size: the window in logical points, "WxH". The viewer's own log goes to a temp file, whose
    last lines are quoted when it fails to start.
    """

    def __init__(self, size: str = "1280x720", host: str = "127.0.0.1", start_timeout: float = 60.0):
        from .viz import viewer_command

        cmd = viewer_command()
        if cmd is None:
            raise ViewerUnavailable("the Rerun viewer is not installed (`pip install rerun-sdk`)")
        self.host, self.port = host, _free_port(host)
        self._log = tempfile.NamedTemporaryFile(prefix="rerun-viewer-", suffix=".log", delete=False)
        self.proc = subprocess.Popen(
            [*cmd, "--headless", "--bind", host, "--port", str(self.port), "--hide-welcome-screen",
             "--window-size", size, "--memory-limit", "2GiB"],
            stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True,
            env={**os.environ, "RERUN_APP_ONLY": "true"})
        self.client = None
        try:
            self._connect(start_timeout)
        except BaseException:
            self.close()
            raise

    def _connect(self, timeout):
        from rerun.experimental import ViewerClient

        url = f"rerun+http://{self.host}:{self.port}/proxy"
        deadline = time.monotonic() + timeout
        err = None
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise ViewerUnavailable(f"the Rerun viewer exited with code {self.proc.returncode}: {self.log_tail()}")
            try:
                client = ViewerClient.connect(url)
                client.get_state()
                self.client = client
                return
            except (ConnectionError, TimeoutError, RuntimeError, OSError) as e:
                err = e
                time.sleep(0.3)
        raise ViewerUnavailable(f"the Rerun viewer did not answer on {url} within {timeout:g} s ({err}): "
                                f"{self.log_tail()}")

    def log_tail(self, n: int = 6) -> str:
        """The last ``n`` lines of the viewer's log, on one line."""
        try:
            with open(self._log.name, errors="replace") as f:
                lines = [ln.strip() for ln in f.read().splitlines() if ln.strip()]
        except OSError:
            return ""
        return " | ".join(lines[-n:])

    def open(self, path_rrd, timeout: float = 60.0):
        """Open a .rrd and wait until it has loaded and the blueprint's views exist; returns the
        ViewerState."""
        path_rrd = os.path.abspath(os.fspath(path_rrd))
        self.client.open(path_rrd)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            st = self.client.get_state()
            if not st.loading and st.views and st.recordings and st.recordings[0].timelines:
                return st
            time.sleep(0.2)
        raise RuntimeError(f"{path_rrd}: the viewer did not finish loading it within {timeout:g} s")

    def seek(self, frame: int, timeline: str = "frame"):
        """Pause on ``frame`` of ``timeline``."""
        self.client.set_time(timeline, sequence=int(frame), play_state="paused")

    def state(self):
        return self.client.get_state()

    def screenshot(self, view_id=None):
        """(H, W, 3) uint8 RGB of the whole viewer, or of one view."""
        return _decode_png(self.client.take_screenshot(view_id))

    def close(self):
        if self.proc is not None and self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        try:
            self._log.close()
            os.unlink(self._log.name)
        except OSError:
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def recording_frames(state) -> tuple:
    """The first and last index of the ``frame`` timeline of the active recording."""
    rec = next(r for r in state.recordings if r.store_id == state.active_recording) if state.active_recording \
        else state.recordings[0]
    tl = next((t for t in rec.timelines if t.name == "frame"), None)
    if tl is None or tl.start is None:
        raise RuntimeError("the recording has no `frame` timeline")
    return int(tl.start), int(tl.end)


def save_screenshot(path_rrd, out_png, *, frame: int | None = None, size: str = "1280x720",
                    settle: int = 2) -> dict:
    """Open ``path_rrd`` in a headless viewer, pause on ``frame`` (default: the first), and write
    the whole window to ``out_png`` (atomically). ``settle`` extra screenshots are taken first
    so that the software renderer has drawn everything. Returns {"frame", "views": [(name,
    [report summaries])]}."""
    from capture.files import atomic_write_png

    out_png = os.fspath(out_png)
    with HeadlessViewer(size=size) as v:
        st = v.open(path_rrd)
        first, last = recording_frames(st)
        f = first if frame is None else int(frame)
        if not first <= f <= last:
            raise ValueError(f"{path_rrd}: frame {f} is outside the recording's frames {first}..{last}")
        v.seek(f)
        for _ in range(settle):
            v.screenshot()
        img = v.screenshot()
        st = v.state()
    atomic_write_png(out_png, img)
    return {"frame": f, "views": [(x.name, [r.summary for r in x.reports]) for x in st.views if x.visible]}
