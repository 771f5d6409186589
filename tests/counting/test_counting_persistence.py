"""What counting saves when: totals with every event, per-track memory every ``state_save_s``, and a crash between
two memory saves (a real process SIGKILLed) that neither counts a crossing or a zone entry twice nor loses a total.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from services.counting.core import CountingOptions, SiteCounter
from services.counting.history import SqliteHistory
from services.counting.service import CountingService, CountingServiceConfig
from shared.codec import encode
from shared.config import MetricsConfig, SiteConfig
from shared.messages import Event, EventKind, Track, TrackFrame, TrackState
from shared.transport_memory import MemoryBus, MemoryTransport
from tests.counting.test_counting_core import track as core_track

REPO_ROOT = Path(__file__).resolve().parents[2]
DT_NS = 100_000_000
SITE_DOC = {
    "site": "hq",
    "timezone": "Europe/Berlin",
    # Walking from +x to -x across the door is "in"; the hall is the room behind it.
    "lines": [{"id": "door", "a": [0.0, -2.0], "b": [0.0, 2.0]}],
    "zones": [{"id": "hall", "polygon": [[-6.0, -3.0], [-1.0, -3.0], [-1.0, 3.0], [-6.0, 3.0]]}],
}
SITE = SiteConfig.model_validate(SITE_DOC)


def track(tid: int, x: float, y: float = 0.0, state: TrackState = TrackState.ACTIVE) -> Track:
    return core_track(tid, x, y, state)


def walk(x0: float, x1: float, steps: int = 12) -> list[float]:
    return [x0 + (x1 - x0) * k / (steps - 1) for k in range(steps)]


def service(folder: Path) -> CountingService:
    cfg = CountingServiceConfig.model_validate(
        {
            "sites": [],
            "state_path": str(folder / "state.json"),
            "history_path": str(folder / "history.sqlite"),
            "state_save_s": 3600.0,  # no periodic save during the test: the crash falls between two
            "metrics": MetricsConfig(enabled=False),
            "api": {"enabled": False},
        }
    )
    return CountingService(cfg, [SITE], MemoryTransport(MemoryBus()))


# The process that crashes. It saves its whole memory once (person 1 right of the door, person 3 left of it and
# outside the hall); after that, 1 and 2 cross the door into the hall (2 appears after the save), 3 steps into
# the hall (no side change: only the replay of its entry knows it), and 4 appears and walks up to the door; 3's
# entry is the last event, committed with 4's memory. Then it waits to be killed.
CHILD = """
import sys, time
from pathlib import Path
from shared.codec import encode
from shared.messages import TrackFrame
from tests.counting.test_counting_persistence import service, track, walk, DT_NS

folder, base = Path(sys.argv[1]), int(sys.argv[2])
svc = service(folder)
n = 0
def send(tracks):
    global n
    n += 1
    svc.handle_frame(encode(TrackFrame(site="hq", stamp_ns=base + n * DT_NS, seq=n, tracks=tracks)))
for _ in range(5):
    send([track(1, 3.0), track(3, -0.5, -1.5)])
svc.save_state()  # the last save of the whole memory before the crash
for x in walk(3.0, -3.0):
    send([track(1, x), track(3, -0.5, -1.5)])
for x in walk(3.0, -3.0):
    send([track(1, -3.0), track(2, x, 1.0), track(3, -0.5, -1.5)])
for x3, x4 in zip(walk(-0.5, -1.2, 8), walk(3.0, 0.77, 7) + [0.77]):
    send([track(1, -3.0), track(2, -3.0, 1.0), track(3, x3, -1.5), track(4, x4, -1.0)])
