"""`taichi-flow view` reports Rerun's failures: --save never destroys its input or an existing
file, writes atomically and refuses a target it cannot write; --serve, --connect and --url check
their addresses and ports with the OS before spawning, report a Rerun child's exit code, and
--serve prints the address that opens the recording; --screenshot of a .rrd another program
wrote is one line.

Ports are made busy by binding real sockets; the recordings are written with the Rerun SDK
(no Taichi), so these tests are cheap but for the ones that start a Rerun server or viewer."""

import contextlib
import os
import signal
import socket
import sys
import threading
import time
import urllib.parse
import urllib.request

import numpy as np
import pytest

from taichi_flow.app.cli import main


def _rerun_or_skip():
    from taichi_flow.viz.recording import viewer_command

    if viewer_command() is None:
        pytest.skip("the Rerun viewer binary is not installed")


@pytest.fixture
def rrd(tmp_path):
    """A small recording on a `frame` timeline, as taichi-flow writes them."""
    import rerun as rr

    path = str(tmp_path / "src" / "recording.rrd")
    os.makedirs(os.path.dirname(path))
    rec = rr.RecordingStream("taichi-flow")
    rec.save(path)
    for i in range(3):
        rec.set_time("frame", sequence=i)
        rec.log("world/points", rr.Points3D(np.random.default_rng(i).normal(size=(50, 3))))
    rec.flush()
    del rec
    return path


def _err(capsys):
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.startswith("taichi-flow: error:")]
    assert len(lines) == 1, err
    return lines[0]


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _verified(path):
    from taichi_flow.viz.viewer import verify_rrd

    return verify_rrd(path)


# ---- --save ------------------------------------------------------------------------------


def test_save_refuses_its_own_source(rrd, capsys):
    """`view RUN --save RUN/recording.rrd` left a 4.5 kB file of a 1.5 MB one, exit 0."""
    _rerun_or_skip()
    before = open(rrd, "rb").read()
    run = os.path.dirname(rrd)
    for target in (rrd, os.path.join(run, ".", "recording.rrd")):
        assert main(["view", run, "--save", target]) == 2
        assert "being read" in _err(capsys)
        assert main(["view", rrd, "--save", target, "--overwrite"]) == 2  # not even with --overwrite
        assert "being read" in _err(capsys)
    assert open(rrd, "rb").read() == before


def test_save_refuses_an_existing_file_unless_overwrite(rrd, tmp_path, capsys):
    _rerun_or_skip()
    out = tmp_path / "copy.rrd"
    out.write_bytes(b"the user's file")
    assert main(["view", rrd, "--save", str(out)]) == 2
    assert "--overwrite" in _err(capsys)
    assert out.read_bytes() == b"the user's file"
    assert main(["view", rrd, "--save", str(out), "--overwrite"]) == 0
    assert _verified(str(out)) and out.stat().st_size > 1000
    assert not [n for n in os.listdir(tmp_path) if n.startswith(".tmp-")]  # written under a temp name, renamed
    new = tmp_path / "new.rrd"
    assert main(["view", rrd, "--save", str(new)]) == 0
    assert _verified(str(new))


def test_save_to_a_target_that_cannot_be_written_is_one_line(rrd, tmp_path, capsys):
    """A read-only target ended in a traceback. As root a chmod'ed folder is writable, so the
    read-only file system is /sys's there."""
    _rerun_or_skip()
    if os.geteuid() == 0:
        if not os.path.isdir("/sys") or _sys_writable():
            pytest.skip("no read-only folder for root here")
        target = "/sys/taichi-flow-test.rrd"
    else:
        ro = tmp_path / "ro"
        ro.mkdir()
        os.chmod(ro, 0o555)
        target = str(ro / "x.rrd")
    assert main(["view", rrd, "--save", target]) == 2
    line = _err(capsys)
    assert "--save" in line and "not writable" in line
    assert not os.path.exists(target)


def _sys_writable():
    import tempfile

    try:
        fd, p = tempfile.mkstemp(dir="/sys")
    except OSError:
        return False
    os.close(fd)
    os.unlink(p)
    return True


# ---- --connect / --url -------------------------------------------------------------------


def test_connect_or_url_with_nothing_listening(rrd, capsys):
    """--url with no viewer at the address exited 0 having sent the recording nowhere."""
    _rerun_or_skip()
    port = _free_port()  # bound and let go: nothing listens there
    assert main(["view", rrd, "--connect", "--url", f"rerun+http://127.0.0.1:{port}/proxy"]) == 2
    line = _err(capsys)
    assert f"127.0.0.1:{port}" in line and "no Rerun viewer" in line
    assert main(["view", rrd, "--url", f"rerun+http://127.0.0.1:{port}/proxy"]) == 2
    assert f"127.0.0.1:{port}" in _err(capsys)
    assert main(["view", rrd, "--url", "rerun+http://127.0.0.1:99999/proxy"]) == 2
    assert "99999" in _err(capsys)


# ---- --serve -----------------------------------------------------------------------------


