"""Fitting many recordings: the batch manifest ``DIR/batch.json`` and the engines that run the fits.

A batch fits every recording as ``taichi-flow fit`` would, one run folder per recording under
``DIR`` (``DIR/NAME``, named after the recording; collisions get ``-2``, ``-3``...), each in a
worker process of its own (its own Taichi runtime). The driver process alone writes the
manifest, atomically, after every change of state, so a killed batch leaves a manifest that
says what was done.

Safety: the batch touches nothing outside ``DIR``: a NAME is one folder name (no ``/``, no
``..``), run folders are always ``DIR/NAME`` (a copied batch folder acts on the copy), and a
run folder is emptied (to fit afresh) only when the batch made it (its marker ``MARKER``),
it holds no checkpoint, and nothing but the files a fit writes. The driver holds a lock on
``DIR`` (``taichi_flow.store.locks``: a second batch on ``DIR`` is refused) and each worker one on its
run folder (so does every ``fit``: a ``fit --resume`` on a running batch's folder is refused).
Local workers die with their driver (``PR_SET_PDEATHSIG``, else a thread that watches the
parent), and a rerun waits for a ``running`` entry's old worker to let go of its run folder
before touching it (and refuses, naming it, when it does not).

Manifest (``DIR/batch.json``, JSON):
    ``version`` 1, ``fit_options`` {option: value} (the ``fit`` options every recording gets;
    a rerun with other options is refused), ``updated`` (Unix seconds), ``recordings``: a list
    of entries, in input order, each ``{"name", "input" (absolute path), "run" (the run folder,
    relative to DIR: always NAME), "state": "pending"|"running"|"done"|"failed", "error" (one line or null),
    "seconds" (the last attempt's wall-clock seconds in the worker, or null), "attempts",
    "steps", "stop_reason", "resumed_from_step" (the checkpoint step the last attempt resumed
    from, or null), "metrics" (flattened scalar metrics when the recording has ground truth,
    else null), "host", "worker_pid"}``.

Rerunning a batch: ``done`` entries are skipped; ``running`` (the batch was killed) and
``pending`` ones are fitted, resuming from ``RUN/checkpoint.npz`` when it exists (a run folder
without a checkpoint holds no progress and is started afresh, when the batch made it and it
holds only a fit's files; else that recording fails, naming what to move); ``failed`` ones are
rerun (and resumed) only with ``retry_failed``. Inputs not yet in the manifest are appended.

Engines: ``local`` (worker processes started with the spawn method, each given its own CPU
cores and Taichi thread count through ``TAICHI_FLOW_THREADS``) and ``ray`` (one Ray Core task
per recording; ``DIR`` and the inputs must be at the same path on every node). Taichi's offline
cache keys its compiled kernels by the CPU thread count, so a worker thread count that differs
from the machine's default compiles every kernel once (minutes on a small CPU), then reuses it.
"""

from __future__ import annotations

import glob
import json
import os
import re
import shutil
import socket
import sys
import time
import traceback

import numpy as np

from capture.files import atomic_write_text

from taichi_flow.store import locks
from taichi_flow.store.names import unique_name
from taichi_flow.store.folder import BOOKKEEPING, FILES
from taichi_flow.errors import UserError, user_errors

MANIFEST = "batch.json"
STATES = ("pending", "running", "done", "failed")
VERSION = 1
MARKER = ".taichi-flow-batch"  # in the run folders a batch made: {"made_by": "taichi-flow batch", "name"}
RESERVED = (MANIFEST, "logs")
RELEASE_WAIT = 10.0  # seconds a rerun waits for an old worker to let go of its run folder


class BatchError(UserError, ValueError):
    """Bad batch arguments or an unusable manifest (the CLI exits with code 2)."""


# ---- inputs and names ----------------------------------------------------------------------

_GLOB_CHARS = set("*?[")
_LIST_SUFFIXES = (".txt", ".list", ".lst")


def expand_inputs(inputs) -> list:
    """Recording paths from paths, glob patterns and text files of paths (``.txt``/``.list``/
    ``.lst``: one path per line, ``#`` comments, relative paths resolved against the list's
    folder). Returns absolute paths, in the order given, without duplicates. Raises BatchError
    naming the first input that is missing or matches nothing."""
    out, seen = [], set()

    def add(p, origin):
        if not os.path.exists(p):
            raise BatchError(f"{p}: no such recording" + (f" (listed in {origin})" if origin else ""))
        a = os.path.abspath(p)
        key = os.path.realpath(a)
        if key not in seen:
            seen.add(key)
            out.append(a)

    for item in inputs:
        item = os.fspath(item)
        if _GLOB_CHARS & set(item) and not os.path.exists(item):
            matches = sorted(glob.glob(item))
            if not matches:
                raise BatchError(f"{item}: the pattern matches no file or folder")
            for m in matches:
                add(m, None)
        elif os.path.isfile(item) and item.endswith(_LIST_SUFFIXES):
            base = os.path.dirname(os.path.abspath(item))
            try:
                lines = open(item, encoding="utf-8").read().splitlines()
            except (OSError, UnicodeDecodeError) as e:
                raise BatchError(f"{item}: not a readable list of paths ({e})") from None
            paths = [ln.split("#", 1)[0].strip() for ln in lines]
            paths = [p for p in paths if p]
            if not paths:
                raise BatchError(f"{item}: the list of recordings is empty")
            for p in paths:
                add(p if os.path.isabs(p) else os.path.join(base, p), item)
        else:
            add(item, None)
    if not out:
        raise BatchError("no recordings given")
    return out


