"""Sensor ownership by rendezvous (highest random weight) hashing over the live workers.

Every worker computes the same assignment from the same set of live workers, with no coordination: a sensor goes to
the worker with the highest ``hash(worker, sensor)``. When a worker leaves, only its sensors move (each to the
worker that ranks second for it); when one joins, it takes about ``1 / N`` of the sensors from the others.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable


def weight(worker: str, sensor: str) -> int:
    """The rendezvous weight of a (worker, sensor) pair: 64 bits of BLAKE2b, stable across processes."""
    digest = hashlib.blake2b(f"{worker}\x00{sensor}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big")


def owner(sensor: str, workers: Iterable[str]) -> str | None:
    """The worker that owns ``sensor`` (ties broken by name), or None when there is no worker."""
    best: tuple[int, str] | None = None
    for w in workers:
        key = (weight(w, sensor), w)
        if best is None or key > best:
            best = key
    return None if best is None else best[1]


def assignment(sensors: Iterable[str], workers: Iterable[str]) -> dict[str, str | None]:
    """Owner of every sensor."""
    ws = sorted(set(workers))
    return {s: owner(s, ws) for s in sensors}


def owned_by(worker: str, sensors: Iterable[str], workers: Iterable[str]) -> set[str]:
    """The sensors ``worker`` owns among ``workers`` (``worker`` itself is always counted as live)."""
    ws = set(workers) | {worker}
    return {s for s, w in assignment(sensors, ws).items() if w == worker}
