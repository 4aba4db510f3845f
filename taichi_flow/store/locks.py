"""Advisory ``fcntl.flock`` locks on folders, so that two processes never write one run folder or
one batch folder at once. Taichi-free (the batch driver imports it).

A lock is a file inside the folder (``RUN/.taichi-flow.lock``, ``OUT/.taichi-flow-batch.lock``)
holding ``{"pid", "host", "what"}`` of its holder; the kernel drops the lock when the holder
exits or is killed, so a stale file locks nothing. The holder removes the file when it lets go;
a process that locked a file that was removed meanwhile locks again.

Within one process a lock is re-entrant: a batch worker holds its run folder's lock and the
``fit`` it calls takes it again.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import socket
import time
from contextlib import contextmanager

from taichi_flow.errors import UserError

RUN_LOCK = ".taichi-flow.lock"
BATCH_LOCK = ".taichi-flow-batch.lock"


class LockedError(UserError, ValueError):
    """The folder is locked by another process (the message names the folder and the holder)."""


_held = {}  # realpath of the lock file -> [fd (None: not lockable), depth, created folder or None]
UNLOCKABLE = (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EINVAL)  # a file system without flock


def holder(folder: str, name: str = RUN_LOCK) -> dict | None:
    """The holder {pid, host, what} of ``folder``'s lock when another process holds it, else None."""
    path = os.path.join(folder, name)
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _read(fd) or {"pid": None, "host": None, "what": None}
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def _read(fd) -> dict | None:
    try:
        doc = json.loads(os.pread(fd, 4096, 0).decode() or "null")
        return doc if isinstance(doc, dict) else None
    except (OSError, ValueError, UnicodeDecodeError):
        return None


def describe_holder(h: dict | None) -> str:
    if not h or h.get("pid") is None:
        return "another process"
    host = h.get("host")
    on = f" on {host}" if host and host != socket.gethostname() else ""
    what = f" ({h['what']})" if h.get("what") else ""
    return f"process {h['pid']}{on}{what}"


def acquire(folder: str, what: str, name: str = RUN_LOCK, *, wait: float = 0.0, make: bool = True) -> str:
    """Lock ``folder`` (made when missing and ``make``) for this process; returns the lock file's
    path. Raises LockedError naming the folder and the holder's pid when another process holds
    it after ``wait`` seconds. Re-entrant within a process (release as often as acquired)."""
    folder = os.path.abspath(folder)
    created = None
    if not os.path.isdir(folder):
        if not make:
            raise LockedError(f"{folder}: no such folder")
        top = folder
        while not os.path.exists(os.path.dirname(top)):
            top = os.path.dirname(top)
        os.makedirs(folder, exist_ok=True)
        created = top
    path = os.path.join(folder, name)
    key = os.path.realpath(path)
    if key in _held:
        _held[key][1] += 1
        return path
    deadline = time.monotonic() + max(wait, 0.3)  # not refused for another process's momentary probe
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            h = _read(fd)
            os.close(fd)
            if time.monotonic() < deadline:
                time.sleep(0.1)
                continue
            _undo(created, folder)
            raise LockedError(
                f"{folder}: in use by {describe_holder(h)}; wait for it to end or stop it (its lock: {path})"
            ) from None
        except OSError as e:
            os.close(fd)
            if e.errno not in UNLOCKABLE:
                raise
            import warnings

            warnings.warn(
                f"{folder}: its file system does not support locks ({e.strerror}); writing it unlocked "
                "(make sure no other process writes it)",
                stacklevel=2,
            )
            _held[key] = [None, 1, created]
            return path
        except BaseException:
            os.close(fd)
            raise
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if not same:  # the previous holder removed the file between our open and our lock
            os.close(fd)
            continue
        break
    doc = json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "what": what}).encode()
    os.ftruncate(fd, 0)
    os.pwrite(fd, doc, 0)
    _held[key] = [fd, 1, created]
    return path


def release(path: str) -> None:
    """Let go of a lock ``acquire`` returned (the last release removes the file, and the folders
    ``acquire`` made when they are still empty)."""
    key = os.path.realpath(path)
    ent = _held.get(key)
    if ent is None:
        return
    ent[1] -= 1
    if ent[1] > 0:
        return
    del _held[key]
    fd, _, created = ent
    try:
        os.unlink(path)  # while still locked: a waiting process sees another inode and retries
    except OSError:
        pass
    if fd is not None:
        os.close(fd)
    _undo(created, os.path.dirname(path))


def _undo(created, folder):
    """Remove the empty folders that acquire made: ``folder`` and its parents up to ``created``."""
    if created is None:
        return
    d = folder
    while True:
        try:
            os.rmdir(d)
        except OSError:
            return
        if os.path.abspath(d) == os.path.abspath(created):
            return
        d = os.path.dirname(d)


def is_held_here(folder: str, name: str = RUN_LOCK) -> bool:
    return os.path.realpath(os.path.join(folder, name)) in _held


@contextmanager
def locked(folder: str, what: str, name: str = RUN_LOCK, *, wait: float = 0.0, make: bool = True):
    """``with locked(RUN, "fit"):`` holds ``RUN``'s lock for the block (see ``acquire``)."""
    path = acquire(folder, what, name, wait=wait, make=make)
    try:
        yield path
    finally:
        release(path)
