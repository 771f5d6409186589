"""The tracker service on the in-memory transport: slots out, bad and late inputs counted, checkpoint id safety."""

from __future__ import annotations

import logging
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from services.tracker.service import TrackerService, TrackerServiceConfig
from shared import keys
from shared.codec import decode, encode
from shared.config import MetricsConfig, SiteConfig
from shared.detections import Detections
from shared.messages import DetectionFrame, TrackFrame
from shared.transport_memory import MemoryBus, MemoryTransport

SITE = SiteConfig.model_validate(
    {
        "site": "hq",
        "sensors": [
            {"id": "a", "model": "qt128", "source": {"kind": "udp", "port": 2368}},
            {"id": "b", "model": "qt128", "source": {"kind": "udp", "port": 2369}},
        ],
    }
)
PERIOD_NS = 100_000_000


def det(sensor: str, stamp_ns: int, xy: list[tuple[float, float]], seq: int = 0) -> bytes:
    boxes = np.array([[x, y, 0.85, 0.5, 0.6, 1.7, 0.0] for x, y in xy], dtype=np.float32).reshape(-1, 7)
    return encode(
        DetectionFrame(
            site="hq",
            sensor=sensor,
            seq=seq,
            stamp_ns=stamp_ns,
            detector="test",
            boxes=boxes,
            scores=np.full(len(xy), 0.9, dtype=np.float32),
            received_ns=stamp_ns,
            inference_ms=0.0,
        )
    )


def make(bus: MemoryBus, tmp_path: Path, **options: Any) -> TrackerService:
    cfg = TrackerServiceConfig(
        checkpoint_path=tmp_path / "ckpt", metrics=MetricsConfig(enabled=False), restore_id_gap=1000, **options
    )
    return TrackerService(cfg, SITE, MemoryTransport(bus)).start()


def prom(svc: TrackerService, name: str, **labels: str) -> float:
    """A sample of the service's own Prometheus registry (0 when absent)."""
    value = svc.ctx.registry.get_sample_value(name, {"site": "hq", **labels})
    return 0.0 if value is None else float(value)


def run_slots(
    svc: TrackerService, pub_t: MemoryTransport, start_ns: int, n: int, people: list[tuple[float, float]]
) -> None:
    pubs = {s: pub_t.publisher(keys.detections_key("hq", s)) for s in ("a", "b")}
    for k in range(n):
        stamp = start_ns + k * PERIOD_NS
        for s in ("a", "b"):
            pubs[s].put(
                det(s, stamp + (5_000_000 if s == "b" else 0), [(x + 0.1 * k, y) for x, y in people], seq=k + 1)
            )
        svc.poll(0.01)


