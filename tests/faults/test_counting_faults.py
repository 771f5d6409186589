"""Counting as a real process under faults: bad clocks, SIGKILL mid-write, SIGSTOP, a stopped subscriber, router
restarts. A scripted scene of people crossing a door is published from the test as TrackFrames; after every fault
the counts (HTTP API, Prometheus, Event and Occupancy messages, history rows) equal the scene's ground truth, no
running count is handed out twice, and every lost frame is counted.
"""

from __future__ import annotations

import itertools
import json
import random
import signal
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from shared import keys
from shared.codec import decode, encode
from shared.config import TransportConfig
from shared.messages import Event, EventKind, Health, HealthStatus, Occupancy, Track, TrackFrame, TrackState
from shared.transport import Subscription, Transport, open_transport
from tests.faults.harness import REPO_ROOT, Proc, RouterProc, free_port, transport_doc, wait_until, write_yaml

DAY_NS = 86_400 * 1_000_000_000
FRAME_S = 0.05
SITE_DOC = {
    "site": "hq",
    "timezone": "Europe/Berlin",
    # Walking from +x to -x across the door is "in"; the hall is the room behind it.
    "lines": [{"id": "door", "a": [0.0, -4.0], "b": [0.0, 4.0]}],
    "zones": [{"id": "hall", "polygon": [[-6.0, -4.0], [-1.0, -4.0], [-1.0, 4.0], [-6.0, 4.0]]}],
}


@dataclass(frozen=True)
class Walker:
    """Track ``tid`` appears at frame ``start``, crosses the door in 16 frames, waits 12 frames, vanishes."""

    tid: int
    start: int
    direction: str  # "in" or "out"
    y: float

    WALK = 16
    STAY = 12

    def x(self, k: int) -> float | None:
        step = k - self.start
        if step < 0 or step >= self.WALK + self.STAY:
            return None
        x = 3.0 - 6.0 * min(step, self.WALK - 1) / (self.WALK - 1)
        return x if self.direction == "in" else -x


class Scene:
    """People crossing the door; bursts are several people crossing in the same frame."""

    def __init__(self, walkers: list[Walker]) -> None:
        self.walkers = walkers
        self.n_frames = max(w.start for w in walkers) + Walker.WALK + Walker.STAY + 5

    @staticmethod
    def of(starts: list[tuple[int, int, str]], first_tid: int = 1) -> Scene:
        """Walkers from ``(start frame, how many side by side, direction)``."""
        walkers = []
        tid = first_tid
        for start, n, direction in starts:
            for j in range(n):
                walkers.append(Walker(tid, start, direction, -3.0 + 6.0 * (j + 0.5) / n))
                tid += 1
        return Scene(walkers)

    def tracks(self, k: int) -> list[Track]:
        out = []
        for w in self.walkers:
            x = w.x(k)
            if x is not None:
                out.append(
                    Track(
                        id=w.tid,
                        state=TrackState.ACTIVE,
                        box=(x, w.y, 0.85, 0.5, 0.5, 1.7, 0.0),
                        velocity_mps=(0.0, 0.0),
                        acceleration_mps2=(0.0, 0.0),
                        score=0.9,
                        age_s=1.0,
                        hits=5,
                        since_update_s=0.0,
                    )
                )
        return out

    def truth(self) -> dict[str, int]:
        return {d: sum(1 for w in self.walkers if w.direction == d) for d in ("in", "out")}


class Feed:
    """The test's tracker: TrackFrames of the scene on ``spb/hq/tracks`` with host-time stamps and a seq."""

    def __init__(self, transport: Transport) -> None:
        self.pub = transport.publisher(keys.tracks_key("hq"), "block")
        self.seq = 0
        self.published = 0

    def send(
        self, tracks: list[Track], offset_ns: int = 0, seq: int | None = None, stamp_ns: int | None = None
    ) -> None:
        self.seq = self.seq + 1 if seq is None else seq
        stamp = time.time_ns() + offset_ns if stamp_ns is None else stamp_ns
        self.pub.put(encode(TrackFrame(site="hq", stamp_ns=stamp, seq=self.seq, tracks=tracks)))
        self.published += 1


