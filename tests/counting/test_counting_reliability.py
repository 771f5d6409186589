"""Counting under bad clocks, tracker restarts and crashes: stamps never move its clock, totals never go back."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from services.counting.core import SiteCounter
from services.counting.history import SqliteHistory
from services.counting.service import CountingService, CountingServiceConfig
from shared.codec import encode
from shared.config import MetricsConfig, SiteConfig
from shared.messages import EventKind, HealthStatus, Track, TrackFrame, TrackState
from shared.transport_memory import MemoryBus, MemoryTransport

DAY_NS = 86_400 * 1_000_000_000
DT_NS = 100_000_000

SITE = SiteConfig.model_validate(
    {
        "site": "hq",
        "timezone": "Europe/Berlin",
        "lines": [{"id": "door", "a": [0.0, -2.0], "b": [0.0, 2.0]}],
        "zones": [{"id": "hall", "polygon": [[-6.0, -3.0], [-1.0, -3.0], [-1.0, 3.0], [-6.0, 3.0]]}],
    }
)


def track(tid: int, x: float) -> Track:
    return Track(
        id=tid,
        state=TrackState.ACTIVE,
        box=(x, 0.0, 0.85, 0.5, 0.5, 1.7, 0.0),
        velocity_mps=(0.0, 0.0),
        acceleration_mps2=(0.0, 0.0),
        score=0.9,
        age_s=1.0,
        hits=5,
        since_update_s=0.0,
    )


def crossing_frames(tid: int, stamp0_ns: int, seq0: int, steps: int = 12) -> list[TrackFrame]:
    """Track ``tid`` walks from x = 3 to x = -3 (one 'in') in ``steps`` frames, 0.1 s apart."""
    return [
        TrackFrame(
            site="hq",
            stamp_ns=stamp0_ns + k * DT_NS,
            seq=seq0 + k,
            tracks=[track(tid, 3.0 - 6.0 * k / (steps - 1))],
        )
        for k in range(steps)
    ]


def make(tmp_path: Path, **overrides: object) -> CountingService:
    fields: dict[str, object] = {
        "sites": [],
        "state_path": tmp_path / "state.json",
        "history_path": tmp_path / "history.sqlite",
        "metrics": MetricsConfig(enabled=False),
        **overrides,
    }
    cfg = CountingServiceConfig.model_validate(fields)
    return CountingService(cfg, [SITE], MemoryTransport(MemoryBus()))


def drops(svc: CountingService, reason: str) -> float:
    value = svc.ctx.registry.get_sample_value("spb_counting_drops_total", {"reason": reason})
    return value or 0.0


def door_in(svc: CountingService) -> int:
    return int(svc.counts()["sites"]["hq"]["lines"]["door"]["in"])


def test_a_frame_stamped_a_day_ahead_is_dropped_and_neither_resets_nor_freezes_counting(tmp_path: Path) -> None:
    svc = make(tmp_path)
    try:
        now = time.time_ns()
        for f in crossing_frames(1, now - 2_000_000_000, 1):
            svc.handle_frame(encode(f))
        assert door_in(svc) == 1
        period = svc.counts()["sites"]["hq"]["period"]
        # One valid frame a day ahead (a sensor clock that jumped, a replay stamping the wrong day).
        bad = TrackFrame(site="hq", stamp_ns=now + DAY_NS, seq=13, tracks=[track(1, -3.0)])
        assert svc.handle_frame(encode(bad)) == []
        assert drops(svc, "clock") == 1
        assert svc.counts()["sites"]["hq"]["period"] == period  # no new day
        assert door_in(svc) == 1  # totals not reset
        # Later real frames are still counted: a second person crosses.
        for f in crossing_frames(2, now - 2_000_000_000 + 12 * DT_NS, 14):
            svc.handle_frame(encode(f))
        assert door_in(svc) == 2
        assert drops(svc, "stale") == 0
        svc.save_state()
        last = svc.counts()["sites"]["hq"]["last_stamp_ns"]
        assert last is not None and last <= time.time_ns() + 2_000_000_000
        # The drop shows in health, with the site degraded and a reason naming the clock.
        health = svc.ctx.health.message()
        assert health.drops["clock"] == 1
        assert health.status == HealthStatus.DEGRADED and "clock" in health.detail
    finally:
        svc.close()


def test_a_frame_from_the_past_is_dropped_as_clock_and_an_older_one_in_window_as_stale(tmp_path: Path) -> None:
    svc = make(tmp_path)
    try:
        now = time.time_ns()
        frames = crossing_frames(1, now - 2_000_000_000, 1)
        for f in frames[:6]:
            svc.handle_frame(encode(f))
        svc.handle_frame(encode(TrackFrame(site="hq", stamp_ns=now - DAY_NS, seq=7, tracks=[track(1, -3.0)])))
        assert drops(svc, "clock") == 1
        # A repeated, older frame of the same tracker run (seq going on, stamp going back): stale.
        svc.handle_frame(encode(frames[2].model_copy(update={"seq": 8})))
        assert drops(svc, "stale") == 1
        for f in frames[6:]:
            svc.handle_frame(encode(f.model_copy(update={"seq": f.seq + 3})))
        assert door_in(svc) == 1
    finally:
        svc.close()


def test_a_restarted_tracker_with_a_lower_seq_and_earlier_stamps_does_not_freeze_counting(tmp_path: Path) -> None:
    svc = make(tmp_path)
    try:
        now = time.time_ns()
        # The tracker ran 1.5 s ahead (inside the accepted window), then restarts with a corrected clock.
        for f in crossing_frames(1, now + 1_500_000_000 - 12 * DT_NS, 500):
            svc.handle_frame(encode(f))
        assert door_in(svc) == 1
        for f in crossing_frames(2, time.time_ns() - 12 * DT_NS, 1):
            svc.handle_frame(encode(f))
        assert door_in(svc) == 2
        assert drops(svc, "stale") == 0
    finally:
        svc.close()


def test_the_lag_gauge_shows_a_frame_that_arrives_before_its_stamp(tmp_path: Path) -> None:
    svc = make(tmp_path)
    try:
        svc.handle_frame(encode(TrackFrame(site="hq", stamp_ns=time.time_ns() + 1_000_000_000, seq=1)))
        svc.tick()
        svc._update_metrics()
        lag = svc.ctx.registry.get_sample_value("spb_counting_lag_seconds", {"site": "hq"})
        assert lag is not None and -1.5 < lag < -0.5
    finally:
        svc.close()


def test_the_day_rolls_over_on_the_host_clock_never_on_a_stamp() -> None:
    # 2023-11-14 22:50 UTC is 23:50 in Berlin; local midnight comes 10 minutes later.
    t0 = 1_700_002_200_000_000_000
    c = SiteCounter(SITE)
    c.check_reset(t0)
    for f in crossing_frames(1, t0, 1):
        c.process(f)
    assert c.line_totals["door"].n_in == 1
    # A frame stamped after midnight while the host clock still says 23:50: no new day.
    c.process(TrackFrame(site="hq", stamp_ns=t0 + 11 * 60 * 1_000_000_000, seq=20))
    assert c.line_totals["door"].n_in == 1 and c.period == "2023-11-14"
    # The host clock passes midnight: a new day, whatever the stamps.
    assert c.check_reset(t0 + 11 * 60 * 1_000_000_000)
    assert c.line_totals["door"].n_in == 0 and c.period == "2023-11-15"


def test_a_state_file_from_the_future_is_restored_without_its_time(tmp_path: Path) -> None:
    """A state saved after a bad frame (time a day ahead, the next day's period) must not freeze the restart."""
    now = time.time_ns()
    poisoned = SiteCounter(SITE)
    for f in crossing_frames(1, now - 2_000_000_000, 1):
        poisoned.process(f)
    poisoned.last_stamp_ns = now + DAY_NS
    state = poisoned.state_dict()
    (tmp_path / "state.json").write_text(json.dumps({"version": 1, "saved_ns": now + DAY_NS, "sites": {"hq": state}}))
    svc = make(tmp_path, history_path=None)
    try:
        assert door_in(svc) == 1
        last = svc.counts()["sites"]["hq"]["last_stamp_ns"]
        assert last is None or last <= time.time_ns()
        for f in crossing_frames(2, time.time_ns() - 12 * DT_NS, 1):
            svc.handle_frame(encode(f))
        assert door_in(svc) == 2 and drops(svc, "stale") == 0
    finally:
        svc.close()


def test_live_totals_survive_a_crash_right_after_a_crossing_and_no_count_is_reused(tmp_path: Path) -> None:
    """No clean stop, no periodic save: the restarted service's totals equal its history, the next count goes on."""
    first = make(tmp_path)
    now = time.time_ns()
    events = []
    for f in crossing_frames(1, now - 3_000_000_000, 1):
        events += first.handle_frame(encode(f))
    assert [e.count for e in events if e.kind == EventKind.LINE_CROSS] == [1]
    # A crash: the process dies without close() or save_state(); only what is on disk survives.
    first.history = None
    second = make(tmp_path)
    try:
        assert door_in(second) == 1
        later = []
        for f in crossing_frames(2, time.time_ns() - 1_500_000_000, 13):
            later += second.handle_frame(encode(f))
        assert [e.count for e in later if e.kind == EventKind.LINE_CROSS] == [2]
        assert second.history is not None
        stored = [e for e in second.history.events("hq", 0, 2**62) if e.kind == EventKind.LINE_CROSS]
        assert [e.count for e in stored] == [1, 2]
    finally:
        second.close()
    first.ctx.close()


def test_history_and_state_are_one_transaction(tmp_path: Path) -> None:
    store = SqliteHistory(tmp_path / "h.sqlite")
    c = SiteCounter(SITE)
    events = []
    for f in crossing_frames(1, time.time_ns(), 1):
        events += c.process(f)
    store.record_events(events, state=json.dumps({"hq": c.state_dict()}))
    store.close()
    reopened = SqliteHistory(tmp_path / "h.sqlite")
    saved = reopened.load_state()
    assert saved is not None and json.loads(saved)["hq"]["lines"]["door"] == [1, 0]
    reopened.close()


@pytest.mark.parametrize("congestion_of", ["occupancy", "events"])
def test_live_outputs_never_block_on_a_slow_subscriber(tmp_path: Path, congestion_of: str) -> None:
    bus = MemoryBus()
    transport = MemoryTransport(bus)
    seen: dict[str, str] = {}
    real_publisher = transport.publisher

    def publisher(key: str, congestion: str = "block"):  # type: ignore[no-untyped-def]
        seen[key] = congestion
        return real_publisher(key, congestion)  # type: ignore[arg-type]

    transport.publisher = publisher  # type: ignore[method-assign]
    cfg = CountingServiceConfig(
        sites=[], state_path=tmp_path / "s.json", history_path=None, metrics=MetricsConfig(enabled=False)
    )
    svc = CountingService(cfg, [SITE], transport)
    try:
        part = "/zones/" if congestion_of == "occupancy" else "/events/"
        chosen = {c for k, c in seen.items() if part in k}
        assert chosen == {"drop"}
    finally:
        svc.close()


def test_health_is_ok_while_frames_flow_and_degraded_when_the_tracker_clock_jumps(tmp_path: Path) -> None:
    svc = make(tmp_path)
    try:
        for seq in range(1, 6):
            svc.handle_frame(encode(TrackFrame(site="hq", stamp_ns=time.time_ns() - 50_000_000, seq=seq)))
        health = svc.ctx.health.message()
        assert health.status == HealthStatus.OK, health.detail
        assert health.drops == dict.fromkeys(health.drops, 0) and "clock" in health.drops
        # The tracker's stamps jump 1.5 s ahead: still accepted (inside the window), but its clock is suspect.
        svc.handle_frame(encode(TrackFrame(site="hq", stamp_ns=time.time_ns() + 1_500_000_000, seq=6)))
        health = svc.ctx.health.message()
        assert health.status == HealthStatus.DEGRADED and "jumped" in health.detail, health.detail
        assert door_in(svc) == 0 and drops(svc, "clock") == 0
    finally:
        svc.close()


def test_many_stale_frames_degrade_health_with_the_reason(tmp_path: Path) -> None:
    svc = make(tmp_path)
    try:
        now = time.time_ns()
        svc.handle_frame(encode(TrackFrame(site="hq", stamp_ns=now, seq=100)))
        svc.ctx.health.message()  # drops are judged over a window: this is its start
        for seq in range(101, 111):  # seq goes on, stamps go back: a confused tracker, not a restart
            svc.handle_frame(encode(TrackFrame(site="hq", stamp_ns=now - 500_000_000, seq=seq)))
        health = svc.ctx.health.message()
        assert health.drops["stale"] == 10 and drops(svc, "stale") == 10
        assert health.status == HealthStatus.DEGRADED and "stale 10" in health.detail, health.detail
    finally:
        svc.close()