def test_serve_refuses_a_busy_port(rrd, capsys):
    """A port another program listens on (a real socket bound here): one line naming the option,
    for the web port and for the gRPC port, before any Rerun process starts."""
    _rerun_or_skip()
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        free = _free_port()
        assert main(["view", rrd, "--serve", "--web-port", str(port), "--grpc-port", str(free)]) == 2
        line = _err(capsys)
        assert f"--web-port {port}" in line and "in use" in line
        assert main(["view", rrd, "--serve", "--web-port", str(free), "--grpc-port", str(port)]) == 2
        line = _err(capsys)
        assert f"--grpc-port {port}" in line and "in use" in line


@pytest.mark.parametrize(
    "args, words",
    [
        (["--web-port", "99999"], ["--web-port 99999", "1..65535"]),
        (["--grpc-port", "0"], ["--grpc-port 0"]),
        (["--bind", "192.0.2.1"], ["--bind 192.0.2.1", "not an address of this machine"]),  # TEST-NET-1: nobody's
        (["--bind", "no-such-host.invalid"], ["--bind no-such-host.invalid"]),
    ],
)
def test_serve_refuses_bad_ports_and_addresses(rrd, capsys, args, words):
    _rerun_or_skip()
    assert main(["view", rrd, "--serve", *args]) == 2
    line = _err(capsys)
    for w in words:
        assert w in line, line


def test_serve_reports_the_rerun_servers_exit_code(rrd, capsys):
    """An address the OS resolves but Rerun's --bind does not take (a host name): the server
    exits with code 2 at once; view said nothing and exited 0."""
    _rerun_or_skip()
    assert (
        main(
            [
                "view",
                rrd,
                "--serve",
                "--bind",
                "localhost",
                "--web-port",
                str(_free_port()),
                "--grpc-port",
                str(_free_port()),
            ]
        )
        == 2
    )
    line = _err(capsys)
    assert "exited with code" in line and "localhost" in line


def _children():
    me = os.getpid()
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                if int(open(f"/proc/{d}/stat").read().rsplit(")", 1)[1].split()[1]) == me:
                    out.append(int(d))
            except (OSError, IndexError, ValueError):
                pass
    return out


@contextlib.contextmanager
def _serving(rrd):
    """`taichi-flow view RRD --serve` in a thread on two free ports -> (web, grpc, thread, rc);
    on exit, SIGTERM to the processes it started (the server) and the thread joined."""
    web, grpc = _free_port(), _free_port()
    while grpc == web:
        grpc = _free_port()
    before = set(_children())
    rc = []
    t = threading.Thread(
        target=lambda: rc.append(main(["view", rrd, "--serve", "--web-port", str(web), "--grpc-port", str(grpc)]))
    )
    t.start()
    try:
        yield web, grpc, t, rc
    finally:
        for pid in set(_children()) - before:  # the rerun server (or entry script) view started
            os.kill(pid, signal.SIGTERM)
        t.join(timeout=30)


@pytest.mark.skipif(not os.path.exists("/proc"), reason="needs Linux /proc")
def test_serve_prints_the_address_that_opens_the_recording(rrd, capsys):
    """The printed web address carries the recording's gRPC proxy as its `url` parameter
    (without it the web viewer shows its welcome page), and both ports answer."""
    _rerun_or_skip()
    with _serving(rrd) as (web, grpc, t, rc):
        addr = None
        for _ in range(600):
            err = capsys.readouterr().err
            addr = next((w for ln in err.splitlines() for w in ln.split() if w.startswith("http://")), None)
            if addr or not t.is_alive():
                break
            time.sleep(0.1)
        assert addr, "no address printed"
        u = urllib.parse.urlsplit(addr)
        assert u.port == web and u.hostname == "127.0.0.1"
        assert urllib.parse.parse_qs(u.query)["url"] == [f"rerun+http://127.0.0.1:{grpc}/proxy"]
        with urllib.request.urlopen(addr, timeout=10) as resp:  # the web viewer serves this very address
            assert resp.status == 200
        with socket.create_connection(("127.0.0.1", grpc), timeout=5):
            pass
    assert rc == [0]


def test_serve_leaves_no_server_behind_when_rerun_is_the_entry_script(rrd, capsys, monkeypatch):
    """With the venv's bin/ on PATH (an activated venv), `rerun` is a Python entry script that
    starts the viewer binary as its own child: stopping `view --serve`'s child (the script) must
    not leave the binary serving on its own (it was reparented to init and kept its ports)."""
    _rerun_or_skip()
    bin_dir = os.path.dirname(sys.executable)
    if not os.path.exists(os.path.join(bin_dir, "rerun")):
        pytest.skip("no rerun entry script beside this Python")
    monkeypatch.setenv("PATH", bin_dir + os.pathsep + os.environ.get("PATH", ""))
    with _serving(rrd) as (web, grpc, t, rc):
        for _ in range(600):
            if "serving" in capsys.readouterr().err or not t.is_alive():
                break
            time.sleep(0.1)
    assert rc == [0]
    time.sleep(0.5)
    left = []
    for d in os.listdir("/proc"):
        try:
            cmd = open(f"/proc/{d}/cmdline", "rb").read().split(b"\0")
        except OSError:
            continue
        if b"--serve-web" in cmd and str(grpc).encode() in cmd:
            left.append(int(d))
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert not left, f"the Rerun server (pid {left}) outlived `view --serve`"