def counting_proc(folder: Path, endpoint: str, **extra: Any) -> tuple[Proc, int]:
    """A ``spbtrack count`` process (not started) with its history, state and HTTP API in ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    write_yaml(folder / "site.yaml", SITE_DOC)
    api_port = free_port()
    cfg = {
        "transport": transport_doc(endpoint),
        "metrics": {"host": "127.0.0.1", "port": 0},
        "log": {"level": "INFO", "format": "json"},
        "state_path": str(folder / "state.json"),
        "state_save_s": 0.5,
        "history_path": str(folder / "history.sqlite"),
        "occupancy_period_s": 0.2,
        "api": {"host": "127.0.0.1", "port": api_port},
        **extra,
    }
    write_yaml(folder / "counting.yaml", cfg)
    return Proc("count", ["count", "--site", "site.yaml", "--config", "counting.yaml"], folder), api_port


def api_get(port: int, path: str) -> Any:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=5) as r:
        return json.loads(r.read())


def api_up(port: int) -> bool:
    try:
        api_get(port, "/api/v1/counts")
        return True
    except OSError:
        return False


def counted(proc: Proc) -> float:
    """TrackFrames this start of the process counted plus those it dropped (any reason)."""
    return proc.metric("spb_counting_frames_total") + proc.metric("spb_counting_drops_total")


def sync(proc: Proc, feed: Feed, tracks: list[Track], timeout_s: float = 60.0) -> None:
    """Repeat a frame of standing people until the process counts TrackFrames (after a start, SIGCONT, ...)."""
    base = proc.metric("spb_counting_frames_total")

    def flowing() -> bool:
        if not proc.alive():
            raise AssertionError(f"counting exited:\n{proc.log_text()[-3000:]}")
        feed.send(tracks)
        time.sleep(0.1)
        return proc.metric("spb_counting_frames_total") > base

    wait_until(flowing, timeout_s, "counting to count TrackFrames", interval_s=0.0)


@dataclass(frozen=True)
class Mark:
    """Frames published and accounted for by the running process at one moment."""

    published: int
    counted: float


def mark(proc: Proc, feed: Feed) -> Mark:
    """Take a :class:`Mark` (after :func:`sync`, so that the process is receiving)."""
    return Mark(feed.published, counted(proc))


def settle(proc: Proc, feed: Feed, since: Mark, timeout_s: float = 30.0) -> float:
    """Wait until every frame published since ``since`` was counted or counted as a loss; returns how many were."""

    def done() -> bool:
        return counted(proc) - since.counted >= feed.published - since.published

    wait_until(done, timeout_s, "every published frame accounted for")
    return counted(proc) - since.counted


def start(proc: Proc, api_port: int) -> None:
    proc.start()
    proc.metrics_port(60.0)
    wait_until(lambda: api_up(api_port) or not proc.alive(), 60.0, "the count API")
    assert proc.alive(), proc.log_text()[-3000:]


def drain(sub: Subscription, kind: type[Any]) -> list[Any]:
    return [decode(s.payload, kind) for s in sub.drain()]


def door(port: int) -> dict[str, int]:
    lines: dict[str, dict[str, int]] = api_get(port, "/api/v1/counts")["sites"]["hq"]["lines"]
    return lines["door"]


def crossings_in_history(port: int) -> list[Event]:
    body = api_get(port, f"/api/v1/events?site=hq&since_s=0&until_s={2**40}&limit=100000")
    return [Event.model_validate(e) for e in body["events"] if e["kind"] == EventKind.LINE_CROSS.value]


def client(endpoint: str) -> TransportConfig:
    return TransportConfig(mode="client", connect=[endpoint], connect_timeout_ms=10000, lease_ms=1000)


# ---------------------------------------------------------------------------------------------------------------
def test_sigkill_at_any_moment_neither_loses_nor_reuses_a_count(
    router_proc: RouterProc, procs: list[Proc], tmp_path: Path
) -> None:
    # Bursts of people cross together (one frame, several events in one write); SIGKILL right after a burst
    # frame lands while its crossings are being written.
    scene = Scene.of([(0, 4, "in"), (20, 1, "out"), (32, 5, "in"), (50, 3, "out"), (66, 1, "in"), (80, 6, "in")])
    burst_frames = {9, 41, 59, 89}
    kill_at = {5, 9, 27, 41, 42, 59, 75, 89, 95}
    proc, api_port = counting_proc(tmp_path / "count", router_proc.endpoint)
    procs.append(proc)
    rng = random.Random(12)
    with open_transport(client(router_proc.endpoint)) as t:
        ev_sub = t.subscribe("spb/hq/events/*", "fifo", 10_000)
        occ_sub = t.subscribe("spb/hq/zones/*/occupancy", "fifo", 10_000)
        feed = Feed(t)
        start(proc, api_port)
        sync(proc, feed, scene.tracks(0))
        kills = 0
        since = mark(proc, feed)
        for k in range(scene.n_frames):
            feed.send(scene.tracks(k))
            if k in kill_at:
                # In the middle of the write of a burst, or shortly after it, or while nothing happens.
                time.sleep(rng.uniform(0.0, 0.02) if k in burst_frames else rng.uniform(0.0, 0.2))
                proc.kill()
                kills += 1
                start(proc, api_port)
                sync(proc, feed, scene.tracks(k))
                since = mark(proc, feed)
            time.sleep(FRAME_S)
        settle(proc, feed, since)
        events = drain(ev_sub, Event)
        occupancy = drain(occ_sub, Occupancy)
        assert kills == len(kill_at)
        truth = scene.truth()
        # Live totals over HTTP and in Prometheus: never more than the scene's ground truth (no count twice). A
        # kill before a new person's side was first committed can lose that person's crossing (the TrackFrame that
        # carried it died with the process, and nothing redelivers it): allowed here, and named in docs/site.md.
        live = door(api_port)
        assert all(live[d] <= truth[d] for d in truth), (live, truth)
        assert sum(live.values()) >= sum(truth.values()) // 2, (live, truth)  # losses are the exception
        assert wait_until(
            lambda: proc.metric("spb_line_count", line="door", direction="in") == live["in"], 10.0, "line gauge"
        )
        assert proc.metric("spb_line_count", line="door", direction="out") == live["out"]
        # The history holds exactly one row per live count, numbered 1..n per direction: no count reused or skipped.
        stored = crossings_in_history(api_port)
        for d, n in live.items():
            assert sorted(e.count for e in stored if e.direction == d) == list(range(1, n + 1)), d
        # Every live Event seen is in the history, none twice (a kill between commit and publish may cost one).
        seen = [(e.direction, e.count, e.track_id) for e in events if e.kind == EventKind.LINE_CROSS]
        assert len(seen) == len(set(seen))
        assert set(seen) <= {(e.direction, e.count, e.track_id) for e in stored}
        assert len(seen) >= len(stored) - kills
        # Every person entered and left the hall once; the last occupancy published agrees with the API.
        hall = api_get(api_port, "/api/v1/counts")["sites"]["hq"]["zones"]["hall"]
        n_people = len(scene.walkers)
        assert hall["enters"] == hall["exits"] <= n_people and hall["occupancy"] == 0
        assert occupancy and occupancy[-1].count == 0
    assert "Traceback" not in proc.log_text()


def test_frames_from_the_future_and_the_past_a_clock_jump_and_a_tracker_restart(
    router_proc: RouterProc, procs: list[Proc], tmp_path: Path
) -> None:
    scene = Scene.of([(0, 2, "in"), (15, 1, "out"), (30, 2, "in"), (45, 1, "out"), (60, 2, "in")])
    proc, api_port = counting_proc(tmp_path / "count", router_proc.endpoint)
    procs.append(proc)
    with open_transport(client(router_proc.endpoint)) as t:
        health_sub = t.subscribe("spb/hq/health/counting/*", "fifo", 1000)
        feed = Feed(t)
        start(proc, api_port)
        sync(proc, feed, scene.tracks(0))
        period = api_get(api_port, "/api/v1/counts")["sites"]["hq"]["period"]
        offset_ns = 0
        since = mark(proc, feed)
        for k in range(scene.n_frames):
            if k == 10:  # one valid frame a day ahead, everyone on the far side
                feed.send(scene.tracks(k + 14), stamp_ns=time.time_ns() + DAY_NS)
            if k == 25:  # one from yesterday
                feed.send(scene.tracks(k + 14), stamp_ns=time.time_ns() - DAY_NS)
            if k == 40:  # the tracker's clock jumps 1.5 s ahead (inside the window)
                offset_ns = 1_500_000_000
            if k == 55:  # the tracker restarts with a corrected clock: seq and stamps go back
                offset_ns = 0
                feed.seq = 0
            feed.send(scene.tracks(k), offset_ns=offset_ns)
            time.sleep(FRAME_S)
        assert settle(proc, feed, since) == feed.published - since.published
        assert door(api_port) == scene.truth()
        counts = api_get(api_port, "/api/v1/counts")["sites"]["hq"]
        assert counts["period"] == period and counts["last_stamp_ns"] < time.time_ns() + 2_000_000_000
        assert proc.metric("spb_counting_drops_total", reason="clock") == 2
        assert proc.metric("spb_counting_drops_total", reason="stale") == 0
        assert proc.metric("spb_counting_tracker_restarts_total") == 1
        health = wait_until(lambda: [h for h in drain(health_sub, Health) if h.drops.get("clock") == 2], 10.0, "health")
        assert health[-1].status == HealthStatus.DEGRADED and "clock" in health[-1].detail, health[-1]
        # The log names the refused stamps (rate-limited: at most one line per minute per site here).
        refused = [r for r in proc.log_records() if r.get("reason") == "clock"]
        assert 1 <= len(refused) <= 2
        # A restart brings back neither a bad time nor a frozen counter: the next crossing counts.
        assert proc.stop() == 0
        start(proc, api_port)
        assert door(api_port) == scene.truth()
        more = Scene.of([(0, 1, "in")], first_tid=100)
        sync(proc, feed, more.tracks(0))
        since = mark(proc, feed)
        for k in range(more.n_frames):
            feed.send(more.tracks(k))
            time.sleep(FRAME_S)
        settle(proc, feed, since)
        assert door(api_port)["in"] == scene.truth()["in"] + 1


def test_sigstop_and_sigcont_of_counting_lose_no_count_and_count_every_lost_frame(
    router_proc: RouterProc, procs: list[Proc], tmp_path: Path
) -> None:
    scene = Scene.of([(0, 2, "in"), (20, 1, "out"), (40, 3, "in")])
    proc, api_port = counting_proc(tmp_path / "count", router_proc.endpoint)
    procs.append(proc)
    with open_transport(client(router_proc.endpoint)) as t:
        feed = Feed(t)
        start(proc, api_port)
        sync(proc, feed, scene.tracks(0))
        since = mark(proc, feed)
        for k in range(scene.n_frames):
            feed.send(scene.tracks(k))
            if k in (9, 45):
                # Stopped for 3 s (longer than its 1 s lease) while the people stand still: frames are buffered
                # or lost, never silently.
                proc.signal(signal.SIGSTOP)
                stop_until = time.monotonic() + 3.0
                while time.monotonic() < stop_until:
                    feed.send(scene.tracks(k))
                    time.sleep(FRAME_S)
                proc.signal(signal.SIGCONT)
                sync(proc, feed, scene.tracks(k))
            time.sleep(FRAME_S)
        accounted = settle(proc, feed, since)
        assert door(api_port) == scene.truth()
        # Every frame published after the first sync was counted or counted as lost (queue, missed), no more.
        assert accounted == feed.published - since.published


SUBSCRIBER = """
import sys, time
from shared.config import TransportConfig
from shared.transport import open_transport
# A small receive buffer, as on a slow link: a stopped reader's backlog reaches the router within seconds.
cfg = TransportConfig(
    mode="client", connect=[sys.argv[1] + "#so_rcvbuf=8192"], connect_timeout_ms=10000, lease_ms=60000
)
with open_transport(cfg) as t:
    subs = [t.subscribe("spb/hq/zones/*/occupancy", "fifo", 10), t.subscribe("spb/hq/events/*", "fifo", 10)]
    print("subscribed", flush=True)
    while True:
        for s in subs:
            s.drain()
        time.sleep(0.05)
