"""Counting rules on scripted trajectories: exact counts for lingering, zig-zag, groups, restarts, resets."""

from __future__ import annotations

import json

import pytest

from services.counting.core import CountingOptions, ResetSchedule, SiteCounter
from services.counting.history import SqliteHistory, rows_to_csv
from shared.config import SiteConfig
from shared.messages import Event, EventKind, Track, TrackFrame, TrackState

T0_NS = 1_700_000_000_000_000_000  # 2023-11-14T22:13:20Z
DT_NS = 100_000_000

SITE = SiteConfig.model_validate(
    {
        "site": "hq",
        "timezone": "Europe/Berlin",
        # Line along +y at x = 0: right of a->b is x > 0, so walking from +x to -x is "in".
        "lines": [{"id": "door", "a": [0.0, -2.0], "b": [0.0, 2.0]}],
        "zones": [{"id": "hall", "polygon": [[-6.0, -3.0], [-1.0, -3.0], [-1.0, 3.0], [-6.0, 3.0]], "limit": 2}],
    }
)


def track(tid: int, x: float, y: float, state: TrackState = TrackState.ACTIVE) -> Track:
    return Track(
        id=tid,
        state=state,
        box=(x, y, 0.85, 0.5, 0.5, 1.7, 0.0),
        velocity_mps=(0.0, 0.0),
        acceleration_mps2=(0.0, 0.0),
        score=0.9,
        age_s=1.0,
        hits=5,
        since_update_s=0.0,
    )


def frame(i: int, tracks: list[Track], t0_ns: int = T0_NS) -> TrackFrame:
    return TrackFrame(site="hq", stamp_ns=t0_ns + i * DT_NS, seq=i, tracks=tracks)


def run(
    counter: SiteCounter,
    paths: dict[int, list[tuple[float, float]]],
    start: int = 0,
    state: TrackState = TrackState.ACTIVE,
) -> list[Event]:
    n = max(len(p) for p in paths.values())
    events: list[Event] = []
    for i in range(n):
        tracks = [track(tid, *p[i], state=state) for tid, p in paths.items() if i < len(p)]
        events += counter.process(frame(start + i, tracks))
    return events


def walk(x0: float, x1: float, y: float = 0.0, steps: int = 20) -> list[tuple[float, float]]:
    return [(x0 + (x1 - x0) * k / (steps - 1), y) for k in range(steps)]


def crossings(events: list[Event]) -> list[tuple[int | None, str | None]]:
    return [(e.track_id, e.direction) for e in events if e.kind == EventKind.LINE_CROSS]


def test_straight_crossing_in_and_out() -> None:
    c = SiteCounter(SITE)
    ev = run(c, {1: walk(3.0, -3.0), 2: walk(-3.0, 3.0, y=1.0)})
    assert sorted(crossings(ev)) == [(1, "in"), (2, "out")]
    assert (c.line_totals["door"].n_in, c.line_totals["door"].n_out) == (1, 1)


def test_lingering_on_the_line_counts_once() -> None:
    # Walk up to the line, stand on it jittering by +-0.2 m for 10 s, then go through.
    path = walk(2.0, 0.1, steps=10)
    path += [(0.2 * (-1) ** k, 0.0) for k in range(100)]
    path += walk(-0.1, -2.0, steps=10)
    c = SiteCounter(SITE)
    assert crossings(run(c, {7: path})) == [(7, "in")]


def test_zigzag_across_the_line_counts_net_crossings_only() -> None:
    # Zig-zag by +-0.25 m (inside the 0.3 m band) several times, then back out where it came from: no count.
    path = walk(2.0, 0.25, steps=8) + [(0.25 * (-1) ** k, 0.0) for k in range(30)] + walk(0.25, 2.0, steps=8)
    c = SiteCounter(SITE)
    assert crossings(run(c, {3: path})) == []
    # Wider zig-zag: fully across and back twice -> in, out, in, out (real crossings).
    c2 = SiteCounter(SITE)
    wide = walk(1.0, -1.0, steps=5) + walk(-1.0, 1.0, steps=5) + walk(1.0, -1.0, steps=5) + walk(-1.0, 1.0, steps=5)
    assert crossings(run(c2, {4: wide})) == [(4, "in"), (4, "out"), (4, "in"), (4, "out")]