print(n, flush=True)
time.sleep(600)
"""


def test_a_sigkill_between_memory_saves_counts_no_crossing_or_entry_twice_and_misses_none(tmp_path: Path) -> None:
    base = time.time_ns() - 20_000_000_000
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(tmp_path), str(base)],
        env={**os.environ, "PYTHONPATH": str(REPO_ROOT)},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert child.stdout is not None
        line = child.stdout.readline()
        assert line.strip(), child.stderr.read() if child.stderr else ""
        n = int(line)
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(30)
    assert child.returncode == -signal.SIGKILL
    svc = service(tmp_path)
    events: list[Event] = []

    def send(tracks: list[Track]) -> None:
        nonlocal n
        n += 1
        frame = TrackFrame(site="hq", stamp_ns=base + n * DT_NS, seq=n, tracks=tracks)
        events.extend(svc.handle_frame(encode(frame), received_ns=frame.stamp_ns + 10_000_000))

    try:
        counts = svc.counts()["sites"]["hq"]
        assert counts["lines"]["door"] == {"in": 2, "out": 0}
        assert counts["zones"]["hall"]["occupancy"] == 3 and counts["zones"]["hall"]["enters"] == 3
        # 1, 2 and 3 stand in the hall: memory from before their crossings or entry would count them again. 4 is
        # seen past the door (its crossing frame died with the process): its memory from the last event knows
        # where it was, so it counts, once.
        for _ in range(5):
            send([track(1, -3.0), track(2, -3.0, 1.0), track(3, -1.2, -1.5), track(4, -0.6, -1.0)])
        assert [(e.kind, e.track_id, e.direction, e.count) for e in events] == [(EventKind.LINE_CROSS, 4, "in", 3)], (
            events
        )
        events.clear()
        # Person 1 walks back out: the memory after the replay knows its side, the exit counts once.
        for x in walk(-3.0, 3.0):
            send([track(1, x), track(2, -3.0, 1.0), track(3, -1.2, -1.5), track(4, -0.6, -1.0)])
        kinds = sorted((e.kind.value, e.direction or "") for e in events)
        assert kinds == [("line_cross", "out"), ("zone_exit", "")], kinds
        counts = svc.counts()["sites"]["hq"]
        assert counts["lines"]["door"] == {"in": 3, "out": 1}
        assert counts["zones"]["hall"]["enters"] == 3 and counts["zones"]["hall"]["occupancy"] == 2
        assert svc.history is not None
        stored = [e for e in svc.history.events("hq", 0, 2**62) if e.kind == EventKind.LINE_CROSS]
        assert [(e.direction, e.count) for e in stored] == [("in", 1), ("in", 2), ("in", 3), ("out", 1)]
    finally:
        svc.close()


def test_each_event_commits_the_totals_and_the_memory_only_on_the_periodic_save(tmp_path: Path) -> None:
    svc = service(tmp_path)
    try:
        now = time.time_ns() - 5_000_000_000
        for k, x in enumerate(walk(3.0, -3.0)):
            svc.handle_frame(encode(TrackFrame(site="hq", stamp_ns=now + k * DT_NS, seq=k + 1, tracks=[track(1, x)])))
        assert svc.history is not None
        head = json.loads(svc.history.load_state() or "{}")
        assert head["sites"]["hq"]["lines"]["door"] == [1, 0] and "tracks" not in head["sites"]["hq"]
        before = svc.history.load_tracks()
        svc.save_state()
        saved = svc.history.load_tracks()
        assert saved is not None and saved != before
        text, mark = saved
        assert "1" in json.loads(text)["sites"]["hq"]["tracks"]
        assert svc.history.events_after(mark) == []  # the memory includes every stored event
    finally:
        svc.close()


def test_replayed_memory_equals_the_memory_of_a_counter_that_never_stopped() -> None:
    """Any save point: the saved memory plus the events counted after it gives every track's sides and zones."""
    t0 = 1_700_000_000_000_000_000
    paths = {
        1: walk(3.0, -3.0, 30),
        2: walk(-3.0, 3.0, 30),
        3: [3.0] * 10 + walk(3.0, -3.0, 20),
        4: walk(-4.0, 4.0, 15) + walk(4.0, -4.0, 15),
    }
    for save_at in range(0, 30, 3):
        live = SiteCounter(SITE)
        saved: dict[str, object] | None = None
        after: list[Event] = []
        for i in range(30):
            if i == save_at:
                saved = live.state_dict()
            tracks = [track(tid, p[i], 0.3 * tid) for tid, p in paths.items()]
            got = live.process(TrackFrame(site="hq", stamp_ns=t0 + i * DT_NS, seq=i + 1, tracks=tracks))
            if saved is not None:
                after += got
        assert saved is not None
        restored = SiteCounter(SITE)
        restored.load_state({**live.state_dict(tracks=False), "tracks": saved["tracks"]})
        restored.replay(after)
        for tid in paths:
            want, got_mem = live._tracks[tid], restored._tracks[tid]
            assert {k: v.side for k, v in got_mem.lines.items()} == {k: v.side for k, v in want.lines.items()}
            assert set(got_mem.zones) == set(want.zones)
            assert {k: v.enter_ns for k, v in got_mem.zones.items()} == {k: v.enter_ns for k, v in want.zones.items()}