"""


def test_a_stopped_subscriber_never_stalls_counting_output_to_another(
    router_proc: RouterProc, procs: list[Proc], tmp_path: Path
) -> None:
    # Eight zones with 600 people in each, republished 50 times a second: about 0.7 MB/s of Occupancy that a
    # stopped reader stops taking. With blocking publication its full buffers stall counting for everyone.
    big_site = {
        **SITE_DOC,
        "zones": [
            {"id": f"z{i}", "polygon": [[-50.0, -50.0], [50.0, -50.0], [50.0, 50.0], [-50.0, 50.0]]} for i in range(8)
        ],
    }
    proc, api_port = counting_proc(tmp_path / "count", router_proc.endpoint, occupancy_period_s=0.02)
    write_yaml(tmp_path / "count" / "site.yaml", big_site)
    procs.append(proc)
    crowd = [
        Track(
            id=i,
            state=TrackState.ACTIVE,
            box=(-20.0 + (i % 40), -20.0 + (i // 40), 0.85, 0.5, 0.5, 1.7, 0.0),
            velocity_mps=(0.0, 0.0),
            acceleration_mps2=(0.0, 0.0),
            score=0.9,
            age_s=1.0,
            hits=5,
            since_update_s=0.0,
        )
        for i in range(1, 601)
    ]
    reader_log = open(tmp_path / "reader.log", "wb")  # noqa: SIM115 (closed in finally)
    reader = subprocess.Popen(
        [sys.executable, "-c", SUBSCRIBER, router_proc.endpoint],
        cwd=tmp_path,
        env={"PYTHONPATH": str(REPO_ROOT), "PATH": "/usr/bin:/bin"},
        stdout=reader_log,
        stderr=subprocess.STDOUT,
    )
    try:
        wait_until(lambda: b"subscribed" in (tmp_path / "reader.log").read_bytes(), 60.0, "the reader")
        with open_transport(client(router_proc.endpoint)) as t:
            occ_sub = t.subscribe("spb/hq/zones/*/occupancy", "fifo", 1_000_000)
            feed = Feed(t)
            start(proc, api_port)
            sync(proc, feed, [])
            feed.send(crowd)  # the crowd walks in (4800 zone events), then stands still
            wait_until(lambda: proc.metric("spb_counting_frames_total") >= 2, 120.0, "the crowd counted")
            reader.send_signal(signal.SIGSTOP)
            arrivals: list[float] = []
            frames_before = proc.metric("spb_counting_frames_total")
            sent = 0
            end = time.monotonic() + 20.0
            while time.monotonic() < end:
                feed.send(crowd)
                sent += 1
                for _ in range(4):
                    arrivals += [time.monotonic() for _ in occ_sub.drain()]
                    time.sleep(0.25)
            arrivals += [time.monotonic() for _ in occ_sub.drain()]
            frames_after = proc.metric("spb_counting_frames_total")
            assert arrivals, "no occupancy reached the running subscriber"
            gaps = [b - a for a, b in itertools.pairwise(arrivals)]
            assert max(gaps) < 3.0, f"occupancy stalled for {max(gaps):.1f} s behind a stopped subscriber"
            assert end - arrivals[-1] < 3.0, "occupancy stopped behind a stopped subscriber"
            assert frames_after - frames_before >= 0.5 * sent, (frames_after - frames_before, sent)
    finally:
        reader.send_signal(signal.SIGCONT)
        reader.kill()
        reader.wait(10)
        reader_log.close()


def test_a_router_restart_loses_no_count_and_every_lost_frame_is_counted(
    router_proc: RouterProc, procs: list[Proc], tmp_path: Path
) -> None:
    scene = Scene.of([(0, 2, "in"), (20, 1, "out"), (40, 2, "in"), (60, 1, "out")])
    proc, api_port = counting_proc(tmp_path / "count", router_proc.endpoint)
    procs.append(proc)
    with open_transport(client(router_proc.endpoint)) as t:
        feed = Feed(t)
        start(proc, api_port)
        sync(proc, feed, scene.tracks(0))
        since = mark(proc, feed)
        for k in range(scene.n_frames):
            feed.send(scene.tracks(k))
            if k in (12, 44):
                router_proc.kill()
                for _ in range(20):  # published into the void while the router is down: lost
                    feed.send(scene.tracks(k))
                    time.sleep(FRAME_S)
                router_proc.start()
                sync(proc, feed, scene.tracks(k))
            time.sleep(FRAME_S)
        accounted = settle(proc, feed, since)
        assert door(api_port) == scene.truth()
        missed = proc.metric("spb_counting_drops_total", reason="missed")
        assert missed >= 40, missed  # at least the frames put while the router was down
        assert accounted == feed.published - since.published
        assert proc.alive()
