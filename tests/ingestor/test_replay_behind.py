"""A paced replay that falls behind real time skips records to catch up, counted; it never bursts its backlog."""

from __future__ import annotations

import time
from pathlib import Path

from services.ingestor.replay_clock import ReplayClock
from services.ingestor.sources import replay_pcap

QT128 = Path(__file__).resolve().parents[1] / "fixtures" / "hesai" / "qt128" / "qt128_dual_2scans.pcap"


def _stalled_clock(behind_s: float) -> ReplayClock:
    """A replay clock whose pass started ``behind_s`` ago: every record is already that late."""
    return ReplayClock(1.0, monotonic_ns=lambda: time.monotonic_ns() - int(behind_s * 1e9))


def test_records_more_than_the_bound_behind_are_skipped_and_counted() -> None:
    skipped: list[int] = []
    got = list(replay_pcap(QT128, clock=_stalled_clock(5.0), max_behind_s=1.0, on_skip=lambda: skipped.append(1)))
    everything = list(replay_pcap(QT128, speed=0.0))
    assert got == [] and len(skipped) == len(everything) > 0


def test_without_a_bound_a_late_replay_bursts_every_record() -> None:
    skipped: list[int] = []
    got = list(replay_pcap(QT128, clock=_stalled_clock(5.0), on_skip=lambda: skipped.append(1)))
    assert len(got) == len(list(replay_pcap(QT128, speed=0.0))) and skipped == []


def test_an_on_time_replay_skips_nothing() -> None:
    skipped: list[int] = []
    got = list(replay_pcap(QT128, speed=1.0, max_behind_s=30.0, on_skip=lambda: skipped.append(1)))
    assert len(got) == len(list(replay_pcap(QT128, speed=0.0))) and skipped == []