def recording_name(path: str) -> str:
    """A run-folder name for a recording: its base name without a file extension."""
    base = os.path.basename(os.path.normpath(path))
    stem, ext = os.path.splitext(base)
    name = stem if ext and os.path.isfile(path) else base
    name = "".join(c if c.isalnum() or c in "-_." else "_" for c in name).strip(".") or "recording"
    return name


def check_name(name, where: str) -> str:
    """``name`` when it is one folder name inside a batch folder, else BatchError naming ``where``."""
    if (
        not isinstance(name, str)
        or name in ("", ".", "..")
        or any(c in name for c in "/\\\0")
        or name.startswith(".")
        or name in RESERVED
    ):
        raise BatchError(
            f"{where}: recording name {name!r} is not one folder name inside the batch folder "
            "(no '/', no '..', not empty, not starting with '.', not batch.json or logs)"
        )
    return name


# ---- the manifest -------------------------------------------------------------------------


def new_entry(name: str, input_path: str) -> dict:
    return {
        "name": name,
        "input": input_path,
        "run": name,
        "state": "pending",
        "error": None,
        "seconds": None,
        "attempts": 0,
        "steps": None,
        "stop_reason": None,
        "resumed_from_step": None,
        "metrics": None,
        "host": None,
        "worker_pid": None,
    }


class Manifest:
    """``DIR/batch.json`` in memory; ``save()`` writes it atomically (tmp file + rename)."""

    def __init__(self, out_dir: str, doc: dict):
        self.dir = os.path.abspath(out_dir)
        self.path = os.path.join(self.dir, MANIFEST)
        self.doc = doc

    @property
    def entries(self) -> list:
        return self.doc["recordings"]

    def run_dir(self, e: dict) -> str:
        """The entry's run folder: always DIR/NAME (the manifest's ``run`` is NAME, relative)."""
        return os.path.join(self.dir, e["name"])

    def entry(self, name: str) -> dict:
        for e in self.entries:
            if e["name"] == name:
                return e
        raise KeyError(name)

    def counts(self) -> dict:
        c = {s: 0 for s in STATES}
        for e in self.entries:
            c[e["state"]] += 1
        return c

    def save(self) -> None:
        self.doc["updated"] = time.time()
        atomic_write_text(self.path, json.dumps(self.doc, indent=1, default=_json_default))

    @classmethod
    def open(cls, out_dir: str, inputs: list, fit_options: dict) -> "Manifest":
        """Load ``DIR/batch.json`` (checking its fit options) or start one; add new inputs."""
        out_dir = os.path.abspath(out_dir)
        if os.path.exists(out_dir) and not os.path.isdir(out_dir):
            raise BatchError(f"{out_dir}: exists and is not a folder")
        path = os.path.join(out_dir, MANIFEST)
        opts = json.loads(json.dumps(fit_options, default=_json_default))
        if os.path.exists(path):
            try:
                doc = json.load(open(path))
                ok = (
                    isinstance(doc, dict)
                    and doc.get("version") == VERSION
                    and isinstance(doc.get("recordings"), list)
                    and all(isinstance(e, dict) and e.get("state") in STATES for e in doc["recordings"])
                )
            except (OSError, ValueError) as e:
                raise BatchError(f"{path}: not a readable batch manifest ({e})") from None
            if not ok:
                raise BatchError(f"{path}: not a taichi-flow batch manifest (version {VERSION})")
            names = set()
            for e in doc["recordings"]:
                name = check_name(e.get("name"), path)
                if name in names:
                    raise BatchError(f"{path}: the recording name {name!r} is listed twice")
                names.add(name)
                run = e.get("run", name)
                # older manifests stored the absolute run folder: its last component is the name
                if run != name and not (isinstance(run, str) and os.path.isabs(run) and os.path.basename(run) == name):
                    raise BatchError(
                        f'{path}: recording {name!r} has "run": {run!r}; a batch\'s run folder is '
                        f'always NAME inside the batch folder ("run": {name!r})'
                    )
                e["run"] = name
                if not isinstance(e.get("input"), str):
                    raise BatchError(f'{path}: recording {name!r} has no "input" path')
            old = doc.get("fit_options", {})
            diff = sorted(k for k in set(old) | set(opts) if old.get(k) != opts.get(k))
            if diff:
                k = diff[0]
                raise BatchError(
                    f"{path}: the batch was started with {k}={old.get(k)!r}, this command has "
                    f"{opts.get(k)!r}; use the same fit options or another --out"
                )
        else:
            if os.path.isdir(out_dir) and [n for n in os.listdir(out_dir) if not n.startswith(BOOKKEEPING)]:
                raise BatchError(
                    f"{out_dir}: the folder exists, is not empty and has no {MANIFEST}; choose another --out"
                )
            doc = {"version": VERSION, "fit_options": opts, "created": time.time(), "recordings": []}
        m = cls(out_dir, doc)
        known = {os.path.realpath(e["input"]) for e in m.entries}
        taken = {e["name"] for e in m.entries} | (set(os.listdir(out_dir)) if os.path.isdir(out_dir) else set())
        taken |= {MANIFEST, "logs"}
        for p in inputs:
            if os.path.realpath(p) in known:
                continue
            name = unique_name(recording_name(p), taken)
            taken.add(name)
            m.entries.append(new_entry(name, p))
        return m

    def plan(self, inputs: list, retry_failed: bool = False) -> list:
        """The entries (of these inputs) that this run fits, in input order."""
        want = {os.path.realpath(p) for p in inputs}
        todo = []
        for e in self.entries:
            if os.path.realpath(e["input"]) not in want:
                continue
            if e["state"] == "done" or (e["state"] == "failed" and not retry_failed):
                continue
            todo.append(e)
        return todo


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def flatten_metrics(m, prefix: str = "", depth: int = 2) -> dict:
    """The scalar numbers of a metrics.json dict, keys joined by '.', down to ``depth`` levels
    (the per-object and per-bucket tables stay in RUN/metrics.json)."""
    out = {}
    if not isinstance(m, dict):
        return out
    for k, v in m.items():
        key = f"{prefix}{k}"
        if isinstance(v, bool):
            continue
        if isinstance(v, (int, float)):
            out[key] = float(v) if isinstance(v, float) else int(v)
        elif isinstance(v, dict) and depth > 1:
            out.update(flatten_metrics(v, key + ".", depth - 1))
    return out


