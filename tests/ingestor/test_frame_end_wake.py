"""Waking at a frame's end: the pipeline predicts when the datagram that ends the open frame arrives, and a replay
told so holds the records due meanwhile (at most MAX_HOLD_NS), handing them out with their own due times."""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from services.ingestor.pipeline import Ingestor, IngestorConfig
from services.ingestor.replay_clock import ReplayClock
from services.ingestor.service import IngestService, IngestServiceConfig
from services.ingestor.sources import MAX_HOLD_NS, DatagramBurst, PcapReplay, replay_pcap_bursts, replay_pcap_merged
from services.simulator.generate import SimulationOptions, generate
from shared.codec import decode
from shared.config import MetricsConfig, SiteConfig, load_site
from shared.hesai.pcap import read_udp_payloads
from shared.messages import PointFrame
from shared.transport_memory import MemoryBus, MemoryTransport

QT128 = Path(__file__).resolve().parents[1] / "fixtures" / "hesai" / "qt128" / "qt128_dual_2scans.pcap"
MS = 1_000_000


def test_the_pipeline_predicts_the_next_frame_end_one_period_after_the_last() -> None:
    payloads, stamps = read_udp_payloads(QT128)
    one = Ingestor(IngestorConfig(clock="sensor"))
    assert one.next_frame_end_ns is None
    ends = [k for k, (p, s) in enumerate(zip(payloads, stamps, strict=True)) if one.feed(p, s)]
    assert len(ends) == 1  # the datagram past the first whole scan's end
    predicted = one.next_frame_end_ns
    assert predicted is not None
    # one scan period (about 100 ms at 600 rpm) after that datagram, as seen between the fixture's two cut crossings
    assert 95 * MS < predicted - stamps[ends[0]] < 105 * MS
    many = Ingestor(IngestorConfig(clock="sensor"))
    many.feed_many(payloads[:2], stamps[:2])  # (a bulk feed watches from its first run's last datagram on)
    many.feed_many(payloads[2:], stamps[2:])
    assert many.next_frame_end_ns == predicted  # feeding in bulk finds the same ends
    many.restart()
    assert many.next_frame_end_ns is None  # a new pass starts a new estimate
    # the two crossings 1.5 s apart in host time (a pause, a lost stretch): no period, no prediction
    paused = Ingestor(IngestorConfig(clock="sensor"))
    half = len(payloads) // 4
    paused.feed_many(payloads[:half], stamps[:half])
    paused.feed_many(payloads[half:], [s + 1500 * MS for s in stamps[half:]])
    assert paused.next_frame_end_ns is None
    # without the frame-end watch nothing is predicted
    blind = Ingestor(IngestorConfig(clock="sensor", decode_at_frame_end=False))
    blind.feed_many(payloads, stamps)
    assert blind.next_frame_end_ns is None


def test_a_poll_decodes_a_partial_batch_only_for_a_sensor_gone_quiet() -> None:
    """A receiver waking every 10 ms feeds a frame in pieces with a poll after each. The poll decodes a partial
    batch only once the sensor has been quiet for ``batch_max_delay_s`` (its newest datagram that old), so a frame
    longer than that delay is still decoded in one batch, as in bulk, not split by its age."""
    payloads, stamps = read_udp_payloads(QT128)
    cfg = IngestorConfig(clock="sensor", batch_packets=1024, batch_max_delay_s=0.05)
    bulk = Ingestor(cfg)
    bulk_frames = bulk.feed_many(payloads, stamps) + bulk.flush()
    woken = Ingestor(cfg)
    frames, i = [], 0
    for now in range(stamps[0] + 10 * MS, stamps[-1] + 20 * MS, 10 * MS):
        j = i
        while j < len(payloads) and stamps[j] <= now:
            j += 1
        frames += woken.feed_many(payloads[i:j], stamps[i:j]) + woken.poll(now)
        i = j
    frames += woken.flush()
    assert woken.counters.decode_batches == bulk.counters.decode_batches
    assert [f.sensor_stamp_ns for f in frames] == [f.sensor_stamp_ns for f in bulk_frames]
    # a sensor gone quiet mid-frame: its partial batch is decoded once the newest datagram is 50 ms old
    quiet = Ingestor(cfg)
    quiet.feed_many(payloads[:300], stamps[:300])
    quiet.poll(stamps[299] + 49 * MS)
    assert quiet.counters.decode_batches == 0
    quiet.poll(stamps[299] + 50 * MS)
    assert quiet.counters.decode_batches == 1
    # without the frame-end watch a partial batch is decoded once its oldest datagram is that old
    blind = Ingestor(cfg.model_copy(update={"decode_at_frame_end": False}))
    blind.feed_many(payloads[:300], stamps[:300])
    blind.poll(stamps[0] + 50 * MS)
    assert blind.counters.decode_batches == 1