# ---- --screenshot of another program's recording --------------------------------------------


def _viewer_or_skip():
    from taichi_flow.viz.viewer import HeadlessViewer, ViewerUnavailable

    _rerun_or_skip()
    try:
        HeadlessViewer().close()
    except ViewerUnavailable as e:
        pytest.skip(f"the headless viewer does not start here: {e}")


@pytest.mark.slow
def test_screenshot_of_a_recording_another_program_wrote_is_one_line(tmp_path, capsys):
    """A .rrd on another timeline (no `frame`), and one that holds only a blueprint: a
    RuntimeError traceback (the second after a 60 s wait); now one line, exit 2."""
    import rerun as rr
    import rerun.blueprint as rrb

    _viewer_or_skip()
    other = str(tmp_path / "other.rrd")
    rec = rr.RecordingStream("other-program")
    rec.save(other)
    rec.set_time("t", sequence=0)
    rec.log("p", rr.Points3D([[0.0, 0.0, 0.0]]))
    rec.flush()
    del rec
    bp = str(tmp_path / "blueprint.rrd")
    rec = rr.RecordingStream("bp")
    rec.save(bp, default_blueprint=rrb.Spatial3DView(origin="/"))
    rec.flush()
    del rec
    assert main(["view", other, "--screenshot", str(tmp_path / "a.png")]) == 2
    assert "`frame` timeline" in _err(capsys)
    t0 = time.perf_counter()
    assert main(["view", bp, "--screenshot", str(tmp_path / "b.png")]) == 2
    assert "blueprint" in _err(capsys)
    assert time.perf_counter() - t0 < 45
    assert not os.path.exists(tmp_path / "a.png") and not os.path.exists(tmp_path / "b.png")


def test_the_native_viewer_failing_to_start_is_reported(rrd, monkeypatch, capsys):
    """A display that is not there (DISPLAY=:99, no X server): the viewer exits with code 1 at
    once; view printed "opened ... in the Rerun viewer", exit 0."""
    _rerun_or_skip()
    if os.path.exists("/tmp/.X11-unix/X99"):
        pytest.skip("an X server answers on :99 here")
    with socket.socket() as s:
        if s.connect_ex(("127.0.0.1", 9876)) == 0:
            pytest.skip("a Rerun viewer already runs here (a second one hands the file over to it)")
    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["view", rrd]) == 2
    cap = capsys.readouterr()
    assert "opened" not in cap.out and "Traceback" not in cap.err
    assert "taichi-flow: error: the Rerun viewer exited with code 1" in cap.err


def test_url_with_a_viewer_listening_forwards_the_recording(rrd, capsys):
    """The other side of the check: a real Rerun gRPC server on a free port takes the recording."""
    import subprocess
    from taichi_flow.viz.recording import viewer_command

    _rerun_or_skip()
    port = _free_port()
    srv = subprocess.Popen(  # its own process group: an entry-script 'rerun' runs the binary as a child
        [*viewer_command(), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        for _ in range(300):
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            assert srv.poll() is None, "the gRPC server did not start"
            time.sleep(0.1)
        assert main(["view", rrd, "--url", f"rerun+http://127.0.0.1:{port}/proxy"]) == 0
    finally:
        from taichi_flow.viz.viewer import _stop_group

        _stop_group(srv)  # the whole group: terminating an entry script alone left the server running
        srv.wait(timeout=10)


def test_save_that_runs_out_of_space_leaves_the_target_as_it_was(tmp_path):
    """A write that fails part way (RLIMIT_FSIZE stands in for a full disk: writes past 40 kB fail
    with EFBIG) left a partial file, exit 0, then a traceback. Now: one line, exit 2, the old
    target untouched, no temp file left."""
    import subprocess
    import sys

    _rerun_or_skip()
    import rerun as rr

    src = str(tmp_path / "big.rrd")
    rec = rr.RecordingStream("taichi-flow")
    rec.save(src)
    for i in range(3):
        rec.set_time("frame", sequence=i)
        rec.log("world/points", rr.Points3D(np.random.default_rng(i).normal(size=(5000, 3))))
    rec.flush()
    del rec
    assert os.path.getsize(src) > 100_000
    out = tmp_path / "out" / "copy.rrd"
    out.parent.mkdir()
    out.write_bytes(b"the user's file")
    code = (
        "import resource, signal, sys\n"
        "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
        "resource.setrlimit(resource.RLIMIT_FSIZE, (40000, 40000))\n"
        "from taichi_flow.app.cli import main\n"
        f"sys.exit(main(['view', {src!r}, '--save', {str(out)!r}, '--overwrite']))\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr[-2000:]
    assert "Traceback" not in p.stderr
    assert "taichi-flow: error: --save" in p.stderr and "left as it was" in p.stderr
    assert out.read_bytes() == b"the user's file"
    assert os.listdir(out.parent) == ["copy.rrd"]