def test_slots_fuse_both_sensors_and_bad_inputs_are_counted(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    bus = MemoryBus()
    svc = make(bus, tmp_path)
    out = MemoryTransport(bus)
    sub = out.subscribe(keys.tracks_key("hq"), "fifo", 1000)
    try:
        t0 = (time.time_ns() // PERIOD_NS) * PERIOD_NS
        run_slots(svc, out, t0, 10, [(0.0, 0.0), (3.0, 1.0)])
        frames = [decode(s.payload, TrackFrame) for s in sub.drain()]
        assert len(frames) == 10  # one TrackFrame per slot
        last = frames[-1]
        active = [t for t in last.tracks if t.state == "active"]
        assert sorted(t.id for t in active) == [1, 2]  # two sensors, two people, two tracks
        assert all(t.sensors == ["a", "b"] for t in active)
        assert svc.m_merged._value.get() == 20
        pub = out.publisher(keys.detections_key("hq", "a"))
        pub.put(b"not msgpack")
        pub.put(det("a", t0, [(0.0, 0.0)]))  # a slot long released: late
        out.publisher(keys.detections_key("hq", "zz")).put(det("zz", t0 + 20 * PERIOD_NS, [(0.0, 0.0)]))
        with caplog.at_level(logging.WARNING, logger="services.tracker.telemetry"):
            svc.poll(0.01)
        assert svc.drops["decode"] == 1 and svc.drops["late"] == 1 and svc.drops["unknown_sensor"] == 1
        logged = " | ".join(r.getMessage() for r in caplog.records if r.name == "services.tracker.telemetry")
        for reason in ("decode", "late", "unknown_sensor"):  # every drop is logged as well as counted
            assert f"inputs dropped: 1, reason {reason}" in logged, logged
        snap = decode(out.get(keys.snapshot_key("hq"))[0], TrackFrame)
        assert snap.seq == frames[-1].seq
    finally:
        svc.close()


def test_unclean_restore_skips_ids_clean_restore_continues(tmp_path: Path) -> None:
    bus = MemoryBus()
    svc = make(bus, tmp_path)
    out = MemoryTransport(bus)
    t0 = (time.time_ns() // PERIOD_NS) * PERIOD_NS
    run_slots(svc, out, t0, 5, [(0.0, 0.0)])
    svc.checkpoint()  # a periodic checkpoint, then the process "dies"
    svc.close()

    def new_track_id(start_ns: int, people: list[tuple[float, float]]) -> tuple[int, list[int]]:
        again = make(bus, tmp_path)
        sub = out.subscribe(keys.tracks_key("hq"), "fifo", 1000)
        try:
            assert again.restored
            run_slots(again, out, start_ns, 3, people)
            frames = [decode(s.payload, TrackFrame) for s in sub.drain()]
            ids = sorted({t.id for f in frames for t in f.tracks})
            again.checkpoint(clean=True)  # an orderly stop
            return max(ids), ids
        finally:
            sub.close()
            again.close()

    newest, ids = new_track_id(t0 + 5 * PERIOD_NS, [(0.5, 0.0), (30.0, 30.0)])
    assert 1 in ids  # the person kept id 1 across the restart
    assert newest > 1000  # the newcomer's id skips past any id born after the checkpoint
    newest2, ids2 = new_track_id(t0 + 8 * PERIOD_NS, [(0.5, 0.0), (30.0, 30.0), (-20.0, 5.0)])
    assert newest in ids2 and newest2 == newest + 1  # after a clean stop ids simply continue


def test_a_damaged_checkpoint_never_leads_to_reused_ids(tmp_path: Path) -> None:
    (tmp_path / "ckpt").write_bytes(b"\x93 this is not a checkpoint")
    bus = MemoryBus()
    before_ms = time.time_ns() // 1_000_000
    svc = make(bus, tmp_path)
    out = MemoryTransport(bus)
    sub = out.subscribe(keys.tracks_key("hq"), "fifo", 1000)
    try:
        assert not svc.restored
        run_slots(svc, out, (time.time_ns() // PERIOD_NS) * PERIOD_NS, 5, [(0.0, 0.0)])
        ids = {t.id for s in sub.drain() for t in decode(s.payload, TrackFrame).tracks}
        assert ids and min(ids) >= before_ms  # past every id a previous instance could have published
    finally:
        svc.close()


def test_a_failing_step_costs_one_slot_not_the_service(tmp_path: Path) -> None:
    bus = MemoryBus()
    svc = make(bus, tmp_path)
    out = MemoryTransport(bus)
    sub = out.subscribe(keys.tracks_key("hq"), "fifo", 1000)
    real_step = svc.tracker.step
    calls = {"n": 0}

    def flaky_step(*args, **kwargs):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("injected failure")
        return real_step(*args, **kwargs)

    svc.tracker.step = flaky_step  # type: ignore[method-assign]
    try:
        t0 = (time.time_ns() // PERIOD_NS) * PERIOD_NS
        run_slots(svc, out, t0, 6, [(0.0, 0.0)])
        assert svc.drops["error"] == 2  # the slot's two frames
        assert len(sub.drain()) == 5
    finally:
        svc.close()


DAY_NS = 86_400 * 1_000_000_000


def test_a_frame_from_the_future_is_dropped_as_clock_and_never_moves_the_site_clock(tmp_path: Path) -> None:
    bus = MemoryBus()
    svc = make(bus, tmp_path)
    out = MemoryTransport(bus)
    sub = out.subscribe(keys.tracks_key("hq"), "fifo", 1000)
    try:
        t0 = (time.time_ns() // PERIOD_NS) * PERIOD_NS - 20 * PERIOD_NS
        run_slots(svc, out, t0, 5, [(0.0, 0.0)])
        out.publisher(keys.detections_key("hq", "a")).put(det("a", time.time_ns() + DAY_NS, [(0.5, 0.0)], seq=6))
        svc.poll(0.01)
        time.sleep(0.3)  # past the bad slot's reorder window: today it is released and tracked
        svc.poll(0.01)
        run_slots(svc, out, t0 + 6 * PERIOD_NS, 5, [(0.6, 0.0)])
        frames = [decode(s.payload, TrackFrame) for s in sub.drain()]
        assert all(f.stamp_ns < time.time_ns() + 2_000_000_000 for f in frames)
        assert len(frames) >= 10  # the real inputs after the bad frame keep producing output
        assert any(t.id == 1 and t.state == "active" for t in frames[-1].tracks)
        assert svc.drops["clock"] == 1 and svc.drops["late"] == 0
        assert prom(svc, "spb_tracker_dropped_inputs_total", reason="clock") == 1
        health = svc._health()
        assert health["drops"]["clock"] == 1
        assert health["sensors"]["a"].status == "degraded" and "ahead" in health["sensors"]["a"].detail
        svc.checkpoint()
        assert svc.tracker.stamp_ns is not None and svc.tracker.stamp_ns < time.time_ns()
    finally:
        svc.close()


def test_a_checkpoint_from_the_future_is_restored_without_its_time(tmp_path: Path) -> None:
    """A checkpoint written by a build that let a +1 day frame through: tracks and ids kept, clock started afresh."""
    from services.tracker.checkpoint import save_checkpoint
    from services.tracker.core import Tracker

    cfg = TrackerServiceConfig(checkpoint_path=tmp_path / "ckpt", metrics=MetricsConfig(enabled=False))
    tracker = Tracker(cfg.tracker)
    now = time.time_ns()
    box = np.array([[0.5, 0.0, 0.85, 0.5, 0.6, 1.7, 0.0]])
    for k in range(5):  # a person tracked normally, then the poisoned step a day ahead
        tracker.step(now - (6 - k) * PERIOD_NS, Detections.of(box, [0.9]), np.zeros(2))
    tracker.step(now + DAY_NS, Detections.of(box, [0.9]), np.zeros(2))
    service = {"seq": 6, "track_sensors": {"1": ["a"]}, "max_id_seen": 1, "clean": True}
    save_checkpoint(tmp_path / "ckpt", "hq", now, tracker.state_dict(), service)

    bus = MemoryBus()
    svc = make(bus, tmp_path)
    out = MemoryTransport(bus)
    sub = out.subscribe(keys.tracks_key("hq"), "fifo", 1000)
    try:
        assert svc.restored
        assert svc.tracker.stamp_ns is None or svc.tracker.stamp_ns <= time.time_ns()
        assert svc.buffer.released_slot is None or svc.buffer.released_slot <= svc.buffer.slot_of(time.time_ns())
        run_slots(svc, out, (time.time_ns() // PERIOD_NS) * PERIOD_NS - 10 * PERIOD_NS, 5, [(0.5, 0.0)])
        frames = [decode(s.payload, TrackFrame) for s in sub.drain()]
        assert len(frames) >= 5 and svc.drops["late"] == 0 and svc.drops["stale"] == 0
        assert all(f.stamp_ns <= time.time_ns() for f in frames)
        assert [t.id for t in frames[-1].tracks if t.state == "active"] == [1]  # the track and its id kept
    finally:
        svc.close()


def test_a_sensor_whose_clock_jumps_is_degraded_in_health(tmp_path: Path) -> None:
    bus = MemoryBus()
    svc = make(bus, tmp_path)
    out = MemoryTransport(bus)
    try:
        t0 = (time.time_ns() // PERIOD_NS) * PERIOD_NS - 30 * PERIOD_NS
        run_slots(svc, out, t0, 5, [(0.0, 0.0)])
        # Sensor b's clock steps 1.5 s ahead (within the accepted window, a jump all the same).
        pub = out.publisher(keys.detections_key("hq", "b"))
        pub.put(det("b", t0 + 6 * PERIOD_NS + 1_500_000_000, [(0.6, 0.0)], seq=7))
        svc.poll(0.01)
        health = svc._health()
        assert health["sensors"]["b"].status == "degraded"
        assert "jump" in health["sensors"]["b"].detail
        assert health["sensors"]["a"].status == "ok"
        assert health["status"] == "degraded" and "b" in health["detail"]
    finally:
        svc.close()


def test_health_is_built_from_a_consistent_snapshot_while_the_loop_runs(tmp_path: Path) -> None:
    bus = MemoryBus()
    svc = make(bus, tmp_path)
    out = MemoryTransport(bus)
    errors: list[BaseException] = []
    stop = threading.Event()

    def hammer() -> None:
        while not stop.is_set():
            try:
                svc._health()
            except BaseException as exc:  # any failure of the health thread is the defect
                errors.append(exc)
                return

    thread = threading.Thread(target=hammer, daemon=True)
    switch_s = sys.getswitchinterval()
    sys.setswitchinterval(1e-5)  # interleave the two threads as often as the interpreter allows
    try:
        t0 = (time.time_ns() // PERIOD_NS) * PERIOD_NS - 80 * PERIOD_NS
        thread.start()
        pubs = {s: out.publisher(keys.detections_key("hq", s)) for s in ("a", "b")}
        deadline = time.monotonic() + 3.0
        k = 0
        while time.monotonic() < deadline and not errors:
            time.sleep(0)
            stamp = t0 + (k // 40) * PERIOD_NS + (k % 40) * 1000  # many frames per slot: inputs and drops churn
            for s in ("a", "b"):
                pubs[s].put(det(s, stamp, [(0.0, 0.0), (2.0, 1.0)], seq=k + 1))
            svc.poll(0.0)
            k += 1
    finally:
        sys.setswitchinterval(switch_s)
        stop.set()
        thread.join(5)
        svc.close()
    assert errors == [], f"health failed: {errors[0]!r}"


def test_queue_drops_are_prometheus_counters(tmp_path: Path) -> None:
    bus = MemoryBus()
    svc = make(bus, tmp_path, input_capacity=4)
    out = MemoryTransport(bus)
    try:
        pub = out.publisher(keys.detections_key("hq", "a"))
        t0 = (time.time_ns() // PERIOD_NS) * PERIOD_NS - 30 * PERIOD_NS
        for k in range(20):
            pub.put(det("a", t0 + k * PERIOD_NS, [(0.0, 0.0)], seq=k + 1))
        svc.poll(0.01)
        assert prom(svc, "spb_tracker_dropped_inputs_total", reason="queue") == 16
        assert svc._health()["drops"]["queue"] == 16
    finally:
        svc.close()


def test_inputs_queued_longer_than_the_lag_bound_are_shed_oldest_first(tmp_path: Path) -> None:
    bus = MemoryBus()
    svc = make(bus, tmp_path, max_lag_s=0.5)
    out = MemoryTransport(bus)
    sub = out.subscribe(keys.tracks_key("hq"), "fifo", 1000)
    try:
        pub = out.publisher(keys.detections_key("hq", "a"))
        t0 = (time.time_ns() // PERIOD_NS) * PERIOD_NS - 30 * PERIOD_NS
        for k in range(10):  # a backlog the loop did not get to in time
            pub.put(det("a", t0 + k * PERIOD_NS, [(0.0, 0.0)], seq=k + 1))
        time.sleep(0.7)
        now_slot = (time.time_ns() // PERIOD_NS) * PERIOD_NS
        for s in ("a", "b"):
            out.publisher(keys.detections_key("hq", s)).put(det(s, now_slot, [(0.0, 0.0)], seq=11))
        svc.poll(0.01)
        svc.poll(0.2)
        assert svc.drops["backlog"] == 10
        assert prom(svc, "spb_tracker_dropped_inputs_total", reason="backlog") == 10
        frames = [decode(s.payload, TrackFrame) for s in sub.drain()]
        assert frames and frames[-1].stamp_ns >= now_slot  # the fresh input was tracked, the stale one not
        assert svc.upstream_lost.get("a", 0) == 0  # frames shed here are not counted as lost upstream
    finally:
        svc.close()


def test_seq_continues_past_anything_published_after_an_unclean_stop(tmp_path: Path) -> None:
    bus = MemoryBus()
    svc = make(bus, tmp_path)
    out = MemoryTransport(bus)
    sub = out.subscribe(keys.tracks_key("hq"), "fifo", 1000)
    t0 = (time.time_ns() // PERIOD_NS) * PERIOD_NS - 30 * PERIOD_NS
    run_slots(svc, out, t0, 5, [(0.0, 0.0)])
    svc.checkpoint()  # a periodic checkpoint ...
    run_slots(svc, out, t0 + 5 * PERIOD_NS, 5, [(0.1, 0.0)])  # ... more frames published, then the process dies
    published = max(decode(s.payload, TrackFrame).seq for s in sub.drain())
    svc.close()
    again = make(bus, tmp_path)
    try:
        assert again.restored
        run_slots(again, out, t0 + 10 * PERIOD_NS, 2, [(0.2, 0.0)])
        seqs = [decode(s.payload, TrackFrame).seq for s in sub.drain()]
        assert seqs and min(seqs) > published, (seqs, published)
    finally:
        again.close()


def test_detection_seq_gaps_are_counted_as_frames_lost_upstream(tmp_path: Path) -> None:
    bus = MemoryBus()
    svc = make(bus, tmp_path)
    out = MemoryTransport(bus)
    try:
        pub = out.publisher(keys.detections_key("hq", "a"))
        t0 = (time.time_ns() // PERIOD_NS) * PERIOD_NS - 30 * PERIOD_NS
        for k, seq in enumerate([10, 11, 14, 15, 20]):  # 2 + 4 frames never arrived
            pub.put(det("a", t0 + k * PERIOD_NS, [(0.0, 0.0)], seq=seq))
        svc.poll(0.01)
        pub.put(det("a", t0 + 6 * PERIOD_NS, [(0.0, 0.0)], seq=1))  # the source restarted: not a loss
        svc.poll(0.01)
        assert prom(svc, "spb_tracker_upstream_lost_frames_total", sensor="a") == 6
        health = svc._health()
        assert health["drops"]["upstream_lost"] == 6
        assert "6 frames lost upstream" in health["sensors"]["a"].detail
    finally:
        svc.close()


def send_stopped_interval(pub_t: MemoryTransport, first_ns: int, live_ns: int, n: int = 12) -> None:
    """What a stopped tracker finds on resuming: ``n`` slots of both sensors from ``first_ns`` on (sent during the
    stop), then one live slot at ``live_ns``."""
    pubs = {s: pub_t.publisher(keys.detections_key("hq", s)) for s in ("a", "b")}
    for k in range(n):
        for s in ("a", "b"):
            pubs[s].put(det(s, first_ns + k * PERIOD_NS, [(0.1 * k, 0.0)], seq=10 + k))
    for s in ("a", "b"):
        pubs[s].put(det(s, live_ns, [(1.5, 0.0)], seq=30))


def test_after_the_loop_was_suspended_the_backlog_is_shed_not_replayed(tmp_path: Path) -> None:
    bus = MemoryBus()
    svc = make(bus, tmp_path, max_lag_s=0.3)
    out = MemoryTransport(bus)
    sub = out.subscribe(keys.tracks_key("hq"), "fifo", 1000)
    try:
        now_slot = (time.time_ns() // PERIOD_NS) * PERIOD_NS
        run_slots(svc, out, now_slot - 3 * PERIOD_NS, 3, [(0.0, 0.0)])
        sub.drain()
        time.sleep(1.5)  # the loop is away (SIGSTOP, a stalled host): nothing is handled meanwhile
        # What arrives on resuming: the frames sent during the stop (old stamps), then live ones.
        live = (time.time_ns() // PERIOD_NS) * PERIOD_NS
        send_stopped_interval(out, now_slot + 1 * PERIOD_NS, live)
        for _ in range(5):
            svc.poll(0.05)
        frames = [decode(s.payload, TrackFrame) for s in sub.drain()]
        replayed = [f for f in frames if f.stamp_ns < live - 500_000_000]
        assert len(replayed) <= 2, f"{len(replayed)} slots of the stopped interval replayed"
        assert any(f.stamp_ns >= live for f in frames)
        assert svc.drops.get("backlog", 0) + svc.drops.get("late", 0) >= 18
    finally:
        svc.close()


def test_a_stop_between_two_inputs_of_one_turn_sheds_the_backlog(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The loop stopped (SIGSTOP) after the first input of a turn, not while it waited for input: the frames sent
    during the stop are shed all the same, not tracked and published slot by slot. (A fault test of a real SIGSTOP
    replayed 10 old slots in about one run of four when the stop fell inside a turn.)"""
    bus = MemoryBus()
    svc = make(bus, tmp_path, max_lag_s=0.3)
    out = MemoryTransport(bus)
    sub = out.subscribe(keys.tracks_key("hq"), "fifo", 1000)
    try:
        now_slot = (time.time_ns() // PERIOD_NS) * PERIOD_NS
        run_slots(svc, out, now_slot - 30 * PERIOD_NS, 3, [(0.0, 0.0)])
        sub.drain()
        # Frames of the stopped interval (2.5-1.4 s old), then a live one, all waiting when the loop runs again.
        send_stopped_interval(out, now_slot - 25 * PERIOD_NS, now_slot)
        # The stop: five seconds pass on the monotonic clock right after the turn's first input is handled.
        away_s = [0.0]
        real_monotonic = time.monotonic
        monkeypatch.setattr(time, "monotonic", lambda: real_monotonic() + away_s[0])
        handle = svc.handle_sample

        def handle_then_stop(sample: Any) -> None:
            handle(sample)
            away_s[0] = 5.0

        monkeypatch.setattr(svc, "handle_sample", handle_then_stop)
        svc.poll(0.05)
        monkeypatch.setattr(svc, "handle_sample", handle)
        for _ in range(3):
            svc.poll(0.05)
        frames = [decode(s.payload, TrackFrame) for s in sub.drain()]
        replayed = [f for f in frames if f.stamp_ns < now_slot - 500_000_000]
        assert len(replayed) <= 1, f"{len(replayed)} slots of the stopped interval replayed"
        assert svc.drops.get("backlog", 0) + svc.drops.get("late", 0) >= 20
    finally:
        svc.close()


def test_idle_steps_follow_the_inputs_timeline_when_stamps_lag_the_host_clock(tmp_path: Path) -> None:
    """Sensors whose stamps lag the host clock (a replay fallen behind, a slow sensor clock) by more than the idle
    step: a quiet spell must not release slots ahead of their stamps, or every later input would be late."""
    bus = MemoryBus()
    svc = make(bus, tmp_path, idle_step_s=0.2, sensor_timeout_s=0.5)
    pub_t = MemoryTransport(bus)
    pubs = {s: pub_t.publisher(keys.detections_key("hq", s)) for s in ("a", "b")}
    lag_ns = 3_000_000_000
    seq = 0

    def burst(n: int) -> None:
        nonlocal seq
        for _ in range(n):
            seq += 1
            stamp = time.time_ns() - lag_ns
            for s in ("a", "b"):
                pubs[s].put(det(s, stamp, [(1.0, 2.0)], seq=seq))
            svc.poll(0.01)
            time.sleep(0.1)

    try:
        burst(5)
        # A quiet spell longer than the idle step: empty steps run.
        quiet_until = time.monotonic() + 1.0
        while time.monotonic() < quiet_until:
            svc.poll(0.05)
        out_before = svc.frames_out
        late_before = svc.drops["late"]
        burst(8)
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            svc.poll(0.05)
        assert svc.drops["late"] == late_before, svc.drops
        assert svc.frames_out > out_before
        assert svc.tracker.stamp_ns is not None and svc.tracker.stamp_ns >= time.time_ns() - lag_ns - 5_000_000_000
    finally:
        svc.close()