# ---- one recording, in a worker ------------------------------------------------------------


def checkpoint_step(run_dir: str):
    """The optimiser step stored in RUN/checkpoint.npz, or None when there is none."""
    p = os.path.join(run_dir, "checkpoint.npz")
    if not os.path.exists(p):
        return None
    try:
        with np.load(p, allow_pickle=False) as z:
            return int(json.loads(str(z["state"]))["step"])
    except Exception:  # noqa: BLE001 - an unreadable checkpoint: the fit reports it
        return None


def _is_marked(run_dir: str) -> bool:
    """True when ``run_dir`` holds the marker of the batch that made it."""
    p = os.path.join(run_dir, MARKER)
    if os.path.islink(p) or not os.path.isfile(p):
        return False
    try:
        with open(p) as f:
            doc = json.load(f)
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and doc.get("made_by") == "taichi-flow batch"


def _fit_files(folder: str, depth: int = 1):
    """The entries of ``folder`` that are not a fit's (a run folder's files, a killed write's
    temp file, and in a chunked fit its chunk_NNN/ folders holding only run-folder files)."""
    foreign = []
    for n in sorted(os.listdir(folder)):
        p = os.path.join(folder, n)
        if n.startswith(BOOKKEEPING) or n.startswith(".tmp-"):
            continue
        if n in FILES and not os.path.islink(p) and os.path.isfile(p):
            continue
        if (
            depth
            and re.fullmatch(r"chunk_\d{3,}", n)
            and not os.path.islink(p)
            and os.path.isdir(p)
            and not _fit_files(p, 0)
        ):
            continue
        foreign.append(n)
    return foreign


