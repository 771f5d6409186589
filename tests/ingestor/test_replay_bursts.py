"""Replay in bursts: every record once and in order, none before its time, and the same frames as one by one."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from services.ingestor.pipeline import Ingestor, IngestorConfig
from services.ingestor.replay_clock import ReplayClock
from services.ingestor.sources import (
    SHORT_PAUSE_S,
    PcapReplay,
    _pause,
    replay_pcap,
    replay_pcap_bursts,
)
from shared.hesai.pcap import PcapWriter, read_udp_payloads

S = 1_000_000_000
QT128 = Path(__file__).resolve().parents[1] / "fixtures" / "hesai" / "qt128" / "qt128_dual_2scans.pcap"


def test_bursts_hand_out_every_record_once_in_order() -> None:
    payloads, _ = read_udp_payloads(QT128)
    bursts = list(replay_pcap_bursts(QT128, speed=0.0, loop=True, max_loops=2, max_burst=100))
    assert all(1 <= len(b.payloads) <= 100 for b in bursts)
    assert [b.loop for b in bursts] == sorted(b.loop for b in bursts)
    for k in (0, 1):
        assert [p for b in bursts if b.loop == k for p in b.payloads] == payloads
    assert [d.payload for d in replay_pcap(QT128, speed=0.0)] == payloads
    with pytest.raises(ValueError, match="max_burst"):
        next(replay_pcap_bursts(QT128, max_burst=0))


def test_paced_bursts_are_never_early_and_come_together() -> None:
    clock = ReplayClock(2.0)
    out: list[tuple[int, int]] = []  # (records in the burst, monotonic time handed out)
    for b in replay_pcap_bursts(QT128, clock=clock):
        out.append((len(b.payloads), time.monotonic_ns()))
    _, stamps = read_udp_payloads(QT128)
    due = clock.due_many(0, stamps)
    assert due is not None and sum(n for n, _ in out) == len(stamps) == 1800
    k = 0
    for n, at in out:
        assert max(due[k : k + n]) <= at  # no record of a burst is handed out before its due time
        k += n
    # 0.1 s at twice the speed: bursts of about 2 ms of records, far fewer than one per datagram
    assert len(out) < 400, len(out)


def test_feeding_bursts_gives_the_frames_of_feeding_one_by_one() -> None:
    payloads, stamps = read_udp_payloads(QT128)
    cfg = IngestorConfig(clock="sensor", batch_packets=128)
    one = Ingestor(cfg)
    frames_one = [f for p, t in zip(payloads, stamps, strict=True) for f in one.feed(p, t)] + one.flush()
    many = Ingestor(cfg)
    frames_many = []
    for i in range(0, len(payloads), 37):  # bursts that do not line up with the decode batches
        frames_many += many.feed_many(payloads[i : i + 37], stamps[i : i + 37])
    frames_many += many.flush()
    assert len(frames_one) == len(frames_many) == 3
    for a, b in zip(frames_one, frames_many, strict=True):
        assert (a.seq, a.stamp_ns, a.n_packets, a.complete) == (b.seq, b.stamp_ns, b.n_packets, b.complete)
        for name in ("points", "time_offset_ns", "ring", "return_id", "return_index"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert one.counters.datagrams == many.counters.datagrams == 1800
    assert one.counters.last_datagram_ns == many.counters.last_datagram_ns
    with pytest.raises(ValueError, match="receive times"):
        many.feed_many(payloads[:3], stamps[:2])


@pytest.mark.parametrize("speed", [1.0, 2.5])
def test_due_times_of_a_block_are_those_of_one_record_at_a_time(speed: float) -> None:
    now = [5_000_000_000]
    clock = ReplayClock(speed, monotonic_ns=lambda: now[0])
    origin = 1_600_000_000_000_000_000
    clock.add_recording(origin)
    rng = np.random.default_rng(3)
    stamps = [origin + int(v) for v in rng.integers(-(10**9), 10**12, 2000)]  # some before the origin
    due = clock.due_many(0, stamps)
    assert due is not None
    assert due == [5_000_000_000 + int(max(0, ts - origin) / speed) for ts in stamps]
    assert [clock.due_monotonic_ns(0, ts) for ts in stamps[:50]] == due[:50]
    assert ReplayClock(0.0).due_many(0, stamps) is None


def test_short_pauses_sleep_and_long_ones_wait_on_the_stop_flag() -> None:
    slept: list[float] = []
    stop = threading.Event()
    assert _pause(0.002, None, slept.append) is False
    assert _pause(0.002, stop, slept.append) is False
    assert slept == [0.002, 0.002]
    stop.set()
    assert _pause(0.002, stop, slept.append) is True  # a stop during a short sleep is seen at its end
    t0 = time.monotonic()
    assert _pause(SHORT_PAUSE_S * 100, stop, slept.append) is True  # a long wait ends at once on the flag
    assert time.monotonic() - t0 < SHORT_PAUSE_S * 100 and len(slept) == 3


def test_paced_burst_carries_each_record_due_time_as_its_arrival() -> None:
    """A paced burst gives every datagram its own due time (as the kernel stamps a datagram when it arrives, not
    when the receiver wakes), on schedule or behind it."""
    clock = ReplayClock(1.0)
    replay = PcapReplay(QT128, clock=clock)
    due = replay.next_due_ns()
    assert due is not None
    wall_minus_mono = time.time_ns() - time.monotonic_ns()
    burst = replay.take(due + 20_000_000)  # 20 ms after the first record was due: the records due by then
    _, stamps = read_udp_payloads(QT128)
    dues = clock.due_many(0, stamps[: len(burst.payloads)])
    assert dues is not None and len(burst.payloads) > 1
    assert burst.arrival_ns is not None
    got = np.array(burst.arrivals()) - np.array(dues)
    assert np.all(np.abs(got - wall_minus_mono) < 5_000_000)  # the two clocks' offset, read at two moments
    assert burst.arrivals() == sorted(burst.arrivals())
    # a burst a second behind its schedule still gives each record its due time: its lateness shows in its stamps
    late = replay.take(due + 1_000_000_000)
    late_dues = clock.due_many(0, stamps[len(burst.payloads) : len(burst.payloads) + len(late.payloads)])
    assert late.arrival_ns is not None and late_dues is not None
    assert np.all(np.abs(np.array(late.arrival_ns) - np.array(late_dues) - wall_minus_mono) < 5_000_000)
    unpaced = PcapReplay(QT128, speed=0.0)
    assert unpaced.next_due_ns() is None
    assert unpaced.take(0).arrival_ns is None


def test_wake_interval_sets_the_bursts_and_is_checked() -> None:
    """A longer wake interval hands out fewer, larger bursts of the same records; a negative one is refused."""
    sizes = {}
    for wake_s in (0.002, 0.02):
        bursts = list(replay_pcap_bursts(QT128, clock=ReplayClock(2.0), wake_interval_s=wake_s))
        assert sum(len(b.payloads) for b in bursts) == 1800
        sizes[wake_s] = len(bursts)
    assert sizes[0.02] < sizes[0.002]
    with pytest.raises(ValueError, match="wake_interval_s"):
        next(replay_pcap_bursts(QT128, wake_interval_s=-1.0))


def test_a_skip_behind_never_hands_out_a_record_before_its_due_time(tmp_path: Path) -> None:
    """Stalled 3 s just after the first record of a capture with a 5 s gap in it: the records due more than 2 s
    before are skipped and counted, and since the next one (after the gap) is not due yet, the burst is empty
    rather than early; that record then comes out at its due time with its due time as its arrival."""
    path = tmp_path / "gap.pcap"
    with PcapWriter(path) as w:
        for k in range(100):
            w.write_udp(bytes([k % 256]) * 64, 1_000_000_000 + k * 1_000_000)
        for k in range(100):
            w.write_udp(bytes([k % 256]) * 64, 6_100_000_000 + k * 1_000_000)
    now = [7 * S]
    clock = ReplayClock(1.0, monotonic_ns=lambda: now[0], wall_ns=lambda: now[0] + 1_700_000_000 * S)
    replay = PcapReplay(path, clock=clock)
    first_due = replay.next_due_ns()
    assert first_due == 7 * S
    assert len(replay.take(first_due).payloads) == 1
    now[0] = first_due + 3 * S  # stopped for 3 s
    burst = replay.take(now[0])
    assert burst.payloads == [] and burst.skipped_behind == 99 and not burst.end_of_pass
    after_gap = replay.next_due_ns()
    assert after_gap == first_due + int(5.1 * S) and after_gap > now[0]
    now[0] = after_gap
    burst = replay.take(now[0])
    assert burst.skipped_behind == 0 and burst.arrival_ns is not None
    assert burst.arrival_ns[0] == after_gap + 1_700_000_000 * S
    assert replay.skipped_behind == 99
