"""A replay time base shared across ingest processes: one recorded instant plays, wraps and is stamped alike in
every process given the same start time, whenever each process started."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.ingestor.pipeline import IngestFrame, Ingestor, IngestorConfig
from services.ingestor.replay_clock import JOIN_TOLERANCE_NS, ReplayClock, TimeBase
from services.ingestor.service import replay_clocks
from services.ingestor.sources import (
    REPLAY_MAX_BEHIND_NS,
    PcapReplay,
    first_record_ns,
    record_span_ns,
    replay_pcap_bursts,
)
from shared.config import PcapSource, SensorConfig
from shared.hesai.pcap import read_udp_payloads

QT128 = Path(__file__).resolve().parents[1] / "fixtures" / "hesai" / "qt128" / "qt128_dual_2scans.pcap"
S = 1_000_000_000


class Host:
    """A fake host: one monotonic clock the test moves, real time a fixed shift from it (as on one machine)."""

    def __init__(self, mono_ns: int, wall_minus_mono_ns: int) -> None:
        self.now = mono_ns
        self.shift = wall_minus_mono_ns

    def mono(self) -> int:
        return self.now

    def wall(self) -> int:
        return self.now + self.shift


def _clock(host: Host, base: TimeBase, speed: float = 1.0) -> ReplayClock:
    return ReplayClock(speed, monotonic_ns=host.mono, base=base, wall_ns=host.wall)


def test_processes_on_one_base_play_each_record_at_the_same_host_time() -> None:
    host_a = Host(50 * S, 1_700_000_000 * S)
    host_b = Host(900 * S, 1_700_000_000 * S - 850 * S)  # another process: another monotonic origin, same real time
    base = TimeBase(start_unix_ns=1_700_000_050 * S + S, origin_ns=10 * S, span_ns=20 * S)
    a, b = _clock(host_a, base), _clock(host_b, base)
    host_b.now += int(0.05 * S)  # b asks 50 ms later, before the base starts
    for k in (0, 1, 3):
        due_a = a.due_many(k, [10 * S, 15 * S, 30 * S])
        due_b = b.due_many(k, [10 * S, 15 * S, 30 * S])
        assert due_a is not None and due_b is not None
        wall_a = [d + host_a.shift for d in due_a]
        assert wall_a == [d + host_b.shift for d in due_b]
        # pass k starts k spans plus the 0.1 s gap after the base's start
        assert wall_a[0] == base.start_unix_ns + k * int(20.1 * S)
        assert wall_a[1] - wall_a[0] == 5 * S
    assert a.joined_ns(0) is None and b.joined_ns(0) is None and not a.joined_late


def test_a_late_process_joins_the_pass_under_way_and_skips_what_fell_due() -> None:
    base = TimeBase(start_unix_ns=1000 * S, origin_ns=0, span_ns=2 * S)  # period 2.1 s at speed 1
    host = Host(1000 * S + int(5.05 * S), 0)  # 5.05 s after the start: pass 2 began at 4.2 s
    clock = _clock(host, base)
    due = clock.due_many(0, [0, 1 * S])
    assert due == [1000 * S + int(4.2 * S), 1000 * S + int(5.2 * S)]  # this process's pass 0 is the base's pass 2
    assert clock.joined_late and clock.joined_ns(0) == host.now and clock.joined_ns(1) is None
    due1 = clock.due_many(1, [0])
    assert due1 == [1000 * S + int(6.3 * S)]
    # within the tolerance of a pass's start nothing is skipped (the records come out late instead)
    near = Host(1000 * S + int(4.2 * S) + JOIN_TOLERANCE_NS // 2, 0)
    clock2 = _clock(near, base)
    assert clock2.due_many(0, [0]) == [1000 * S + int(4.2 * S)] and clock2.joined_ns(0) is None
    # without a loop there is one pass: a process starting after it joins it (and may find nothing left)
    once = _clock(Host(1000 * S + int(5.05 * S), 0), TimeBase(1000 * S, 0, 2 * S, loop=False))
    assert once.due_many(0, [0]) == [1000 * S] and once.joined_ns(0) is not None
    # speed 0 has no pacing and ignores a base
    assert ReplayClock(0.0, base=base).due_many(0, [0]) is None
    with pytest.raises(ValueError):
        ReplayClock(1.0, base=TimeBase(0, 0, -1))


def _drain(replay: PcapReplay, host: Host) -> tuple[list[bytes], list[int]]:
    """Every record of a replay, each taken at its due time (as a replay on schedule)."""
    payloads: list[bytes] = []
    arrivals: list[int] = []
    while True:
        due = replay.next_due_ns()
        if replay.over:
            return payloads, arrivals
        assert due is not None
        host.now = max(host.now, due)
        burst = replay.take(host.now)
        payloads += burst.payloads
        assert burst.arrival_ns is not None  # on schedule: each record's due time on the (fake) host's real time
        arrivals += burst.arrival_ns


def _frames(payloads: list[bytes], arrivals: list[int], clock: ReplayClock) -> list[IngestFrame]:
    ing = Ingestor(IngestorConfig(clock="sensor", replay=True), replay_clock=clock)
    return ing.feed_many(payloads, arrivals) + ing.flush()


def test_two_processes_replaying_one_file_hand_out_the_same_records_with_the_same_stamps() -> None:
    span = record_span_ns(QT128)
    assert span is not None
    first, last = span
    assert first == first_record_ns(QT128) and last > first
    # the 0.2 s recording (two scans); process b starts 0.15 s after the base's start
    base = TimeBase(start_unix_ns=2000 * S, origin_ns=first, span_ns=last - first, loop=False)
    host_a, host_b = Host(2000 * S, 0), Host(2000 * S + int(0.15 * S), 0)
    clock_a, clock_b = _clock(host_a, base), _clock(host_b, base)
    replay_a, replay_b = PcapReplay(QT128, clock=clock_a), PcapReplay(QT128, clock=clock_b)
    pay_a, arr_a = _drain(replay_a, host_a)
    pay_b, arr_b = _drain(replay_b, host_b)
    assert replay_a.skipped == 0 and len(pay_a) == 1800
    assert clock_b.joined_late and 0 < replay_b.skipped < 1800
    # b hands out the tail of a's records, each at the same host time
    assert pay_b == pay_a[replay_b.skipped :] and arr_b == arr_a[replay_b.skipped :]
    assert 2000 * S + int(0.05 * S) <= arr_b[0] < 2000 * S + int(0.051 * S)  # from 0.1 s before b joined
    # the scans both processes replayed carry one stamp in both, to within the capture's jitter (each process
    # anchors its offset on the first packet it stamps: record time minus sensor time varies by tens of us)
    frames_a, frames_b = _frames(pay_a, arr_a, clock_a), _frames(pay_b, arr_b, clock_b)
    stamps_a = {f.sensor_stamp_ns: f.stamp_ns for f in frames_a}
    common = [f for f in frames_b if f.sensor_stamp_ns in stamps_a]
    assert any(f.complete for f in common)
    assert all(abs(f.stamp_ns - stamps_a[f.sensor_stamp_ns]) < 1_000_000 for f in common)


def test_service_clocks_share_the_site_origin_and_group_by_loop(tmp_path: Path) -> None:
    site = [
        SensorConfig(id="a", model="qt128", clock="sensor", source=PcapSource(path=QT128, loop=True)),
        SensorConfig(id="b", model="qt128", clock="sensor", source=PcapSource(path=QT128, loop=True)),
        SensorConfig(id="c", model="qt128", clock="sensor", source=PcapSource(path=QT128, loop=False)),
        SensorConfig(id="gone", model="qt128", clock="sensor", source=PcapSource(path=tmp_path / "missing.pcap")),
    ]
    span = record_span_ns(QT128)
    assert span is not None
    clocks = replay_clocks(site[:3], site, 1_800_000_000.5)
    assert clocks["a"] is clocks["b"] and clocks["c"] is not clocks["a"]
    base = clocks["a"].base
    assert base == TimeBase(1_800_000_000_500_000_000, span[0], span[1] - span[0], loop=True)
    assert clocks["c"].base is not None and not clocks["c"].base.loop
    # without a start time: one private clock per speed, as before
    own = replay_clocks(site[:3])
    assert own["a"] is own["c"] and own["a"].base is None


def test_a_process_starting_after_a_single_pass_ended_replays_nothing_and_says_so(
    caplog: pytest.LogCaptureFixture,
) -> None:
    span = record_span_ns(QT128)
    assert span is not None
    base = TimeBase(start_unix_ns=3000 * S, origin_ns=span[0], span_ns=span[1] - span[0], loop=False)
    host = Host(3000 * S + 10 * S, 0)  # 10 s after the start of a 0.2 s recording played once
    clock = _clock(host, base)
    with caplog.at_level("WARNING", logger="services.ingestor.sources"):
        got = list(replay_pcap_bursts(QT128, clock=clock, sleep=lambda _s: None))
    assert got == [] and clock.joined_late
    assert "nothing replayed" in caplog.text


def _stalled_replay(stall_s: float, passes: int, shared: bool) -> tuple[list[tuple[int, int, int]], PcapReplay, int]:
    """A looped replay (on a shared time base, or on its own clock) whose process stops for ``stall_s`` just as pass
    1's first record falls due (a SIGSTOP, a host that stalls), then runs on schedule. Returns (pass, frame stamp,
    fake host real time when the frame came out) for every frame, the replay (fed to a pipeline as the ingest service
    feeds it), and the records it handed out (the skips its bursts reported checked against its count)."""
    host = Host(50 * S, 1_700_000_000 * S)
    span = record_span_ns(QT128)
    assert span is not None
    base = TimeBase(host.wall() + S // 10, span[0], span[1] - span[0]) if shared else None
    clock = ReplayClock(1.0, monotonic_ns=host.mono, base=base, wall_ns=host.wall)
    replay = PcapReplay(QT128, loop=True, max_loops=passes, clock=clock)
    ing = Ingestor(IngestorConfig(clock="sensor", replay=True), replay_clock=clock)
    out: list[tuple[int, int, int]] = []
    current = handed = reported = 0
    stalled = False
    while True:
        due = replay.next_due_ns()
        if replay.over:
            break
        assert due is not None
        if replay.passes == 1 and not stalled:
            host.now = due + int(stall_s * S)
            stalled = True
        host.now = max(host.now, due + 10_000_000)  # a 10 ms wake-up after the due time when on schedule
        burst = replay.take(host.now)
        handed += len(burst.payloads)
        reported += burst.skipped_behind
        frames = ing.restart() if burst.loop != current else []
        current = burst.loop
        frames += ing.feed_many(burst.payloads, burst.arrivals())
        if burst.end_of_pass:  # as the service: a pass's last scan goes out at once
            frames += ing.end_pass()
        frames += ing.poll(host.wall())
        out += [(current, f.stamp_ns, host.wall()) for f in frames]
    assert reported == replay.skipped_behind
    return out, replay, handed


@pytest.mark.parametrize("shared", [True, False], ids=["time-base", "own-clock"])
def test_a_pass_that_starts_late_is_stamped_on_schedule_and_never_ahead_of_the_host(shared: bool) -> None:
    """A pass whose first frame comes out 1.5 s late is stamped at its records' due times: once the replay has caught
    up, its frames are not ahead of the host clock (a pass anchored on the late hand-out stamped every frame after
    the catch-up 1.5 s ahead, and every later pass too, kept so by the stamps' order across loops; the tracker drops
    frames more than 2 s ahead)."""
    out, replay, _ = _stalled_replay(1.5, passes=4, shared=shared)
    assert replay.skipped == replay.skipped_behind == 0  # 1.5 s behind: every record is still handed out
    assert {p for p, _, _ in out} == {0, 1, 2, 3}
    ahead_ms = {p: max((stamp - t) / 1e6 for q, stamp, t in out if q == p) for p in range(4)}
    assert all(ms <= 1.0 for ms in ahead_ms.values()), f"frames stamped ahead of the host, ms by pass: {ahead_ms}"
    # the late pass's frames carry their lateness in their stamps' age, not a shifted clock
    assert min((t - stamp) / 1e6 for q, stamp, t in out if q == 1) > 1000.0
    stamps = [stamp for _, stamp, _ in out]
    assert stamps == sorted(stamps)  # never backwards across the loops


@pytest.mark.parametrize("shared", [True, False], ids=["time-base", "own-clock"])
def test_a_replay_far_behind_skips_what_fell_due_and_counts_it(shared: bool) -> None:
    """Stalled 5 s (more than REPLAY_MAX_BEHIND_NS): what fell due more than that long ago is skipped and counted on
    the next burst, as a live socket's buffer overflows; the rest comes out late with its due times, and nothing is
    stamped ahead of the host. Below the bound nothing is skipped (the 1.5 s stall of the test above)."""
    out, replay, handed = _stalled_replay(5.0, passes=30, shared=shared)
    assert replay.skipped_behind > 0
    assert replay.skipped == 0  # not a late join: the process started on time
    ahead_ms = max((stamp - t) / 1e6 for _, stamp, t in out)
    oldest_ms = max((t - stamp) / 1e6 for _, stamp, t in out)
    assert ahead_ms <= 1.0
    assert oldest_ms <= REPLAY_MAX_BEHIND_NS / 1e6 + 300.0  # the bound, plus a frame's span and the wake-up
    # every record is either handed out or counted
    per_pass = len(read_udp_payloads(QT128)[0])
    assert replay.skipped_behind + handed == 30 * per_pass