def claim_run_folder(run_dir: str, name: str) -> str:
    """Lock ``run_dir`` for this worker (made, with the batch's marker, when missing or empty) and,
    when it holds no checkpoint, empty it of an earlier attempt's files. Only a folder the batch
    made (its marker) that holds nothing but a fit's files is emptied; otherwise BatchError says
    what to move. Returns the lock (``locks.release`` it)."""
    if os.path.islink(run_dir):
        raise BatchError(f"{run_dir}: is a symbolic link; a batch writes only inside its own folder")
    if os.path.exists(run_dir) and not os.path.isdir(run_dir):
        raise BatchError(f"{run_dir}: exists and is not a folder")
    lock = locks.acquire(run_dir, f"taichi-flow batch worker for {name}")
    try:
        held = [n for n in os.listdir(run_dir) if not n.startswith(BOOKKEEPING)]
        if not held and not _is_marked(run_dir):
            atomic_write_text(os.path.join(run_dir, MARKER), json.dumps({"made_by": "taichi-flow batch", "name": name}))
        if held and checkpoint_step(run_dir) is None:  # an earlier attempt that left no progress
            if not _is_marked(run_dir):
                raise BatchError(
                    f"{run_dir}: holds no checkpoint to resume and was not made by this batch "
                    f"(no {MARKER} marker); nothing deleted: move it away, then rerun"
                )
            foreign = _fit_files(run_dir)
            if foreign:
                raise BatchError(
                    f"{run_dir}: holds no checkpoint to resume, and files a fit does not write "
                    f"({', '.join(foreign[:3])}{', ...' if len(foreign) > 3 else ''}); nothing deleted: "
                    "move them away, then rerun"
                )
            for n in held:
                p = os.path.join(run_dir, n)
                if os.path.isdir(p) and not os.path.islink(p):
                    shutil.rmtree(p)
                else:
                    os.unlink(p)
    except BaseException:
        locks.release(lock)
        raise
    return lock


def fit_one(task: dict, progress=None) -> dict:
    """Fit one recording (in a worker process): ``taichi-flow fit``'s job (``task["job"]``, a
    ``jobs.FitJob`` of the batch's options without an input) on ``task["input"]`` into
    ``task["run"]``, resuming from its checkpoint when there is one. The worker holds the run
    folder's lock throughout (``claim_run_folder``).

    task: name, input, run, job, fit_options, threads (Taichi CPU threads, or None), pin (bool),
    log (a file that takes this process's stdout/stderr during the fit, or None), worker_file
    (a JSON file to write {pid, host} to when the fit starts, or None), quiet.
    progress: optional callable(step) called after optimiser steps.
    Returns {"state": "done"|"failed", "error", "seconds", "steps", "stop_reason",
    "resumed_from_step", "metrics", "host", "worker_pid"}; never raises for a bad recording.
    """
    if task.get("threads"):
        os.environ["TAICHI_FLOW_THREADS"] = str(int(task["threads"]))
    if not task.get("pin", True):
        os.environ["TAICHI_FLOW_PIN"] = "0"
    t0 = time.perf_counter()
    res = {
        "state": "failed",
        "error": None,
        "seconds": None,
        "steps": None,
        "stop_reason": None,
        "resumed_from_step": None,
        "metrics": None,
        "host": socket.gethostname(),
        "worker_pid": os.getpid(),
    }
    saved = _redirect_output(task.get("log"))
    lock = None
    try:
        run_dir = task["run"]
        try:
            lock = claim_run_folder(run_dir, task["name"])
        except (BatchError, locks.LockedError, OSError) as e:
            res["error"] = f"{run_dir}: {e.strerror or e}" if isinstance(e, OSError) else _one_line(e)
            print(f"taichi-flow: error: {res['error']}", file=sys.stderr)
            return res
        step = checkpoint_step(run_dir)
        res["resumed_from_step"] = step
        if task.get("worker_file"):
            atomic_write_text(
                task["worker_file"], json.dumps({"pid": os.getpid(), "host": res["host"], "resumed_from_step": step})
            )
        from taichi_flow.app.jobs import for_recording

        job = for_recording(task["job"], task["input"], run_dir, resume=step is not None, quiet=task.get("quiet", True))

        def report(s, field, info):  # the fit loop's callback: progress only, never stops the fit
            progress(s)
            return False

        cb = report if progress is not None else None
        try:
            fr = job.run(cb)
        except user_errors() as e:
            res["error"] = _one_line(e)
            print(f"taichi-flow: error: {res['error']}", file=sys.stderr)
        except Exception as e:  # noqa: BLE001 - a bug in one recording must not stop the batch
            res["error"] = f"{type(e).__name__}: {_one_line(e)} (traceback in the log)"
            traceback.print_exc()
        else:
            res.update(state="done", steps=int(fr.steps), stop_reason=fr.stop_reason)
            mp = os.path.join(run_dir, "metrics.json")
            if os.path.exists(mp):
                try:
                    res["metrics"] = flatten_metrics(json.load(open(mp)))
                except (OSError, ValueError):
                    pass
    finally:
        if lock is not None:
            locks.release(lock)
        res["seconds"] = time.perf_counter() - t0
        _restore_output(saved)
    return res


def _one_line(e) -> str:
    s = str(e).strip().splitlines()
    return s[0] if s else type(e).__name__


def _redirect_output(log_path):
    if not log_path:
        return None
    sys.stdout.flush()
    sys.stderr.flush()
    os.makedirs(os.path.dirname(log_path), exist_ok=True)
    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    saved = (os.dup(1), os.dup(2))
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    return saved


def _restore_output(saved):
    if saved is None:
        return
    sys.stdout.flush()
    sys.stderr.flush()
    os.dup2(saved[0], 1)
    os.dup2(saved[1], 2)
    os.close(saved[0])
    os.close(saved[1])


