"""Atomic file writing: readers never see a half-written file.

Every output of capture and taichi_flow goes through ``atomic_write``: the content is written
to a temp file in the target's folder, given the mode a plain ``open()`` would give it, and
renamed onto the target; a failure (or a kill) leaves the target as it was and no temp file.
"""

from __future__ import annotations

import os
import tempfile

import numpy as np


def default_mode(path: str, directory: bool = False) -> None:
    """Give a temp file (mkstemp: 0600) the mode a plain open() would have (0666 & ~umask)."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(path, (0o777 if directory else 0o666) & ~umask)


def atomic_write(path: str, write, suffix: str = "") -> None:
    """Write a file through ``write(tmp_path)`` into a temp file in the same folder, then rename
    it onto ``path``: readers never see a half-written file, and a failure leaves none behind.
    ``suffix`` keeps the extension for writers that choose the format by it (Open3D)."""
    path = os.fspath(path)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=suffix, dir=d)
    os.close(fd)
    try:
        write(tmp)
        default_mode(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_savez(path: str, arrays: dict) -> None:
    """np.savez, atomically (``atomic_write``)."""

    def write(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)

    atomic_write(path, write, ".npz")


def atomic_write_text(path: str, text: str) -> None:
    """A text file, atomically (``atomic_write``)."""

    def write(tmp):
        with open(tmp, "w") as f:
            f.write(text)

    atomic_write(path, write)


def atomic_write_png(path: str, rgb: np.ndarray) -> None:
    """An (H, W, 3) uint8 RGB image as a PNG, atomically (``atomic_write``)."""
    import cv2

    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError(f"{path}: could not encode the image as PNG")

    def write(tmp):
        with open(tmp, "wb") as f:
            f.write(buf.tobytes())

    atomic_write(path, write, suffix=".png")
