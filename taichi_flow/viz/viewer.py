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

from taichi_flow.errors import BadInput, UserError


class ViewerUnavailable(RuntimeError):
    """The Rerun viewer binary is missing or could not start (e.g. no Vulkan adapter)."""


class RecordingUnreadable(UserError, ValueError):
    """A .rrd file is truncated, corrupt or not a Rerun recording (the message names it)."""


def verify_rrd(path_rrd, timeout: float = 300.0) -> bool:
    """Check that ``path_rrd`` is a complete Rerun recording with Rerun's own ``rerun rrd verify``.

    Returns True when verified, False when no Rerun binary is installed to ask (nothing checked);
    raises RecordingUnreadable with the verifier's first error (a file cut short has no footer, a
    foreign file no RRD header) otherwise. Every .rrd this package writes ends with a footer."""
    import re

    from taichi_flow.viz.recording import viewer_command

    cmd = viewer_command()
    if cmd is None:
        return False
    try:
        p = subprocess.run(
            [*cmd, "rrd", "verify", os.fspath(path_rrd)],
            capture_output=True,
            text=True,
            timeout=timeout,
            stdin=subprocess.DEVNULL,
        )
    except (OSError, subprocess.TimeoutExpired) as e:
        raise ViewerUnavailable(f"`rerun rrd verify` could not check {path_rrd} ({e})") from None
    if p.returncode == 0:
        return True
    text = re.sub(r"\x1b\[[0-9;]*m", "", p.stderr + p.stdout)
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    why = next((ln for ln in lines if os.fspath(path_rrd) in ln and "Error: Verification" not in ln), None) or next(
        (ln for ln in lines if "error" in ln.lower()), "not a readable Rerun recording"
    )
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
        from taichi_flow.viz.recording import viewer_command

        cmd = viewer_command()
        if cmd is None:
            raise ViewerUnavailable("the Rerun viewer is not installed (`pip install rerun-sdk`)")
        self.host, self.port = host, _free_port(host)
        self._log = tempfile.NamedTemporaryFile(prefix="rerun-viewer-", suffix=".log", delete=False)
        self.proc = subprocess.Popen(
            [
                *cmd,
                "--headless",
                "--bind",
                host,
                "--port",
                str(self.port),
                "--hide-welcome-screen",
                "--window-size",
                size,
                "--memory-limit",
                "2GiB",
            ],
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            env={**os.environ, "RERUN_APP_ONLY": "true"},
        )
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
        raise ViewerUnavailable(
            f"the Rerun viewer did not answer on {url} within {timeout:g} s ({err}): {self.log_tail()}"
        )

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
        loaded_at = None
        while time.monotonic() < deadline:
            st = self.client.get_state()
            if not st.loading and st.views and st.recordings and st.recordings[0].timelines:
                return st
            if not st.loading:
                loaded_at = loaded_at or time.monotonic()
                if time.monotonic() - loaded_at > 5.0:  # loaded, and still no recording on a timeline
                    what = (
                        "no recording, only a blueprint"
                        if not st.recordings
                        else "no data on a timeline (only a blueprint or static data)"
                        if not st.recordings[0].timelines
                        else "no view to show"
                    )
                    raise RecordingUnreadable(f"{path_rrd}: holds {what}; not a recording `taichi-flow fit` wrote")
            else:
                loaded_at = None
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
    rec = (
        next(r for r in state.recordings if r.store_id == state.active_recording)
        if state.active_recording
        else state.recordings[0]
    )
    tl = next((t for t in rec.timelines if t.name == "frame"), None)
    if tl is None or tl.start is None:
        raise RecordingUnreadable(
            f"{getattr(rec, 'location', None) or 'the recording'}: has no `frame` timeline "
            f"(timelines: {', '.join(t.name for t in rec.timelines) or 'none'}); not a "
            "recording `taichi-flow fit` wrote"
        )
    return int(tl.start), int(tl.end)


