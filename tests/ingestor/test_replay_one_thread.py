"""Several pcap sensors replayed by one thread: every record of each in order, none early, one failing alone."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from services.ingestor.replay_clock import ReplayClock
from services.ingestor.service import IngestService, IngestServiceConfig, replay_thread_count
from services.ingestor.sources import DatagramBurst, PcapReplay, replay_pcap_merged
from shared.codec import decode
from shared.config import MetricsConfig, PcapSource, SensorConfig, SiteConfig
from shared.hesai.pcap import read_udp_payloads
from shared.messages import HealthStatus, PointFrame
from shared.transport_memory import MemoryBus, MemoryTransport

QT128 = Path(__file__).resolve().parents[1] / "fixtures" / "hesai" / "qt128" / "qt128_dual_2scans.pcap"


def _events(replays: list[PcapReplay]) -> list[tuple[int, DatagramBurst | None, Exception | None, int]]:
    return [(k, b, e, time.monotonic_ns()) for k, b, e in replay_pcap_merged(replays)]


def test_merged_replays_hand_out_every_record_of_each_once_in_order() -> None:
    payloads, _ = read_udp_payloads(QT128)
    replays = [PcapReplay(QT128, speed=0.0, loop=True, max_loops=2, max_burst=100), PcapReplay(QT128, speed=0.0)]
    events = _events(replays)
    for k, loops in ((0, 2), (1, 1)):
        mine = [(b, e) for j, b, e, _ in events if j == k]
        assert mine[-1] == (None, None)  # the end, once, last
        bursts = [b for b, _ in mine[:-1]]
        assert all(b is not None for b in bursts) and len(bursts) == len(mine) - 1
        assert [p for b in bursts if b is not None for p in b.payloads] == payloads * loops
        assert sum(b.end_of_pass for b in bursts if b is not None) == loops
    first_end = min(i for i, (_, b, _, _) in enumerate(events) if b is None)
    assert {k for k, _, _, _ in events[:first_end]} == {0, 1}  # interleaved, not one after the other
    with pytest.raises(ValueError, match="max_burst"):
        PcapReplay(QT128, max_burst=0)


def test_merged_paced_bursts_are_never_early() -> None:
    clock = ReplayClock(2.0)
    replays = [PcapReplay(QT128, clock=clock), PcapReplay(QT128, clock=clock)]
    events = _events(replays)
    _, stamps = read_udp_payloads(QT128)
    due = clock.due_many(0, stamps)  # the pass already started: the dues the replays used
    assert due is not None
    for k in (0, 1):
        i = 0
        for j, b, _, at in events:
            if j == k and b is not None:
                assert max(due[i : i + len(b.payloads)]) <= at
                i += len(b.payloads)
        assert i == len(stamps)
    assert sum(b is not None for _, b, _, _ in events) < 800  # bursts, not one wake-up per datagram


def test_a_replay_that_cannot_be_read_ends_alone(tmp_path: Path) -> None:
    payloads, _ = read_udp_payloads(QT128)
    events = _events([PcapReplay(tmp_path / "gone.pcap", speed=0.0), PcapReplay(QT128, speed=0.0)])
    bad = [(b, e) for k, b, e, _ in events if k == 0]
    assert len(bad) == 1 and bad[0][0] is None and isinstance(bad[0][1], OSError)
    assert [p for k, b, _, _ in events if k == 1 and b is not None for p in b.payloads] == payloads


def _run_service(mode: str | int, break_sensor: str | None = None) -> tuple[IngestService, dict[str, list[PointFrame]]]:
    sensors = [
        SensorConfig(id=sid, model="qt128", clock="sensor", source=PcapSource(path=QT128, speed=0.0))
        for sid in ("qt-a", "qt-b", "qt-c")
    ]
    site = SiteConfig(site="lab", sensors=sensors)
    cfg = IngestServiceConfig(
        metrics=MetricsConfig(enabled=False), instance="ing", exit_at_end=True, replay_threads=mode
    )
    bus = MemoryBus()
    with MemoryTransport(bus) as sub_t, MemoryTransport(bus) as pub_t:
        subs = {s.id: sub_t.subscribe(f"spb/lab/{s.id}/points", "fifo", 16) for s in sensors}
        service = IngestService(cfg, site, pub_t)
        if break_sensor is not None:
            ing = service.states[break_sensor].ingestor
            assert ing is not None

            def broken(*_args: object) -> list[object]:
                raise RuntimeError("decoder blew up")

            ing.feed_many = broken  # type: ignore[assignment,method-assign]
        runner = threading.Thread(target=service.run)
        runner.start()
        runner.join(timeout=60)
        assert not runner.is_alive()
        got = {sid: [decode(s.payload, PointFrame) for s in sub.drain()] for sid, sub in subs.items()}
        service.close()
    return service, got


def test_one_thread_publishes_the_frames_of_a_thread_each() -> None:
    one, got_one = _run_service("one")
    each, got_each = _run_service("per_sensor")
    assert len(one._threads) == 1 and len(each._threads) == 3
    for sid in ("qt-a", "qt-b", "qt-c"):
        assert [f.seq for f in got_one[sid]] == [f.seq for f in got_each[sid]] == [0, 1, 2]
        for a, b in zip(got_one[sid], got_each[sid], strict=True):
            np.testing.assert_array_equal(a.points, b.points)
        st = one.states[sid]
        assert st.ended and not st.error and st.frames == 3 and st.datagrams == 1800


def test_replayed_sensors_dealt_among_n_threads_publish_the_same_frames() -> None:
    """``replay_threads: 2`` with three sensors: two threads (the first and third sensor on one, the second alone),
    the same frames as a thread each; more threads than sensors is a thread each."""
    two, got_two = _run_service(2)
    _, got_each = _run_service("per_sensor")
    assert sorted(t.name for t in two._threads) == ["ingest-qt-a+qt-c", "ingest-qt-b"]
    for sid in ("qt-a", "qt-b", "qt-c"):
        assert [f.seq for f in got_two[sid]] == [0, 1, 2]
        for a, b in zip(got_two[sid], got_each[sid], strict=True):
            np.testing.assert_array_equal(a.points, b.points)
    many, _ = _run_service(8)
    assert len(many._threads) == 3
    with pytest.raises(ValueError):
        IngestServiceConfig(replay_threads=0)


def test_auto_replays_two_sensors_a_thread_and_is_the_default() -> None:
    assert IngestServiceConfig().replay_threads == "auto"
    auto, got = _run_service("auto")
    assert sorted(t.name for t in auto._threads) == ["ingest-qt-a+qt-c", "ingest-qt-b"]
    assert all([f.seq for f in frames] == [0, 1, 2] for frames in got.values())
    counts = {n: replay_thread_count("auto", n) for n in range(6)}
    assert counts == {0: 0, 1: 1, 2: 1, 3: 2, 4: 2, 5: 3}
    assert [replay_thread_count(m, 4) for m in ("one", "per_sensor", 3, 9)] == [1, 4, 3, 4]


def test_a_sensor_failing_in_the_shared_thread_stops_alone() -> None:
    service, got = _run_service("one", break_sensor="qt-b")
    assert got["qt-b"] == [] and service.states["qt-b"].error.startswith("RuntimeError")
    assert len(got["qt-a"]) == len(got["qt-c"]) == 3
    health = service._sensor_health(service.states["qt-b"], time.time_ns())
    assert health.status == HealthStatus.DOWN
    assert service._sensor_health(service.states["qt-a"], time.time_ns()).status == HealthStatus.OK