def test_no_hysteresis_flickers() -> None:
    path = walk(2.0, 0.1, steps=10) + [(0.2 * (-1) ** k, 0.0) for k in range(10)]
    c = SiteCounter(SITE, CountingOptions(line_band_m=0.0))
    assert len(crossings(run(c, {1: path}))) == 9  # the band is what prevents this


def test_group_crossing_side_by_side() -> None:
    group = {tid: walk(3.0, -3.0, y=-1.5 + 0.5 * tid) for tid in range(6)}
    c = SiteCounter(SITE)
    ev = run(c, group)
    assert sorted(crossings(ev)) == [(tid, "in") for tid in range(6)]


def test_passing_beside_the_line_end_is_not_a_crossing() -> None:
    c = SiteCounter(SITE)
    assert crossings(run(c, {1: walk(3.0, -3.0, y=2.5)})) == []


def test_only_active_tracks_count() -> None:
    c = SiteCounter(SITE)
    assert run(c, {1: walk(3.0, -3.0)}, state=TrackState.CANDIDATE) == []
    assert run(c, {2: walk(3.0, -3.0)}, start=100, state=TrackState.LOST) == []
    assert c.line_totals["door"].n_in == 0


def test_zone_enter_exit_dwell_and_limit() -> None:
    c = SiteCounter(SITE)
    events: list[Event] = []
    # Three people walk into the hall (limit 2), stay 5 s, two leave.
    paths = {tid: walk(-0.5, -3.0, y=tid - 1.0, steps=10) + [(-3.0, tid - 1.0)] * 50 for tid in range(3)}
    events += run(c, paths)
    assert c.occupancy_ids("hall") == [0, 1, 2]
    kinds = [e.kind for e in events]
    assert kinds.count(EventKind.ZONE_ENTER) == 3
    limit = [e for e in events if e.kind == EventKind.OCCUPANCY_LIMIT]
    assert len(limit) == 1 and limit[0].count == 3 and limit[0].detail.startswith("exceeded")
    leave = {tid: walk(-3.0, 0.5, y=tid - 1.0, steps=10) for tid in range(2)}
    leave[2] = [(-3.0, 1.0)] * 10
    ev2 = run(c, leave, start=60)
    exits = [e for e in ev2 if e.kind == EventKind.ZONE_EXIT]
    assert sorted(e.track_id for e in exits) == [0, 1]  # type: ignore[type-var]
    # Entered at frame 6..7 (x < -1 from step 2 of 10 on), exited after frame 60 + a few: dwell about 5.5-6 s.
    assert all(5.0 < (e.dwell_s or 0) < 7.0 for e in exits)
    cleared = [e for e in ev2 if e.kind == EventKind.OCCUPANCY_LIMIT]
    assert len(cleared) == 1 and cleared[0].detail.startswith("cleared")
    assert c.occupancy(0)[0].count == 1
    assert c.zone_totals["hall"].max_occupancy == 3


def test_zone_boundary_jitter_is_one_visit_and_lost_tracks_leave() -> None:
    c = SiteCounter(SITE)
    # Jitter across the hall's edge at x = -1 by +-0.2 m: one enter, no exit.
    path = [(-1.0 + 0.2 * (-1) ** k, 0.0) for k in range(40)]
    ev = run(c, {5: path})
    assert [e.kind for e in ev] == [EventKind.ZONE_ENTER]
    # The track stays published but lost: it keeps its zone for absent_exit_s (2 s), then leaves.
    lost = track(5, *path[-1], state=TrackState.LOST)
    later = []
    for i in range(40, 80):
        later += c.process(frame(i, [lost]))
    exits = [e for e in later if e.kind == EventKind.ZONE_EXIT]
    assert len(exits) == 1 and exits[0].stamp_ns - (T0_NS + 39 * DT_NS) > 2_000_000_000


def test_deleted_track_leaves_its_zone_at_once() -> None:
    """A track the tracker stops publishing was deleted: occupancy must not keep it."""
    c = SiteCounter(SITE)
    run(c, {5: [(-3.0, 0.0)] * 10, 6: [(-3.5, 0.5)] * 10})
    ev = c.process(frame(10, [track(6, -3.5, 0.5)]))
    exits = [e for e in ev if e.kind == EventKind.ZONE_EXIT]
    assert [e.track_id for e in exits] == [5]
    assert exits[0].stamp_ns == T0_NS + 10 * DT_NS


