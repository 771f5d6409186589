"""The shared replay clock: one constant stamp offset for every replayed sensor, new only when the recording jumps."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

from services.ingestor.frames import AssemblerConfig
from services.ingestor.pipeline import IngestFrame, Ingestor, IngestorConfig
from services.ingestor.replay_clock import ReplayClock
from services.ingestor.sources import Datagram, first_record_ns, replay_pcap
from shared.hesai.pcap import read_udp_payloads

QT128 = Path(__file__).resolve().parents[1] / "fixtures" / "hesai" / "qt128" / "qt128_dual_2scans.pcap"
# a small forward-gap tolerance, so that a pipeline re-anchoring on pacing lag would show it within a short test
SENSITIVE = IngestorConfig(clock="sensor", replay=True, batch_packets=64, assembler=AssemblerConfig(max_gap_s=0.03))


Runs = dict[str, tuple[list[IngestFrame], list[int]]]


def _replay(clock: ReplayClock, slow_every: int, loops: int, out: Runs, name: str) -> None:
    ing = Ingestor(SENSITIVE, replay_clock=clock)
    frames: list[IngestFrame] = []
    recv: list[int] = []
    current = 0
    for k, d in enumerate(replay_pcap(QT128, loop=loops > 1, max_loops=loops, clock=clock)):
        if d.loop != current:
            frames += ing.restart()
            current = d.loop
        frames += ing.feed(d.payload, d.recv_ns)
        recv.append(d.recv_ns)
        if slow_every and k % slow_every == 0:
            time.sleep(0.002)  # a consumer slower than the recorded packet rate: pacing falls behind
    frames += ing.flush()
    out[name] = (frames, recv)


def test_two_slowed_sensors_share_one_constant_offset() -> None:
    clock = ReplayClock(speed=1.0)
    first = first_record_ns(QT128)
    assert first is not None
    clock.add_recording(first)
    out: Runs = {}
    threads = [
        threading.Thread(target=_replay, args=(clock, 15, 1, out, "slow")),
        threading.Thread(target=_replay, args=(clock, 0, 1, out, "paced")),
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    slow_frames, slow_recv = out["slow"]
    paced_frames, _ = out["paced"]
    # the slowed consumer really lagged: its 0.2 s recording took well over 0.2 s + the gap tolerance
    assert (slow_recv[-1] - slow_recv[0]) / 1e9 > 0.2 + 0.1
    offsets = {f.stamp_ns - f.sensor_stamp_ns for f in slow_frames + paced_frames}
    assert len(slow_frames) == len(paced_frames) == 3
    assert len(offsets) == 1  # constant over the pass and the same for both sensors
    assert clock.anchors == 1
    # the same recorded scan of both sensors carries the same stamp
    assert [f.stamp_ns for f in slow_frames] == [f.stamp_ns for f in paced_frames]
    assert abs(offsets.pop() + slow_frames[0].sensor_stamp_ns - time.time_ns()) < 5e9  # shifted to about now


def test_looped_replay_reanchors_once_per_loop_for_all_sensors() -> None:
    clock = ReplayClock(speed=0.0)
    out: Runs = {}
    threads = [threading.Thread(target=_replay, args=(clock, 0, 3, out, n)) for n in ("a", "b")]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    assert clock.anchors == 3
    offsets = sorted(clock.offsets().items())
    assert [e for e, _ in offsets] == [(0, 0), (1, 0), (2, 0)]
    span_ns = 0
    for name in ("a", "b"):
        frames, _ = out[name]
        # 3 frames a pass, less the two loop fragments kept back at the restarts (the last pass keeps its third)
        assert len(frames) == 7
        per_frame = [f.stamp_ns - f.sensor_stamp_ns for f in frames]
        assert per_frame == [offsets[k // 2][1] for k in range(6)] + [offsets[2][1]]  # one offset per pass, shared
        stamps = [f.stamp_ns for f in frames]
        assert stamps == sorted(stamps) and len(set(stamps)) == 7  # never backwards across a loop
        span_ns = frames[2].sensor_stamp_ns - frames[0].sensor_stamp_ns
    # each pass starts after the stamps of the one before (at speed 0 the replay outruns the wall clock)
    assert offsets[1][1] - offsets[0][1] >= span_ns + 0.1e9


def test_backward_recorded_time_is_a_new_epoch_and_forward_lag_is_not() -> None:
    payloads, stamps = read_udp_payloads(QT128)
    clock = ReplayClock()
    ing = Ingestor(SENSITIVE, replay_clock=clock)
    base = time.time_ns()
    # pass 1 paced on time; then the same packets again (recorded time jumps back 0.2 s), received 1 s late
    recv = [base + (s - stamps[0]) for s in stamps]
    late = [r + int(1.2e9) for r in recv]
    frames = ing.feed_many(payloads, recv) + ing.feed_many(payloads, late) + ing.flush()
    assert clock.anchors == 2
    offsets = [f.stamp_ns - f.sensor_stamp_ns for f in frames]
    assert len(set(offsets[:3])) == 1 and len(set(offsets[3:])) == 1 and offsets[3] > offsets[0]
    # a lagging receive time alone (no jump in the recording) keeps the offset
    clock2 = ReplayClock()
    ing2 = Ingestor(SENSITIVE, replay_clock=clock2)
    lagging = [r + k * 1_000_000 for k, r in enumerate(recv)]  # 1 ms more lag per packet: 1.8 s over the pass
    frames2 = ing2.feed_many(payloads, lagging) + ing2.flush()
    assert clock2.anchors == 1 and len({f.stamp_ns - f.sensor_stamp_ns for f in frames2}) == 1


def test_shared_pacing_releases_files_against_one_origin() -> None:
    now = [1_000_000_000]
    clock = ReplayClock(speed=2.0, monotonic_ns=lambda: now[0])
    clock.add_recording(5_000_000_000)
    clock.add_recording(4_000_000_000)  # the earliest file sets the origin
    assert clock.due_monotonic_ns(0, 4_000_000_000) == 1_000_000_000
    now[0] += 123
    assert clock.due_monotonic_ns(0, 5_000_000_000) == 1_000_000_000 + 500_000_000  # same pass start, speed 2
    # a new pass starts one span (1 s recorded) plus the 0.1 s gap after the previous pass, at speed 2
    assert clock.due_monotonic_ns(1, 4_000_000_000) == 1_000_000_000 + 550_000_000
    now[0] += 10_000_000_000
    assert clock.due_monotonic_ns(2, 4_000_000_000) == now[0]  # a late replay starts its next pass at once
    assert ReplayClock(speed=0.0).due_monotonic_ns(0, 1) is None
    with pytest.raises(ValueError):
        ReplayClock(speed=-1.0)


def test_replay_with_a_shared_clock_yields_every_record() -> None:
    clock = ReplayClock(speed=0.0)
    got = list(replay_pcap(QT128, clock=clock))
    assert len(got) == 1800 and all(isinstance(d, Datagram) and d.loop == 0 for d in got)


def test_looped_replay_never_stamps_a_frame_after_it_is_out() -> None:
    """Paced loops: a frame is handed out no earlier than its stamp, in the last loop as in the first (no drift)."""
    clock = ReplayClock(speed=1.0)
    first = first_record_ns(QT128)
    assert first is not None
    clock.add_recording(first)
    ing = Ingestor(SENSITIVE, replay_clock=clock)
    early_ms: list[tuple[int, float]] = []  # (loop, how far the stamp is ahead of the moment the frame is out)
    current = 0
    loops = 6
    for d in replay_pcap(QT128, loop=True, max_loops=loops, clock=clock):
        out = []
        if d.loop != current:
            out += ing.restart()
            current = d.loop
        out += ing.feed(d.payload, d.recv_ns)
        now = time.time_ns()
        early_ms += [(current, (f.stamp_ns - now) / 1e6) for f in out]
    assert clock.anchors == loops
    worst = {k: max(ms for loop, ms in early_ms if loop == k) for k in range(loops) if any(x[0] == k for x in early_ms)}
    assert all(ms <= 5.0 for ms in worst.values()), f"frames out before their stamp, ms ahead by loop: {worst}"