def make_task(m: Manifest, e: dict, job, *, threads=None, pin=True) -> dict:
    logs = os.path.join(m.dir, "logs")
    return {
        "name": e["name"],
        "input": e["input"],
        "run": m.run_dir(e),
        "job": job,
        "fit_options": m.doc["fit_options"],
        "threads": threads,
        "pin": pin,
        "quiet": True,
        "log": os.path.join(logs, e["name"] + ".log"),
        "worker_file": os.path.join(logs, e["name"] + ".worker.json"),
    }


def _start(m: Manifest, e: dict, pid=None, host=None):
    e.update(
        state="running",
        error=None,
        attempts=int(e.get("attempts", 0)) + 1,
        worker_pid=pid,
        host=host or socket.gethostname(),
    )
    m.save()


def _finish(m: Manifest, e: dict, res: dict):
    e.update(
        {
            k: res.get(k)
            for k in (
                "state",
                "error",
                "seconds",
                "steps",
                "stop_reason",
                "resumed_from_step",
                "metrics",
                "host",
                "worker_pid",
            )
        }
    )
    m.save()


# ---- the local engine ----------------------------------------------------------------------


def die_with_parent(parent_pid: int) -> None:
    """Make this process die (SIGKILL) when ``parent_pid``, its parent, dies: Linux's
    ``prctl(PR_SET_PDEATHSIG)``, elsewhere a thread that polls the parent."""
    import signal

    if sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            if libc.prctl(1, int(signal.SIGKILL), 0, 0, 0) == 0:  # 1 = PR_SET_PDEATHSIG
                if os.getppid() != parent_pid:  # it died before the prctl
                    os._exit(1)
                return
        except (OSError, AttributeError):
            pass
    import threading

    def watch():
        while os.getppid() == parent_pid:
            time.sleep(0.5)
        os.kill(os.getpid(), signal.SIGKILL)

    threading.Thread(target=watch, name="taichi-flow-parent-watch", daemon=True).start()


def _local_child(task, cpus, queue):
    """Entry point of a local worker process (spawned): die with the driver, pin to its cores,
    fit, write the result."""
    die_with_parent(task["driver_pid"])
    if cpus and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, cpus)
        except OSError:
            pass
    last = [0.0]

    def progress(step):
        now = time.monotonic()
        if now - last[0] > 0.25:
            last[0] = now
            try:
                queue.put_nowait((task["name"], step))
            except Exception:  # noqa: BLE001 - progress is best effort
                pass

    res = fit_one(task, progress=progress)
    atomic_write_text(task["result_file"], json.dumps(res, default=_json_default))


def _signal_name(code: int) -> str:
    import signal

    try:
        return signal.Signals(code).name
    except ValueError:
        return f"signal {code}"


