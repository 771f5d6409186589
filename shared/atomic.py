"""Atomic file replacement for state that must survive a crash (counters, tracker checkpoints).

The data goes to a temporary file in the same folder, is flushed to disk, then renamed over the target, so a reader
(or the next start) sees either the old file or the new one, never a torn write.
"""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any


def atomic_write_bytes(path: Path | str, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temporary file, fsync, rename, fsync of the folder).

    Raises:
        OSError: when the folder cannot be written.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp_name, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp_name)
        raise
    with contextlib.suppress(OSError):  # not every file system lets a folder be fsynced
        dir_fd = os.open(target.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


def atomic_savez(path: Path | str, **arrays: Any) -> None:
    """Write numpy arrays as a compressed ``.npz`` to ``path`` atomically (see :func:`atomic_write_bytes`).

    Raises:
        OSError: when the folder cannot be written.
    """
    import numpy as np  # here, so the module stays importable for its byte writers without numpy loaded

    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def build_dir_atomically(target: Path, build: Callable[[Path], object]) -> Path:
    """Build a folder with ``build(tmp)`` in a temporary sibling, then move it to ``target`` in one rename.

    A reader never sees a half-built ``target`` (an interrupted build leaves only the temporary folder, which is
    removed); an existing ``target`` is replaced. Returns ``target``.
    """
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}-", dir=target.parent))
    try:
        build(tmp)
        if target.exists():
            shutil.rmtree(target)
        tmp.rename(target)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return target
