"""The ingest process keeps freed memory: fresh frame-sized arrays stop page-faulting once the heap holds them."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from services.ingestor.memory import keep_freed_memory
from tests.conftest import REPO_ROOT

_FAULTS = """
import json, resource, sys
import numpy as np
from services.ingestor.memory import keep_freed_memory
kept = keep_freed_memory({})
for _ in range(3):  # warm up: the heap grows to hold the arrays
    a = np.ones(1 << 20); b = np.ones(1 << 19); del a, b
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(20):  # an 8 MB and a 4 MB array, written and freed, as a batch's and a frame's arrays are
    a = np.ones(1 << 20); b = np.ones(1 << 19); del a, b
print(json.dumps([kept, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before]))
"""


def test_a_threshold_set_in_the_environment_wins() -> None:
    assert keep_freed_memory({"MALLOC_MMAP_THRESHOLD_": "131072"}) is False
    assert keep_freed_memory({"MALLOC_TRIM_THRESHOLD_": "0"}) is False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_arrays_are_reused_without_page_faults() -> None:
    out = subprocess.run(
        [sys.executable, "-c", _FAULTS], capture_output=True, text=True, timeout=60, cwd=REPO_ROOT, check=True
    )
    kept, faults = json.loads(out.stdout.strip().splitlines()[-1])
    assert kept is True
    # 20 rounds of 12 MB would fault about 60,000 pages in if each array were mapped afresh
    assert faults < 1000, faults