def run_local(m: Manifest, todo: list, job, *, workers: int = 1, threads: int | None = None, bars=None) -> None:
    """Fit ``todo`` entries (each ``job`` on its recording) in ``workers`` spawned processes;
    each gets a disjoint set of this process's CPU cores (``threads`` of them, default cores //
    workers) and as many Taichi threads. Entries are updated in ``m`` (and saved) as workers start and end."""
    import multiprocessing as mp
    import queue as _queue

    if workers < 1:
        raise BatchError(f"--workers must be >= 1, got {workers}")
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = list(range(os.cpu_count() or 1))
    per = threads or max(1, len(cpus) // workers)
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    pending = list(todo)
    running = {}  # slot -> (process, entry, task)
    os.makedirs(os.path.join(m.dir, "logs"), exist_ok=True)
    try:
        while pending or running:
            for slot in range(workers):
                if slot in running or not pending:
                    continue
                e = pending.pop(0)
                task = make_task(m, e, job, threads=per)
                task["driver_pid"] = os.getpid()
                task["result_file"] = os.path.join(m.dir, "logs", e["name"] + ".result.json")
                for f in (task["result_file"], task["worker_file"]):  # an earlier attempt's
                    if os.path.exists(f):
                        os.unlink(f)
                mine = set(cpus[(slot * per) % len(cpus) :][:per]) if len(cpus) >= workers * per else None
                p = ctx.Process(
                    target=_local_child, args=(task, mine, q), name=f"taichi-flow-{e['name']}", daemon=False
                )
                p.start()
                _start(m, e, pid=p.pid)
                if bars:
                    bars.start(e["name"], m.doc["fit_options"].get("max_steps"))
                running[slot] = (p, e, task)
            try:
                name, step = q.get(timeout=0.2)
                if bars:
                    bars.step(name, step)
            except _queue.Empty:
                pass
            for slot, (p, e, task) in list(running.items()):
                if p.is_alive():
                    continue
                p.join()
                res = None
                if os.path.exists(task["result_file"]):
                    try:
                        res = json.load(open(task["result_file"]))
                    except (OSError, ValueError):
                        res = None
                if res is None:
                    code = p.exitcode
                    try:  # the step the dead worker resumed from, as it wrote when it started
                        with open(task["worker_file"]) as f:
                            resumed = json.load(f).get("resumed_from_step")
                    except (OSError, ValueError, AttributeError):
                        resumed = None
                    why = (
                        f"killed by {_signal_name(-code)}"
                        if code is not None and code < 0
                        else f"exited with code {code}"
                    )
                    res = {
                        "state": "failed",
                        "error": f"the worker process {p.pid} {why}; --retry-failed resumes it from its checkpoint",
                        "seconds": None,
                        "steps": None,
                        "stop_reason": None,
                        "resumed_from_step": resumed,
                        "metrics": None,
                        "host": e.get("host"),
                        "worker_pid": p.pid,
                    }
                _finish(m, e, res)
                if bars:
                    bars.done(e["name"], res["state"])
                del running[slot]
    except BaseException:
        # interrupted: stop the workers; their entries stay "running" and resume next time
        for p, e, _ in running.values():
            if p.is_alive():
                p.terminate()
        for p, e, _ in running.values():
            p.join(5)
        m.save()
        raise


# ---- the Ray engine ------------------------------------------------------------------------

RAY_INSTALL = "pip install 'taichi-flow[ray]'"


def import_ray():
    try:
        import ray
    except ImportError:
        raise BatchError(f"--engine ray needs Ray, which is not installed: {RAY_INSTALL}") from None
    return ray


def _ray_fit(task):
    return fit_one(task)


RAY_CONNECT_SECONDS = 15.0  # a cluster that does not answer in this time is an error, not a hang
_RAY_PROBE = """import sys
import ray
try:
    ray.init(address=sys.argv[1] or None, log_to_driver=False)
except BaseException as e:
    lines = str(e).strip().splitlines()
    print("RAY-PROBE-ERROR " + type(e).__name__ + ": " + (lines[0] if lines else ""), file=sys.stderr)
    sys.exit(3)
ray.shutdown()
"""


def _ray_host_port(address: str):
    """(host, port) of HOST:PORT or ray://HOST:PORT, else BatchError."""
    hp = address[len("ray://") :] if address.startswith("ray://") else address
    host, sep, port = hp.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise BatchError(f"--ray-address {address}: expected HOST:PORT, ray://HOST:PORT, auto or local")
    return host, int(port)


def check_ray_address(address, timeout: float = RAY_CONNECT_SECONDS) -> None:
    """Before ``ray.init`` in this process: that a cluster answers at ``address`` (None with
    ``RAY_ADDRESS`` set, "auto", HOST:PORT, ray://HOST:PORT) within ``timeout`` seconds, tried in a
    child process (a silent address would hang ``ray.init``). BatchError (one line) otherwise.
    None without ``RAY_ADDRESS`` and "local" start a cluster here: nothing to check."""
    import subprocess

    if address == "local" or (address is None and not os.environ.get("RAY_ADDRESS")):
        return
    what = f"--ray-address {address}" if address is not None else f"RAY_ADDRESS {os.environ['RAY_ADDRESS']}"
    t0 = time.monotonic()
    if address not in (None, "auto"):
        host, port = _ray_host_port(address)
        try:
            socket.create_connection((host, port), timeout=min(5.0, timeout)).close()
        except OSError as e:
            raise BatchError(
                f"{what}: nothing answers at {host}:{port} ({e.strerror or e}); start the cluster "
                "(ray start --head) or leave --ray-address out to use or start one on this machine"
            ) from None
    left = max(1.0, timeout - (time.monotonic() - t0))
    try:
        r = subprocess.run(
            [sys.executable, "-c", _RAY_PROBE, "" if address is None else address],
            capture_output=True,
            text=True,
            timeout=left,
        )
    except subprocess.TimeoutExpired:
        raise BatchError(
            f"{what}: no Ray cluster answered within {timeout:.0f} s; check the address "
            "(ray status on the head node), or leave --ray-address out to use or start one on this "
            "machine"
        ) from None
    if r.returncode != 0:
        why = [ln.split(" ", 1)[1] for ln in r.stderr.splitlines() if ln.startswith("RAY-PROBE-ERROR ")]
        why = why[-1] if why else (r.stderr.strip().splitlines() or [f"exit code {r.returncode}"])[-1]
        raise BatchError(f"{what}: cannot connect to a Ray cluster ({why})")


def connect_ray(address):
    """``ray.init`` for ``address`` (see run_ray) unless Ray is initialised in this process;
    BatchError (one line) when no cluster answers."""
    ray = import_ray()
    if ray.is_initialized():
        return ray
    check_ray_address(address)
    try:
        ray.init(address=None if address == "local" else address, log_to_driver=False)
    except Exception as e:  # noqa: BLE001 - ConnectionError, an authentication or a client error
        raise BatchError(
            f"--ray-address {address}: cannot connect to a Ray cluster ({type(e).__name__}: {_one_line(e)})"
        ) from None
    return ray


def run_ray(
    m: Manifest,
    todo: list,
    job,
    *,
    address: str | None = None,
    num_cpus: float = 1,
    arch: str = "auto",
    max_retries: int = 2,
    threads: int | None = None,
    bars=None,
) -> None:
    """One Ray Core task per entry (``num_cpus`` each, ``num_gpus=1`` when ``arch`` is cuda).
    A task whose worker dies is retried up to ``max_retries`` times and resumes from the run's
    checkpoint. ``address``, Ray's convention: None as ``ray.init()`` (``RAY_ADDRESS``, else a
    cluster running on this machine, else start a local one), "auto" (a running cluster, else an
    error), "local" (start one on this machine), HOST:PORT or ray://HOST:PORT; a cluster that does
    not answer within ``RAY_CONNECT_SECONDS`` is an error. Ignored when Ray is already
    initialised in this process. ``running`` means submitted to the cluster (Ray decides when a
    task starts)."""
    ray = import_ray()
    if not num_cpus > 0:
        raise BatchError(f"--num-cpus must be positive, got {num_cpus}")
    connect_ray(address)
    num_gpus = 1 if arch == "cuda" else 0
    remote = ray.remote(num_cpus=num_cpus, num_gpus=num_gpus, max_retries=max_retries, retry_exceptions=False)(_ray_fit)
    threads = threads or max(1, int(num_cpus))
    refs = {}
    os.makedirs(os.path.join(m.dir, "logs"), exist_ok=True)
    for e in todo:
        task = make_task(m, e, job, threads=threads, pin=False)
        refs[remote.remote(task)] = e
        _start(m, e)
        if bars:
            bars.start(e["name"], None)
    try:
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1, timeout=1.0)
            for r in ready:
                e = refs.pop(r)
                try:
                    res = ray.get(r)
                except Exception as ex:  # noqa: BLE001 - a crashed worker after its retries, a lost node
                    res = {
                        "state": "failed",
                        "error": f"Ray task failed: {type(ex).__name__}: {_one_line(ex)}",
                        "seconds": None,
                        "steps": None,
                        "stop_reason": None,
                        "resumed_from_step": None,
                        "metrics": None,
                        "host": None,
                        "worker_pid": None,
                    }
                _finish(m, e, res)
                if bars:
                    bars.done(e["name"], res["state"])
    except BaseException:
        for r in refs:
            ray.cancel(r, force=True)
        m.save()
        raise


