"""Sizing a site's detector pool from the CPU one live sensor costs (``--workers auto``).

Each detector worker is one process running one detection at a time with single-threaded math (the thread pools
of every service process are capped at one thread, see ``services.cli``), so a worker uses at most one core and
the pool needs ``ceil(sensors * cores_per_sensor)`` workers, never more than the cores this process may run on
(``os.sched_getaffinity``): more workers than cores only take turns on them.

The per-sensor costs are measured with ``benchmarks/capacity.py`` (CPU of the detector processes over the window
divided by the sensors, a QT128 dual-return simulated office sensor at 10 Hz; docs/capacity.md).
"""

from __future__ import annotations

import math
import os

#: Detector CPU per live QT128 sensor at 10 Hz, cores, by backend: geometric 15-18 ms a frame (docs/detector.md),
#: pillars 122 ms a frame in benchmarks/capacity.py --backend pillars (docs/capacity.md), geometric+pointnet 1.68
#: times the geometric backend's CPU on the same KITTI frames (benchmarks/pillars_kitti.py --speed).
DETECT_CORES_PER_SENSOR: dict[str, float] = {"geometric": 0.18, "pillars": 1.2, "geometric+pointnet": 0.3}
#: Used for a backend the table does not list.
DEFAULT_CORES_PER_SENSOR = 1.2


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity, which containers and ``taskset`` narrow)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # no affinity API on this platform
        return max(1, os.cpu_count() or 1)


def auto_workers(sensors: int, backend: str = "geometric", cores: int | None = None) -> int:
    """Detector workers for ``sensors`` live sensors: their measured cost over one core each, within the cores.

    Args:
        sensors: live sensors of the site (at 10 Hz).
        backend: detector backend name (its cost per sensor from :data:`DETECT_CORES_PER_SENSOR`).
        cores: cores available; None reads the affinity of this process.

    Raises:
        ValueError: a negative sensor count.
    """
    if sensors < 0:
        raise ValueError(f"sensors must be >= 0, got {sensors}")
    limit = available_cores() if cores is None else max(1, cores)
    need = sensors * DETECT_CORES_PER_SENSOR.get(backend, DEFAULT_CORES_PER_SENSOR)
    return max(1, min(limit, math.ceil(need - 1e-9)))