class FakeTime:
    """A monotonic clock that only a sleep moves, and the real-time clock a fixed shift from it."""

    def __init__(self) -> None:
        self.now = 10_000 * MS
        self.sleeps: list[int] = []

    def mono(self) -> int:
        return self.now

    def wall(self) -> int:
        return self.now + 1_000_000 * MS

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(int(seconds * 1e9))
        self.now += int(seconds * 1e9)


def _replay(hint_after_ms: float | None) -> tuple[list[DatagramBurst], list[int], FakeTime]:
    """The fixture replayed at speed 1 on a fake clock; with ``hint_after_ms`` the consumer says every time that it
    needs nothing before that long after the replay's start. Returns the bursts, their hand-out times, the clock."""
    fake = FakeTime()
    clock = ReplayClock(1.0, monotonic_ns=fake.mono, wall_ns=fake.wall)
    start = fake.now
    hint = None if hint_after_ms is None else (lambda: start + int(hint_after_ms * MS))
    bursts, handed = [], []
    for burst in replay_pcap_bursts(QT128, clock=clock, sleep=fake.sleep, wake_at=hint):
        bursts.append(burst)
        handed.append(fake.now)
    return bursts, handed, fake


def test_a_replay_holds_the_records_until_the_frame_end_with_their_due_times() -> None:
    plain, _, plain_time = _replay(None)
    held, handed, fake = _replay(150.0)
    payloads = [p for b in plain for p in b.payloads]
    assert [p for b in held for p in b.payloads] == payloads  # every record once, in order
    # nothing before the hinted moment: the first wait lasts the 150 ms, then the records come in large takes
    assert handed[0] == fake.sleeps[0] + 10_000 * MS and fake.sleeps[0] == 150 * MS
    assert len(held) < len(plain) and len(fake.sleeps) < len(plain_time.sleeps)
    # held on purpose is not late: each record keeps its due time as its arrival, as without the hint
    assert all(b.arrival_ns is not None for b in held)
    assert [a for b in held for a in b.arrivals()] == [a for b in plain for a in b.arrivals()]


def test_a_burst_says_whether_more_records_were_due_when_it_was_handed_out() -> None:
    for bursts, handed in (_replay(150.0)[:2], _replay(None)[:2]):
        later = [*handed[1:], None]
        # more was due exactly when the next burst came at the same moment, with no wait between
        assert [b.more_due for b in bursts] == [at == nxt for at, nxt in zip(handed, later, strict=True)]
    held = _replay(150.0)[0]
    assert sum(b.more_due for b in held) > len(held) // 2  # a held frame comes in several bursts at once


def test_a_wrong_hint_delays_a_record_by_at_most_max_hold() -> None:
    held, handed, _ = _replay(10_000.0)  # "nothing needed for 10 s": a prediction gone wrong
    assert sum(len(b.payloads) for b in held) == 1800
    wall_minus_mono = 1_000_000 * MS
    for burst, at in zip(held, handed, strict=True):
        assert burst.arrival_ns is not None
        due = burst.arrival_ns[0] - wall_minus_mono
        assert at - due <= MAX_HOLD_NS  # never held longer than MAX_HOLD_NS past its due time
    assert handed[-1] - handed[0] < 2 * MAX_HOLD_NS + 200 * MS  # the 0.2 s recording is not slowed down