def save_screenshot(path_rrd, out_png, *, frame: int | None = None, size: str = "1280x720", settle: int = 2) -> dict:
    """Open ``path_rrd`` in a headless viewer, pause on ``frame`` (default: the first), and write
    the whole window to ``out_png`` (atomically). ``settle`` extra screenshots are taken first
    so that the software renderer has drawn everything. Returns {"frame", "views": [(name,
    [report summaries])]}."""
    from capture.files import atomic_write_png

    out_png = os.fspath(out_png)
    with HeadlessViewer(size=size) as v:
        st = v.open(path_rrd)
        try:
            first, last = recording_frames(st)
        except RecordingUnreadable as e:
            raise RecordingUnreadable(f"{path_rrd}: {str(e).split(': ', 1)[-1]}") from None
        f = first if frame is None else int(frame)
        if not first <= f <= last:
            raise BadInput(f"{path_rrd}: frame {f} is outside the recording's frames {first}..{last}")
        v.seek(f)
        for _ in range(settle):
            v.screenshot()
        img = v.screenshot()
        st = v.state()
    atomic_write_png(out_png, img)
    return {"frame": f, "views": [(x.name, [r.summary for r in x.reports]) for x in st.views if x.visible]}


# ---- the Rerun children of `taichi-flow view`: addresses checked first, exit codes reported ----


class ViewerFailed(UserError, ValueError):
    """A Rerun child failed (its exit code and last lines in the message), or the address or port
    it was given cannot work (checked with the OS before it is spawned)."""


def _strip_ansi(text: str) -> str:
    import re

    return re.sub(r"\x1b\[[0-9;]*m", "", text)


def _tail(path: str, n: int = 3) -> str:
    try:
        with open(path, errors="replace") as f:
            lines = [ln.strip() for ln in _strip_ansi(f.read()).splitlines() if ln.strip()]
    except OSError:
        return ""
    err = [ln for ln in lines if "error" in ln.lower()]
    return " | ".join((err or lines)[-n:])[:400]


def check_port(port, option: str) -> int:
    """A TCP port number 1..65535 given as ``option``, else ViewerFailed."""
    if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
        raise ViewerFailed(f"{option} {port}: not a TCP port (1..65535)")
    return port