def test_restart_mid_crossing_keeps_exact_counts() -> None:
    """A counter restored from its state in the middle of a crossing counts it exactly once."""
    paths = {1: walk(3.0, -3.0, steps=40), 2: walk(-3.0, 3.0, y=1.0, steps=40)}
    reference = SiteCounter(SITE)
    ref_events = run(reference, paths)

    first = SiteCounter(SITE)
    half = {k: v[:20] for k, v in paths.items()}  # both people are inside the band around step 20
    ev_a = run(first, half)
    state = json.loads(json.dumps(first.state_dict()))
    second = SiteCounter(SITE)
    second.load_state(state)
    ev_b = run(second, {k: v[20:] for k, v in paths.items()}, start=20)
    assert crossings(ev_a + ev_b) == crossings(ref_events)
    assert second.line_totals["door"] == reference.line_totals["door"]


def test_state_of_another_site_or_version_is_refused() -> None:
    c = SiteCounter(SITE)
    state = c.state_dict()
    with pytest.raises(ValueError, match="version"):
        c.load_state({**state, "version": 99})
    with pytest.raises(ValueError, match="site"):
        c.load_state({**state, "site": "other"})


def test_daily_reset_at_local_midnight() -> None:
    # 2023-11-14 22:50 UTC is 23:50 in Berlin; local midnight comes 10 minutes later.
    t0 = 1_700_002_200_000_000_000
    # The service calls check_reset with its host clock (see test_counting_reliability for stamps vs host time).
    c = SiteCounter(SITE, schedule=ResetSchedule(period="daily", at="00:00"))
    assert not c.check_reset(t0)
    c.process(TrackFrame(site="hq", stamp_ns=t0, tracks=[track(1, 3.0, 0.0)]))
    c.process(TrackFrame(site="hq", stamp_ns=t0 + DT_NS, tracks=[track(1, -3.0, 0.0)]))
    assert c.line_totals["door"].n_in == 1
    nine_min = 9 * 60 * 1_000_000_000
    assert not c.check_reset(t0 + nine_min)
    assert c.line_totals["door"].n_in == 1 and c.period == "2023-11-14"
    assert c.check_reset(t0 + nine_min + 61_000_000_000)
    assert c.line_totals["door"].n_in == 0 and c.period == "2023-11-15"


def test_reset_schedule_validation() -> None:
    with pytest.raises(ValueError):
        ResetSchedule(at="25:00")
    with pytest.raises(ValueError):
        ResetSchedule.model_validate({"period": "weekly"})