def test_memory_of_a_track_that_never_became_active_is_dropped_soon_after_it_vanished() -> None:
    c = SiteCounter(SITE, CountingOptions(candidate_forget_s=3.0, forget_s=30.0))
    t0 = 1_700_000_000_000_000_000
    for i in range(3):
        tracks = [track(1, 3.0), track(2, 4.0, state=TrackState.CANDIDATE)]
        c.process(TrackFrame(site="hq", stamp_ns=t0 + i * DT_NS, seq=i + 1, tracks=tracks))
    assert set(c._tracks) == {1, 2}
    # Both vanish: the candidate is gone for good after candidate_forget_s, the active one is kept for forget_s.
    for i in range(3, 40):
        c.process(TrackFrame(site="hq", stamp_ns=t0 + i * DT_NS, seq=i + 1, tracks=[]))
    assert set(c._tracks) == {1}


def test_prune_keeps_the_newest_event_so_marks_never_repeat(tmp_path: Path) -> None:
    store = SqliteHistory(tmp_path / "h.sqlite")
    try:
        old = [
            Event(site="hq", stamp_ns=1_000 + k, kind=EventKind.LINE_CROSS, line="door", direction="in", count=k + 1)
            for k in range(3)
        ]
        store.record_events(old)
        store.save_state("{}", tracks="{}")
        saved = store.load_tracks()
        assert saved is not None and saved[1] == 3
        assert store.prune(2**62) == 2  # everything is old, the newest row stays
        new = Event(site="hq", stamp_ns=5_000, kind=EventKind.LINE_CROSS, line="door", direction="in", count=4)
        store.record_events([new])
        assert store.events_after(saved[1]) == [new]
    finally:
        store.close()


def test_a_handover_saves_the_memory_with_its_event(tmp_path: Path) -> None:
    """Replaying a crossing cannot tell that a vanished track gave its side away: that memory is saved at once."""
    svc = service(tmp_path)
    try:
        now = time.time_ns() - 10_000_000_000
        paths: list[list[Track]] = [[track(1, x)] for x in walk(3.0, 0.1, 15)]  # lost inside the band
        paths += [[track(9, 5.0, 5.0)]] * 5
        paths += [[track(2, x)] for x in walk(0.0, -3.0, 15)]  # its successor, born in the band
        crossed = []
        for k, tracks in enumerate(paths):
            got = svc.handle_frame(encode(TrackFrame(site="hq", stamp_ns=now + k * DT_NS, seq=k + 1, tracks=tracks)))
            crossed += [e for e in got if e.kind == EventKind.LINE_CROSS]
            if crossed:
                break
        assert [(e.track_id, e.direction) for e in crossed] == [(2, "in")]
        assert svc.history is not None
        saved = svc.history.load_tracks()
        assert saved is not None
        text, mark = saved
        assert svc.history.events_after(mark) == []  # saved in the transaction of the handover's crossing
        handed_over = json.loads(text)["sites"]["hq"]["tracks"]["1"]["lines"]["door"][5][4]
        assert handed_over is True
    finally:
        svc.close()


def test_a_history_of_the_build_before_keeps_its_memory_across_the_first_crash(tmp_path: Path) -> None:
    """The build before kept the memory inside the totals' row: it is saved on its own at the first start."""
    now = time.time_ns() - 5_000_000_000
    old = SiteCounter(SITE)
    events = []
    for k in range(5):
        events += old.process(TrackFrame(site="hq", stamp_ns=now + k * DT_NS, seq=k + 1, tracks=[track(1, -3.0)]))
    store = SqliteHistory(tmp_path / "history.sqlite")
    store.record_events(events, state=json.dumps({"version": 1, "saved_ns": now, "sites": {"hq": old.state_dict()}}))
    store.close()
    first = service(tmp_path)  # restores, then dies without a save of its own (a crash)
    assert first.history is not None and first.history.load_tracks() is not None
    first.history = None
    first.ctx.close()
    second = service(tmp_path)
    try:
        assert second.counts()["sites"]["hq"]["zones"]["hall"]["occupancy"] == 1
        got = second.handle_frame(
            encode(TrackFrame(site="hq", stamp_ns=now + DT_NS * 6, seq=7, tracks=[track(1, -3.0)]))
        )
        assert got == []  # still in the hall: no second entry
    finally:
        second.close()