def check_can_listen(host: str, port: int, option: str, bind_option: str = "--bind") -> None:
    """Bind ``host:port`` as the server would (SO_REUSEADDR, as Rust's listeners do) and let go:
    a busy port, or an address that is not this machine's, is a ViewerFailed naming the option."""
    import errno

    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as e:
        raise ViewerFailed(f"{bind_option} {host}: not an address of this machine ({e})") from None
    fam, _, _, _, addr = infos[0]
    with socket.socket(fam, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(addr)
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                raise ViewerFailed(
                    f"{option} {port}: already in use on {host} (another program listens there); "
                    f"choose another {option}"
                ) from None
            if e.errno in (errno.EADDRNOTAVAIL, errno.EAFNOSUPPORT):
                raise ViewerFailed(f"{bind_option} {host}: not an address of this machine ({e.strerror})") from None
            raise ViewerFailed(f"{option} {port}: cannot listen on {host}:{port} ({e.strerror or e})") from None


def _listening(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=1.0):
            return True
    except OSError:
        return False


def web_address(bind: str, web_port: int, grpc_port: int) -> str:
    """The web viewer's address that opens the served recording: its ``url`` parameter is the
    gRPC proxy, ``rerun+http://HOST:GRPC/proxy`` (the ``+`` percent-encoded, as Rerun writes it).
    HOST: the bind address, or this machine's name when it listens on every interface."""
    host = socket.gethostname() if bind in ("0.0.0.0", "::", "") else bind
    if ":" in host:  # an IPv6 literal
        host = f"[{host}]"
    return f"http://{host}:{web_port}/?url=rerun%2Bhttp://{host}:{grpc_port}/proxy"


def serve(path_rrd, *, bind: str, web_port: int, grpc_port: int, say=print, start_timeout: float = 60.0) -> None:
    """``rerun --serve-web`` on ``path_rrd`` until it ends (Ctrl-C stops it). Ports and address
    are checked with the OS first; a server that exits with a non-zero code (or never listens) is
    a ViewerFailed with its last lines. ``say`` gets the address to open once both ports listen."""
    from taichi_flow.viz.recording import viewer_command

    check_port(web_port, "--web-port")
    check_port(grpc_port, "--grpc-port")
    if web_port == grpc_port:
        raise ViewerFailed(f"--web-port and --grpc-port are both {web_port}; they need two ports")
    check_can_listen(bind, grpc_port, "--grpc-port")
    check_can_listen(bind, web_port, "--web-port")
    cmd = viewer_command()
    if cmd is None:
        raise ViewerUnavailable("the Rerun viewer is not installed: `pip install rerun-sdk`")
    log = tempfile.NamedTemporaryFile(prefix="rerun-serve-", suffix=".log", delete=False)
    proc = subprocess.Popen(
        [
            *cmd,
            "--serve-web",
            "--bind",
            bind,
            "--port",
            str(grpc_port),
            "--web-viewer-port",
            str(web_port),
            os.fspath(path_rrd),
        ],
        stdin=subprocess.DEVNULL,
        stdout=log,
        stderr=subprocess.STDOUT,
        # its own process group: `rerun` may be the Python entry script that starts the viewer
        # binary as ITS child, and stopping the script alone would leave the server running
        start_new_session=True,
    )
    host = "127.0.0.1" if bind in ("0.0.0.0", "") else "::1" if bind == "::" else bind
    try:
        deadline = time.monotonic() + start_timeout
        while proc.poll() is None and not (_listening(host, web_port) and _listening(host, grpc_port)):
            if time.monotonic() > deadline:
                raise ViewerFailed(
                    f"the Rerun web viewer did not listen on {bind}:{web_port} within "
                    f"{start_timeout:g} s: {_tail(log.name)}"
                )
            time.sleep(0.1)
        if proc.poll() is None:
            say(
                f"serving {path_rrd}: open {web_address(bind, web_port, grpc_port)} "
                f"(gRPC on port {grpc_port}); Ctrl-C stops"
            )
        try:
            rc = proc.wait()
        except KeyboardInterrupt:
            _stop_group(proc)
            return
        if rc > 0:  # (killed by a signal, rc < 0: stopped, not failed)
            raise ViewerFailed(f"the Rerun web viewer exited with code {rc}: {_tail(log.name)}")
    finally:
        _stop_group(proc)  # also when the script ended but the binary it started did not
        log.close()
        try:
            os.unlink(log.name)
        except OSError:
            pass


def _stop_group(proc) -> None:
    """SIGTERM to ``proc``'s process group (its own: ``start_new_session``), SIGKILL after 10 s."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            break
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            try:
                os.killpg(proc.pid, 0)
            except (ProcessLookupError, PermissionError):
                break
            proc.poll()  # reaps the direct child once it has ended
            time.sleep(0.05)
        else:
            continue
        break
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        pass


def grpc_address(url: str | None) -> tuple:
    """A Rerun viewer's gRPC URL (``rerun+http://HOST:PORT/proxy``, or None: Rerun's default
    127.0.0.1:9876) -> (host, port); ViewerFailed for one that is not such a URL."""
    from urllib.parse import urlsplit

    if url is None:
        return "127.0.0.1", 9876
    u = urlsplit(url if "://" in url else f"rerun+http://{url}")
    if u.scheme not in ("rerun+http", "rerun+https", "rerun", "http", "https") or not u.hostname:
        raise ViewerFailed(f"--url {url}: not a Rerun viewer address (rerun+http://HOST:PORT/proxy)")
    try:
        port = u.port or 9876
    except ValueError:
        raise ViewerFailed(f"--url {url}: the port is not a TCP port (1..65535)") from None
    return u.hostname, port


def check_reachable(url: str | None, timeout: float = 3.0) -> None:
    """A viewer listens at ``url`` (``grpc_address``), asked with a TCP connection, else ViewerFailed."""
    host, port = grpc_address(url)
    try:
        with socket.create_connection((host, port), timeout=timeout):
            pass
    except OSError as e:
        what = f"--url {url}" if url else "--connect (the default viewer address 127.0.0.1:9876)"
        raise ViewerFailed(
            f"{what}: no Rerun viewer listens on {host}:{port} ({e.strerror or e}); start "
            "one (`rerun`) or give its address with --url"
        ) from None


def check_save_target(path_rrd, out, overwrite: bool) -> str:
    """Before writing ``out`` (view --save): not the recording being read, not an existing file
    (unless ``overwrite``), in a folder that can be written. Returns the folder."""
    out = os.fspath(out)
    src = os.fspath(path_rrd)
    if os.path.exists(out):
        if os.path.isdir(out):
            raise ViewerFailed(f"--save {out}: is a folder; give the .rrd file to write")
        if os.path.samefile(out, src):
            raise ViewerFailed(f"--save {out}: is the recording being read ({src}); choose another file")
        if not overwrite:
            raise ViewerFailed(f"--save {out}: exists; pass --overwrite to replace it")
    d = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(d):
        raise ViewerFailed(f"--save {out}: the folder {d} does not exist")
    try:
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".rrd", dir=d)
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        raise ViewerFailed(f"--save {out}: not writable ({e.strerror or e})") from None
    return d


def forward(
    path_rrd,
    *,
    connect: bool = False,
    url: str | None = None,
    save: str | None = None,
    stdout: bool = False,
    overwrite: bool = False,
) -> None:
    """Send a .rrd's contents to one of Rerun's sinks: a running viewer (``connect``/``url``,
    checked to listen first) or stdout, through the Rerun SDK; or a new .rrd file (``save``): the
    verified recording's bytes, written to a temp file beside the target, checked again with
    ``rerun rrd verify`` and renamed (``capture.files.atomic_write``), so that a failure (a full
    disk) leaves the target as it was. (Rerun's own file sink is not used: a write that fails part
    way leaves its flush, disconnect or the interpreter's exit waiting forever.)"""
    path_rrd = os.fspath(path_rrd)
    if save is not None:
        import shutil
        from capture.files import atomic_write

        check_save_target(path_rrd, save, overwrite)

        def write(tmp):
            shutil.copyfile(path_rrd, tmp)
            try:
                verify_rrd(tmp)
            except RecordingUnreadable as e:
                raise ViewerFailed(
                    f"--save {save}: the copy is not a complete recording "
                    f"({str(e).split('(', 1)[-1].rstrip(')')}); {save} is left as it was"
                ) from None

        try:
            atomic_write(save, write, ".rrd")
        except OSError as e:
            raise ViewerFailed(
                f"--save {save}: could not be written ({e.strerror or e}); {save} is left as it was"
            ) from None
        return
    import rerun as rr

    if connect or url:
        check_reachable(url)
    rec = rr.RecordingStream("taichi-flow")
    if stdout:
        rec.stdout()
    else:
        rec.connect_grpc(url)
    rec.log_file_from_path(path_rrd)
    try:  # a finite wait: a sink that dies part way could otherwise leave flush waiting forever
        rec.flush(timeout_sec=20.0 + os.path.getsize(path_rrd) / 5e6)
    except RuntimeError as e:  # the viewer went away while it was sent
        where = f"--url {url}" if url else "--connect" if connect else "--stdout"
        raise ViewerFailed(f"{where}: Rerun could not send the recording ({e})") from None
    rec.disconnect()


def open_native(path_rrd, settle: float = 2.0):
    """``viz.open_viewer`` (the native viewer, left running), then ``settle`` seconds to see it
    start: a viewer that exits with a non-zero code by then (no X server, no graphics adapter) is
    a ViewerFailed with that code, not "opened". Returns the Popen."""
    from taichi_flow.viz.recording import open_viewer

    proc = open_viewer(path_rrd)
    try:
        rc = proc.wait(timeout=settle)
    except subprocess.TimeoutExpired:
        return proc
    if rc != 0:
        raise ViewerFailed(
            f"the Rerun viewer exited with code {rc} on {os.fspath(path_rrd)} (its own message is "
            "above); on a machine without a display use --serve, --save or --screenshot"
        )
    return proc
