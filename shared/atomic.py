"""Atomic file replacement for state that must survive a crash (counters, tracker checkpoints).

The data goes to a temporary file in the same folder, is flushed to disk, then renamed over the target, so a reader
(or the next start) sees either the old file or the new one, never a torn write.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import shutil
import tempfile
import threading
import time
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

LOG = logging.getLogger(__name__)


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


SAVEZ_LEVEL = 1
"""zlib level of :func:`atomic_savez`. A QT128's voxel background (334 x 334 x 22 float16 averages and its bits)
compresses in 9.6 ms of CPU to 76 KB at level 1, against 29 ms and 51 KB at numpy's default (6); its range image in
4.3 ms (103 KB) against 21 ms (79 KB). The files stay small, and the writer's CPU comes off the frame loops'."""


def atomic_savez(path: Path | str, **arrays: Any) -> None:
    """Write numpy arrays as a compressed ``.npz`` (a zip of ``.npy`` members, as ``numpy.savez_compressed`` writes,
    read back by ``numpy.load``) to ``path`` atomically (see :func:`atomic_write_bytes`), at :data:`SAVEZ_LEVEL`.

    Raises:
        OSError: when the folder cannot be written.
    """
    import numpy as np  # here, so the module stays importable for its byte writers without numpy loaded

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED, compresslevel=SAVEZ_LEVEL) as zf:
        for name, value in arrays.items():
            with zf.open(f"{name}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)
    atomic_write_bytes(path, buf.getvalue())


WRITER_NICE = 10
"""How much lower the state writer thread's scheduling priority is than the process's (Linux sets it per thread):
its compression runs outside the interpreter lock, on a core of its own when one is free, and yields the core to
the frame loops when none is."""


class StateWriter:
    """Writes ``.npz`` states (:func:`atomic_savez`) on a thread of its own, so a frame loop that saves a learned
    state does not wait for the compression and the disk: a QT128's voxel background costs about 40 ms of CPU to
    compress plus an fsync, a frame about 10 ms. The newest state per path wins (one submitted while an older one of
    the same path still waits replaces it). :meth:`flush` waits until everything submitted is on disk. A failed
    write is logged and counted in ``failures``; the next save of that path tries again.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._pending: dict[str, dict[str, Any]] = {}
        self._busy = False
        self._thread: threading.Thread | None = None
        self.writes = 0
        """States written so far."""
        self.failures = 0
        """Writes that failed so far."""

    def submit(self, path: Path | str, **arrays: Any) -> None:
        """Queue a state for ``path``; the caller must not change the arrays afterwards (pass copies)."""
        with self._cond:
            self._pending[str(path)] = arrays
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(target=self._run, name="state-writer", daemon=True)
                self._thread.start()
            self._cond.notify_all()

    def flush(self, timeout_s: float | None = None) -> bool:
        """Wait until every state submitted so far is written (or failed); False when ``timeout_s`` ran out."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._cond:
            while self._pending or self._busy:
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return False
                self._cond.wait(remaining)
        return True

    def _run(self) -> None:
        with contextlib.suppress(AttributeError, OSError):  # not Linux, or not allowed: the default priority
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), os.getpriority(os.PRIO_PROCESS, 0) + WRITER_NICE)
        while True:
            with self._cond:
                while not self._pending:
                    self._cond.wait()
                path = next(iter(self._pending))
                arrays = self._pending.pop(path)
                self._busy = True
            try:
                atomic_savez(path, **arrays)
                self.writes += 1
            except Exception as exc:  # a full or read-only disk must not stop the caller's loop
                self.failures += 1
                LOG.error("state %s not written: %s", path, exc)
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()


STATE_WRITER = StateWriter()
"""The process's writer of learned states (one thread for every sensor's background)."""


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
