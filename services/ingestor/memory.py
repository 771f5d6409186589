"""The ingest process keeps the memory it frees (glibc), so each batch's and frame's arrays reuse mapped pages.

The decoder and the frame cut allocate fresh arrays of hundreds of kilobytes to megabytes for every batch and frame.
With glibc's defaults such blocks are mapped for each allocation and unmapped at each free (or the heap top is
trimmed back), so every new array page-faults its pages in again: about 1,400 minor faults and 1.4 ms of kernel time
per 1,800 QT128 packets, an eighth of the pipeline's CPU (docs/ingestor.md). Raising the mmap and trim thresholds
keeps those blocks in the heap, as the container image does with ``MALLOC_MMAP_THRESHOLD_`` and
``MALLOC_TRIM_THRESHOLD_``; :func:`keep_freed_memory` does it from inside the process, so an ingest started any other
way (a shell, the demo, the capacity benchmark) gets it too. The cost is memory: up to
:data:`TRIM_THRESHOLD_BYTES` of freed heap is kept instead of returned to the system.
"""

from __future__ import annotations

import ctypes
import os
import sys
from collections.abc import Mapping

#: glibc ``mallopt`` parameters (malloc.h).
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
#: Blocks below this come from the heap, not their own mapping (the container image's value), bytes.
MMAP_THRESHOLD_BYTES = 64 << 20
#: Free memory at the top of the heap kept before it is returned to the system (the container image's value), bytes.
TRIM_THRESHOLD_BYTES = 256 << 20
#: The environment variables with which a user (or the image) already chose these thresholds.
MALLOC_ENV = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")


def keep_freed_memory(env: Mapping[str, str] = os.environ) -> bool:
    """Raise glibc's mmap and trim thresholds for this process; True when set.

    Does nothing (False) outside Linux, without a C library that has ``mallopt``, or when either threshold was set
    in the environment (the user's or the image's choice wins).
    """
    if not sys.platform.startswith("linux") or any(env.get(name) for name in MALLOC_ENV):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    # mallopt returns 1 on success, 0 on error
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(
        mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)
    )