@pytest.mark.parametrize("hint_after_ms", [-50.0, 0.0])
def test_a_hint_in_the_past_changes_nothing(hint_after_ms: float) -> None:
    plain, plain_at, _ = _replay(None)
    past, past_at, _ = _replay(hint_after_ms)
    assert [b.payloads for b in past] == [b.payloads for b in plain] and past_at == plain_at


@pytest.fixture(scope="module")
def office(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A simulated 1.5 s office recording (two QT128 sensors, 10 Hz): enough frame ends to predict from."""
    out = tmp_path_factory.mktemp("office")
    generate(SimulationOptions(scene="office", people=2, duration_s=1.5, seed=5), out, progress=None, workers=1)
    return out


def _service_frames(
    office: Path, on: str, monkeypatch: pytest.MonkeyPatch, threads: str | None = None
) -> tuple[list[PointFrame], int, int]:
    """One sensor of the recording replayed at real time by the ingest service: its PointFrames, the waits and the
    decode batches. With ``threads`` both sensors are replayed, with that ``replay_threads``; the figures are then
    the first sensor's frames and both sensors' decode batches."""
    from services.ingestor import sources

    waits = [0]
    pause = sources._pause

    def counted(delay_s: float, stop: threading.Event | None, sleep: Callable[[float], None]) -> bool:
        waits[0] += 1
        return pause(delay_s, stop, sleep)

    monkeypatch.setattr(sources, "_pause", counted)
    sensors = [s.model_copy(update={"clock": "sensor"}) for s in load_site(office / "site.yaml").sensors]
    sensors = sensors if threads is not None else sensors[:1]
    sensor = sensors[0]
    site = SiteConfig(site="lab", sensors=sensors)
    cfg = IngestServiceConfig(
        metrics=MetricsConfig(enabled=False),
        instance="ing",
        exit_at_end=True,
        wake_at_frame_end=on,
        replay_threads=threads or "per_sensor",
    )
    bus = MemoryBus()
    with MemoryTransport(bus) as sub_t, MemoryTransport(bus) as pub_t:
        sub = sub_t.subscribe(f"spb/lab/{sensor.id}/points", "fifo", 64)
        service = IngestService(cfg, site, pub_t)
        runner = threading.Thread(target=service.run)
        runner.start()
        runner.join(timeout=60)
        assert not runner.is_alive()
        got = [decode(s.payload, PointFrame) for s in sub.drain()]
        batches = sum(st.ingestor.counters.decode_batches for st in service.states.values() if st.ingestor)
        service.close()
    monkeypatch.setattr(sources, "_pause", pause)
    return got, waits[0], batches


def test_the_service_waking_at_frame_ends_publishes_the_same_frames_with_fewer_waits(
    office: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    on, waits_on, batches_on = _service_frames(office, "auto", monkeypatch)  # one sensor thread: on
    off, waits_off, batches_off = _service_frames(office, "off", monkeypatch)
    assert len(on) == len(off) >= 14
    for a, b in zip(on, off, strict=True):
        assert a.seq == b.seq
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.time_offset_ns, b.time_offset_ns)
    assert 2 * waits_on < waits_off  # about one wait a frame against one every 10 ms
    # either way each frame is decoded in one batch (plus the last datagrams at the end), never split by a poll
    # that finds a frame's first datagrams a period old
    assert batches_on <= len(on) + 1 and batches_off <= len(off) + 1


def test_one_thread_replaying_two_sensors_wakes_at_their_frame_ends(
    office: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Both sensors of the recording in one replay thread (their scans end together), waking at their frame ends:
    the same frames as waking every 10 ms, with far fewer waits."""
    on, waits_on, batches_on = _service_frames(office, "on", monkeypatch, threads="one")
    off, waits_off, batches_off = _service_frames(office, "off", monkeypatch, threads="one")
    assert len(on) == len(off) >= 14
    for a, b in zip(on, off, strict=True):
        assert a.seq == b.seq
        np.testing.assert_array_equal(a.points, b.points)
    assert 2 * waits_on < waits_off
    assert batches_on <= 2 * (len(on) + 1) and batches_off <= 2 * (len(off) + 1)


def _merged(hints_after_ms: list[float | None]) -> tuple[list[tuple[int, DatagramBurst, int]], FakeTime]:
    """The fixture replayed twice by one thread at speed 1 on a fake clock, replay k hinted as in :func:`_replay`
    with ``hints_after_ms[k]``; returns (replay, burst, hand-out time) of every burst, and the clock."""
    fake = FakeTime()
    clock = ReplayClock(1.0, monotonic_ns=fake.mono, wall_ns=fake.wall)
    start = fake.now

    def hint(after_ms: float | None) -> Callable[[], int | None] | None:
        return None if after_ms is None else (lambda: start + int(after_ms * MS))

    replays = [PcapReplay(QT128, clock=clock) for _ in hints_after_ms]
    out = []
    for k, burst, error in replay_pcap_merged(replays, sleep=fake.sleep, wake_at=[hint(h) for h in hints_after_ms]):
        assert error is None
        if burst is not None:
            out.append((k, burst, fake.now))
    return out, fake


def test_one_thread_holds_each_replay_until_its_hint() -> None:
    payloads, _ = read_udp_payloads(QT128)
    plain, plain_time = _merged([None, None])
    held, fake = _merged([150.0, 150.0])
    for k in (0, 1):
        mine = [b for j, b, _ in held if j == k]
        assert [p for b in mine for p in b.payloads] == payloads  # every record once, in order
        # held on purpose is not late: the same arrival times as without the hint
        assert [a for b in mine for a in b.arrivals()] == [a for j, b, _ in plain if j == k for a in b.arrivals()]
    assert held[0][2] == 10_000 * MS + 150 * MS  # nothing before the hinted moment, one wait for both
    assert len(fake.sleeps) * 3 < len(plain_time.sleeps)
    # a wrong hint for replay 0 holds its records at most MAX_HOLD_NS; replay 1, unhinted, keeps its 10 ms wake-ups
    mixed, _ = _merged([10_000.0, None])
    wall_minus_mono = 1_000_000 * MS
    for k, burst, at in mixed:
        assert burst.arrival_ns is not None
        late = at - (burst.arrival_ns[0] - wall_minus_mono)
        assert late <= (MAX_HOLD_NS if k == 0 else 10 * MS)
    assert sum(len(b.payloads) for k, b, _ in mixed if k == 1) == len(payloads)
    with pytest.raises(ValueError, match="hints"):
        list(replay_pcap_merged([PcapReplay(QT128)], wake_at=[]))


def test_auto_wakes_at_frame_ends_only_in_a_process_of_one_sensor() -> None:
    from shared.config import PcapSource, SensorConfig

    def resolved(n: int, mode: str, threads: str = "per_sensor") -> bool:
        sensors = [
            SensorConfig(id=f"qt{k}", model="qt128", clock="sensor", source=PcapSource(path=QT128, speed=0.0))
            for k in range(n)
        ]
        cfg = IngestServiceConfig(
            metrics=MetricsConfig(enabled=False),
            instance="ing",
            exit_at_end=True,
            wake_at_frame_end=mode,
            replay_threads=threads,
        )
        with MemoryTransport(MemoryBus()) as pub_t:
            service = IngestService(cfg, SiteConfig(site="lab", sensors=sensors), pub_t)
            runner = threading.Thread(target=service.run)
            runner.start()
            runner.join(timeout=60)
            assert not runner.is_alive()
            service.close()
        return service._frame_end_wake

    assert resolved(1, "auto") and not resolved(3, "auto")
    assert not resolved(3, "auto", threads="one")  # one thread, but the frames of three sensors end together
    assert resolved(3, "on") and resolved(3, "on", threads="one") and not resolved(1, "off")