# ---- progress ------------------------------------------------------------------------------


class Bars:
    """One tqdm bar over recordings plus one per running fit (steps)."""

    def __init__(self, total: int, enabled: bool = True):
        self.enabled = enabled
        self.fits = {}
        self.main = None
        if enabled:
            from tqdm import tqdm

            self._tqdm = tqdm
            self.main = tqdm(total=total, unit="rec", desc="batch", dynamic_ncols=True, position=0)
        self.failed = 0

    def start(self, name, total):
        if self.enabled:
            self.fits[name] = self._tqdm(
                total=total, unit="step", desc=name, dynamic_ncols=True, leave=False, position=len(self.fits) + 1
            )

    def step(self, name, step):
        b = self.fits.get(name)
        if b is not None:
            b.update(step - b.n)

    def done(self, name, state):
        self.failed += state == "failed"
        b = self.fits.pop(name, None)
        if b is not None:
            b.close()
        if self.main is not None:
            self.main.update(1)
            self.main.set_postfix(failed=self.failed, refresh=True)

    def close(self):
        for b in self.fits.values():
            b.close()
        if self.main is not None:
            self.main.close()


# ---- the whole batch -----------------------------------------------------------------------


def run_batch(
    inputs,
    out: str,
    fit_options: dict,
    *,
    job,
    engine: str = "local",
    workers: int = 1,
    threads: int | None = None,
    retry_failed: bool = False,
    ray_address: str | None = None,
    num_cpus: float = 1,
    ray_max_retries: int = 2,
    progress: bool = False,
) -> Manifest:
    """Fit every recording of ``inputs`` into ``out`` (see the module docstring): each one the
    ``jobs.FitJob`` ``job`` (``taichi-flow fit``'s options as ``fit_options``, without an input)
    on it. Returns the
    manifest; entries in state "failed" are the recordings that failed. Holds ``out``'s batch
    lock throughout: a second batch on ``out`` is refused (BatchError naming the holder's pid)."""
    if engine not in ("local", "ray"):
        raise BatchError(f"unknown engine {engine!r}; choose local or ray")
    paths = expand_inputs(inputs)
    if engine == "ray":
        import_ray()  # before anything is written
    out = os.path.abspath(out)
    if os.path.lexists(out) and not os.path.isdir(out):
        raise BatchError(f"{out}: exists and is not a folder")
    try:
        lock = locks.acquire(out, "taichi-flow batch", locks.BATCH_LOCK)
    except locks.LockedError:
        raise BatchError(
            f"{out}: another batch is running on this folder "
            f"({locks.describe_holder(locks.holder(out, locks.BATCH_LOCK))}); "
            "wait for it to end or stop it"
        ) from None
    try:
        return _run_batch_locked(
            paths,
            out,
            fit_options,
            job,
            engine=engine,
            workers=workers,
            threads=threads,
            retry_failed=retry_failed,
            ray_address=ray_address,
            num_cpus=num_cpus,
            ray_max_retries=ray_max_retries,
            progress=progress,
        )
    finally:
        locks.release(lock)