def test_history_aggregates_match_events(tmp_path) -> None:  # type: ignore[no-untyped-def]
    c = SiteCounter(SITE)
    store = SqliteHistory(tmp_path / "history.sqlite")
    all_events: list[Event] = []
    # 30 people over 3 minutes, alternating direction, each crossing in 2 s.
    for p in range(30):
        start = p * 60  # a new person every 6 s
        x0, x1 = (3.0, -3.0) if p % 3 else (-3.0, 3.0)
        ev = run(c, {100 + p: walk(x0, x1, steps=20)}, start=start)
        store.record_events(ev)
        all_events += ev
    cross = [e for e in all_events if e.kind == EventKind.LINE_CROSS]
    assert len(cross) == 30
    rows = store.aggregates("hq", "minute", 0, 2**40, kind="line", target="door")
    assert sum(r.n_in for r in rows) == sum(1 for e in cross if e.direction == "in") == 20
    assert sum(r.n_out for r in rows) == 10
    for r in rows:
        in_bucket = [e for e in cross if r.bucket_s <= e.stamp_ns // 10**9 < r.bucket_s + 60]
        assert r.n_in == sum(1 for e in in_bucket if e.direction == "in")
        assert r.n_out == sum(1 for e in in_bucket if e.direction == "out")
    hours = store.aggregates("hq", "hour", 0, 2**40, kind="line")
    assert sum(r.n_in for r in hours) == 20
    zone_rows = store.aggregates("hq", "minute", 0, 2**40, kind="zone", target="hall")
    enters = sum(1 for e in all_events if e.kind == EventKind.ZONE_ENTER)
    assert enters > 0 and sum(r.n_enter for r in zone_rows) == enters
    assert len(store.events("hq", 0, 2**62)) == len(all_events)
    text = rows_to_csv(rows)
    assert text.splitlines()[0].startswith("site,kind,target,resolution,bucket_s,n_in,n_out")
    assert len(text.splitlines()) == len(rows) + 1
    store.close()
    reopened = SqliteHistory(tmp_path / "history.sqlite")
    assert reopened.aggregates("hq", "minute", 0, 2**40, kind="line") == rows
    reopened.close()


def test_a_crossing_made_before_the_track_is_active_counts_once_it_is() -> None:
    # Born a candidate outside the band (x = 0.6), crossing while still a candidate, active only inside the room.
    path = walk(0.6, -1.5, steps=12)
    for sides_from_candidates, expected in ((True, 1), (False, 0)):
        counter = SiteCounter(SITE, CountingOptions(line_sides_from_candidates=sides_from_candidates))
        events = []
        for i, (x, y) in enumerate(path):
            state = TrackState.CANDIDATE if x > -0.5 else TrackState.ACTIVE
            events += counter.process(frame(i, [track(7, x, y, state=state)]))
        crossings = [e for e in events if e.kind == EventKind.LINE_CROSS]
        assert len(crossings) == expected
        if expected:
            assert crossings[0].direction == "in" and counter.line_totals["door"].n_in == 1


def test_a_candidate_that_never_becomes_active_counts_nothing() -> None:
    counter = SiteCounter(SITE)
    events = run(counter, {3: walk(1.0, -1.0)}, state=TrackState.CANDIDATE)
    assert not [e for e in events if e.kind == EventKind.LINE_CROSS]
    # ... and a pending crossing survives a restart of the counter.
    counter = SiteCounter(SITE)
    run(counter, {4: walk(1.0, -1.0)}, state=TrackState.CANDIDATE)
    restored = SiteCounter(SITE)
    restored.load_state(json.loads(json.dumps(counter.state_dict())))
    events = restored.process(frame(30, [track(4, -1.0, 0.0)]))
    assert [e.direction for e in events if e.kind == EventKind.LINE_CROSS] == ["in"]


def test_a_track_lost_in_the_doorway_hands_its_side_to_its_successor() -> None:
    # Track 1 walks in from x = +3 and is lost at x = 0.1 (inside the band); track 2 appears 0.5 s later at x = 0.0
    # and walks on to x = -3: one person, one "in".
    c = SiteCounter(SITE)
    first = walk(3.0, 0.1, steps=15)
    ev = run(c, {1: first})
    ev += run(c, {9: [(5.0, 5.0)] * 5}, start=15)  # 0.5 s without either track
    ev += run(c, {2: walk(0.0, -3.0, steps=15)}, start=20)
    assert crossings(ev) == [(2, "in")]
    assert c.line_totals["door"].n_in == 1
    # A second successor of the same vanished track inherits nothing (one handover per track).
    ev = run(c, {3: walk(0.05, -3.0, steps=15)}, start=35)
    assert crossings(ev) == []


def test_no_handover_when_far_late_same_side_or_disabled() -> None:
    base = walk(3.0, 0.1, steps=15)
    cases = {
        "far": (walk(0.0, -3.0, y=1.8, steps=15), 20, CountingOptions(line_handover_m=1.0)),
        "late": (walk(0.0, -3.0, steps=15), 50, CountingOptions()),
        "same side": (walk(0.0, 3.0, steps=15), 20, CountingOptions()),
        "disabled": (walk(0.0, -3.0, steps=15), 20, CountingOptions(line_handover_s=0.0)),
    }
    for name, (succ, start, opts) in cases.items():
        c = SiteCounter(SITE, opts)
        ev = run(c, {1: base})
        ev += run(c, {2: succ}, start=start)
        assert crossings(ev) == [], name
    # Born outside the line's segment (beyond its end): no handover either.
    c = SiteCounter(SITE)
    ev = run(c, {1: walk(3.0, 0.1, y=1.9, steps=15)})
    ev += run(c, {2: walk(0.0, -3.0, y=2.5, steps=15)}, start=20)
    assert crossings(ev) == []


def test_handover_state_survives_a_restart() -> None:
    c = SiteCounter(SITE)
    run(c, {1: walk(3.0, 0.1, steps=15)})
    state = json.loads(json.dumps(c.state_dict()))
    c2 = SiteCounter(SITE)
    c2.load_state(state)
    ev = run(c2, {2: walk(0.0, -3.0, steps=15)}, start=20)
    assert crossings(ev) == [(2, "in")]