def _wait_for_old_workers(m: Manifest, todo: list) -> None:
    """Before any folder is touched: a run folder still locked (a worker of a killed batch that
    has not died yet, a ``fit --resume`` on it) gets ``RELEASE_WAIT`` seconds, then BatchError."""
    for e in todo:
        d = m.run_dir(e)
        if not os.path.isdir(d) or os.path.islink(d):
            continue
        try:
            locks.release(locks.acquire(d, "taichi-flow batch (checking)", wait=RELEASE_WAIT, make=False))
        except locks.LockedError:
            h = locks.describe_holder(locks.holder(d))
            raise BatchError(
                f"{d}: recording {e['name']} ({e['state']}) is still being written by {h}, "
                f"{RELEASE_WAIT:.0f} s after this batch started; nothing was started: wait for it "
                "to end or stop it, then rerun"
            ) from None


def _run_batch_locked(
    paths,
    out,
    fit_options,
    job,
    *,
    engine,
    workers,
    threads,
    retry_failed,
    ray_address,
    num_cpus,
    ray_max_retries,
    progress,
) -> Manifest:
    if engine == "ray":
        connect_ray(ray_address)  # before the manifest is written
    m = Manifest.open(out, paths, fit_options)
    os.makedirs(m.dir, exist_ok=True)
    todo = m.plan(paths, retry_failed=retry_failed)
    _wait_for_old_workers(m, todo)
    for e in todo:
        if e["state"] == "failed":
            e["state"] = "pending"
    m.save()
    bars = Bars(len(todo), enabled=progress)
    old_term = _sigterm_as_interrupt()
    try:
        if engine == "local":
            run_local(m, todo, job, workers=workers, threads=threads, bars=bars)
        else:
            run_ray(
                m,
                todo,
                job,
                address=ray_address,
                num_cpus=num_cpus,
                arch=fit_options.get("arch", "auto"),
                max_retries=ray_max_retries,
                threads=threads,
                bars=bars,
            )
    finally:
        bars.close()
        if old_term is not None:
            import signal

            signal.signal(signal.SIGTERM, old_term)
    return m


def _sigterm_as_interrupt():
    """In the main thread, make SIGTERM raise KeyboardInterrupt so the driver stops its workers
    and saves the manifest (their entries stay "running" and resume on the next run)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum, frame):
        raise KeyboardInterrupt

    return signal.signal(signal.SIGTERM, handler)


# ---- the table printed at the end of a batch ----------------------------------------------------
SCORE_KEYS = (("flow.epe_dynamic", "dynamic EPE"), ("flow.epe", "EPE"))  # metrics.json, metres


def format_table(m) -> str:
    """The batch's recordings as a table (name, state, seconds, steps, stop, score), read from
    the manifest (a Manifest or batch.json's dict). Score: the dynamic EPE in mm when the
    recording has ground truth with movers, else the EPE, else "-"."""
    entries = m.entries if hasattr(m, "entries") else (m or {}).get("recordings", [])
    rows = [("recording", "state", "seconds", "steps", "stop", "score")]
    for e in entries:
        met = e.get("metrics") or {}
        score = next(
            (
                f"{name} {met[k] * 1000:.2f} mm"
                for k, name in SCORE_KEYS
                if isinstance(met.get(k), (int, float)) and np.isfinite(met[k])
            ),
            "-",
        )
        sec = e.get("seconds")
        rows.append(
            (
                str(e.get("name")),
                str(e.get("state")),
                "-" if sec is None else f"{float(sec):.1f}",
                "-" if e.get("steps") is None else str(e["steps"]),
                str(e.get("stop_reason") or "-"),
                score,
            )
        )
    w = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    right = (False, False, True, True, False, False)
    fmt = lambda r: "  ".join(c.rjust(w[i]) if right[i] else c.ljust(w[i]) for i, c in enumerate(r)).rstrip()
    return "\n".join([fmt(rows[0]), "  ".join("-" * x for x in w)] + [fmt(r) for r in rows[1:]])
