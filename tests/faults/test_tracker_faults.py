"""Faults of the tracker service, as an operator meets them: real router process, tracker process, real signals.

A scripted scene of two overlapping sensors is published live at 10 Hz from the test process (the detectors'
place); the test watches the TrackFrames and the tracker's health like a dashboard would and scrapes its Prometheus
endpoint. Each case asserts what an operator needs: output keeps flowing (no gap longer than a few seconds), the
clock of the site is never moved by a bad frame, and every loss is counted in Prometheus and in health. Timing
bounds are generous (the machines running this are shared): behaviour, never speed.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pytest

from shared import keys
from shared.codec import decode, encode
from shared.config import TransportConfig
from shared.messages import DetectionFrame, Health, TrackFrame
from shared.transport import Transport, open_transport
from tests.faults.harness import REPO_ROOT, Proc, RouterProc, transport_doc, wait_until, write_yaml
from tests.synthetic import Scene, SimSensor, Walker, crowd

PERIOD_NS = 100_000_000
DAY_NS = 86_400 * 1_000_000_000
SITE_DOC: dict[str, Any] = {
    "site": "hq",
    "timezone": "UTC",
    "sensors": [
        {
            "id": "left",
            "model": "qt128",
            "source": {"kind": "udp", "port": 2368},
            "pose": {"position_m": [0.0, 0.0, 3.0], "rotation_deg": [0.0, 0.0, 0.0]},
        },
        {
            "id": "right",
            "model": "qt128",
            "source": {"kind": "udp", "port": 2369},
            "pose": {"position_m": [10.0, 0.0, 3.0], "rotation_deg": [0.0, 0.0, 180.0]},
        },
    ],
}
SENSORS = [SimSensor("left", (0.0, 0.0), 6.5, 0.05), SimSensor("right", (10.0, 0.0), 6.5, 0.05, phase_s=0.02)]
# People walking back and forth for minutes: there is always someone to track.
WALKERS = [
    Walker(1, (-1.0, -1.5), (11.0, -1.5), 0.1, 0.0),
    Walker(2, (11.0, 1.5), (-1.0, 1.5), 0.1, 0.0),
    Walker(3, (2.0, 0.0), (8.0, 0.0), 0.05, 0.0),
]


def tracker_proc(folder: Path, endpoint: str, **options: Any) -> Proc:
    """A tracker process for site ``hq`` with a checkpoint in ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    write_yaml(folder / "site.yaml", SITE_DOC)
    cfg = {
        "transport": transport_doc(endpoint),
        "metrics": {"port": 0},
        "log": {"level": "INFO", "format": "json"},
        "checkpoint_path": str(folder / "tracker.ckpt"),
        "checkpoint_period_s": 1.0,
        "health_period_s": 0.5,
        **options,
    }
    write_yaml(folder / "tracker.yaml", cfg)
    return Proc("tracker", ["track", "--site", "site.yaml", "--config", "tracker.yaml"], folder)


def client(endpoint: str) -> TransportConfig:
    """A client transport config for the test router."""
    return TransportConfig(mode="client", connect=[endpoint], connect_timeout_ms=10000, lease_ms=1000)


@dataclass
class Watch:
    """TrackFrames and tracker health as received (host receive time, message), from a subscription thread."""

    frames: list[tuple[int, TrackFrame]] = field(default_factory=list)
    health: list[Health] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def since(self, t_ns: int) -> list[tuple[int, TrackFrame]]:
        """The frames received at or after host time ``t_ns``."""
        with self.lock:
            return [(r, f) for r, f in self.frames if r >= t_ns]

    def last_health(self) -> Health | None:
        """The latest tracker health."""
        with self.lock:
            return self.health[-1] if self.health else None


def watch(t: Transport, stop: threading.Event) -> tuple[Watch, threading.Thread]:
    """Start recording the site's TrackFrames and the tracker's health."""
    w = Watch()
    tsub = t.subscribe(keys.tracks_key("hq"), "fifo", 100_000)
    hsub = t.subscribe("spb/hq/health/tracker/*", "fifo", 10_000)

    def run() -> None:
        while not stop.is_set():
            s = tsub.recv(0.05)
            while s is not None:
                with w.lock:
                    w.frames.append((s.received_ns, decode(s.payload, TrackFrame)))
                s = tsub.try_recv()
            for h in hsub.drain():
                with w.lock:
                    w.health.append(decode(h.payload, Health))

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return w, th


class LiveScene:
    """Publishes the scene's DetectionFrames at 10 Hz, stamped like live detections (~100 ms old on arrival).

    ``offset_ns[sensor]`` is added to that sensor's stamps (a sensor clock that jumped).
    """

    def __init__(
        self,
        t: Transport,
        walkers: list[Walker] = WALKERS,
        sensors: list[SimSensor] = SENSORS,
        congestion: Literal["block", "drop"] = "drop",
    ) -> None:
        self.scene = Scene("hq", walkers, sensors, seed=1)
        self.pubs = {s.id: t.publisher(keys.detections_key("hq", s.id), congestion=congestion) for s in sensors}
        self.offset_ns: dict[str, int] = {s.id: 0 for s in sensors}
        self.seq: dict[str, int] = {s.id: 0 for s in sensors}
        self.stop = threading.Event()
        self.epoch_ns = (time.time_ns() // PERIOD_NS) * PERIOD_NS
        self.thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> LiveScene:
        """Start publishing."""
        self.thread.start()
        return self

    def _run(self) -> None:
        k = 0
        while not self.stop.is_set():
            t_s = k * PERIOD_NS / 1e9
            send_at = self.epoch_ns + k * PERIOD_NS + 100_000_000
            delay = (send_at - time.time_ns()) / 1e9
            if delay > 0:
                time.sleep(delay)
            elif delay < -1.0:  # this thread was starved: catch up with the wall clock, as a live sensor does
                k = int((time.time_ns() - self.epoch_ns - 100_000_000) // PERIOD_NS) + 1
                continue
            for msg in self.scene.frames(t_s, self.epoch_ns, time.time_ns()):
                self.seq[msg.sensor] = msg.seq
                msg = msg.model_copy(update={"stamp_ns": msg.stamp_ns + self.offset_ns[msg.sensor]})
                self.pubs[msg.sensor].put(encode(msg))
            k += 1

    def close(self) -> None:
        """Stop publishing."""
        self.stop.set()
        self.thread.join(5)


def det_frame(sensor: str, stamp_ns: int, seq: int, n_boxes: int = 3, rng: np.random.Generator | None = None) -> bytes:
    """A valid DetectionFrame of ``n_boxes`` people."""
    rng = rng or np.random.default_rng(0)
    xy = rng.uniform(0.0, 10.0, (n_boxes, 2))
    boxes = np.array([[x, y, 0.85, 0.5, 0.6, 1.7, 0.0] for x, y in xy], dtype=np.float32).reshape(-1, 7)
    return encode(
        DetectionFrame(
            site="hq",
            sensor=sensor,
            seq=seq,
            stamp_ns=stamp_ns,
            detector="flood",
            boxes=boxes,
            scores=np.full(n_boxes, 0.9, dtype=np.float32),
            received_ns=stamp_ns,
            inference_ms=0.0,
        )
    )


def max_gap_s(frames: list[tuple[int, TrackFrame]]) -> float:
    """The longest time between two received TrackFrames, seconds."""
    times = [r for r, _ in frames]
    return float(max(np.diff(times)) / 1e9) if len(times) > 1 else float("inf")


def dropped(p: Proc, reason: str) -> float:
    """The tracker's Prometheus drop counter of ``reason``."""
    return p.metric("spb_tracker_dropped_inputs_total", reason=reason)


def assert_drops_agree(tracker: Proc, w: Watch, timeout_s: float = 10.0) -> dict[str, int]:
    """Wait until the tracker's health shows exactly the drops its Prometheus counters show; returns them."""
    seen: dict[str, Any] = {}

    def agree() -> bool:
        prom = {
            dict(lbl)["reason"]: int(v)
            for (name, lbl), v in tracker.metrics().items()
            if name == "spb_tracker_dropped_inputs_total" and v > 0
        }
        h = w.last_health()
        health = {k: v for k, v in h.drops.items() if v > 0 and k != "upstream_lost"} if h else None
        seen.update(prom=prom, health=health)
        return health == prom

    try:
        wait_until(agree, timeout_s, "health drops equal to Prometheus'")
    except AssertionError as exc:
        raise AssertionError(f"{exc}: {seen}") from None
    return dict(seen["prom"])


def wait_flowing(w: Watch, since_ns: int, timeout_s: float, what: str, n: int = 10) -> None:
    """Wait until ``n`` TrackFrames stamped within 2 s of their receipt arrived after ``since_ns``."""

    def ok() -> bool:
        fresh = [f for r, f in w.since(since_ns) if abs(r - f.stamp_ns) < 2_000_000_000]
        return len(fresh) >= n

    wait_until(ok, timeout_s, what)


@pytest.fixture
def site_run(
    router_proc: RouterProc, procs: list[Proc], tmp_path: Path
) -> Any:  # yields (tracker, transport, watch, scene)
    """A tracker process, a live scene published to it and a watcher of its output."""
    tracker = tracker_proc(tmp_path / "tracker", router_proc.endpoint)
    procs.append(tracker.start())
    tracker.metrics_port()
    stop = threading.Event()
    with open_transport(client(router_proc.endpoint)) as t:
        w, th = watch(t, stop)
        scene = LiveScene(t).start()
        try:
            wait_flowing(w, 0, 60.0, "the tracker's first TrackFrames")
            yield tracker, t, w, scene
        finally:
            scene.close()
            stop.set()
            th.join(5)


def test_a_frame_from_the_future_never_moves_the_site_clock_even_across_a_restart(
    site_run: Any, procs: list[Proc]
) -> None:
    tracker, t, w, scene = site_run
    now = time.time_ns()
    seq = scene.seq["left"] + 1000
    t.publisher(keys.detections_key("hq", "left")).put(det_frame("left", now + DAY_NS, seq))
    time.sleep(1.0)  # the frame has arrived (and, without time sanity, been tracked)
    t_bad = time.time_ns()
    wait_flowing(w, t_bad, 20.0, "output at today's time after the bad frame")
    wait_until(lambda: dropped(tracker, "clock") >= 1, 20.0, "the future frame counted as 'clock'")
    ahead = [f for r, f in w.since(now) if f.stamp_ns > r + 2_000_000_000]
    assert ahead == [], f"{len(ahead)} TrackFrames stamped in the future"
    assert dropped(tracker, "late") <= 2  # real inputs are not refused as late after it
    assert dropped(tracker, "clock") == 1

    def health_shows_it() -> bool:
        h = w.last_health()
        return bool(h and h.drops.get("clock") == 1 and h.sensors["left"].status == "degraded")

    wait_until(health_shows_it, 10.0, "health with the clock drop and sensor left degraded")
    h = w.last_health()
    assert h is not None and "ahead" in h.sensors["left"].detail and h.status == "degraded"
    # The checkpoint never held the bad time: after a crash the tracker goes on at today's time.
    time.sleep(1.5)  # a checkpoint period
    tracker.kill()
    t_restart = time.time_ns()
    tracker.start()
    wait_flowing(w, t_restart, 30.0, "output after the restart")
    assert "checkpoint restored" in tracker.log_text(since_start=True)
    assert dropped(tracker, "late") <= 2


def test_a_frame_from_the_past_is_dropped_as_clock(site_run: Any) -> None:
    tracker, t, w, scene = site_run
    t.publisher(keys.detections_key("hq", "right")).put(
        det_frame("right", time.time_ns() - DAY_NS, scene.seq["right"] + 1)
    )
    wait_until(lambda: dropped(tracker, "clock") >= 1, 20.0, "the old frame counted as 'clock'")
    t_bad = time.time_ns()
    wait_flowing(w, t_bad, 20.0, "output after the old frame")
    assert all(f.stamp_ns > t_bad - 5_000_000_000 for _, f in w.since(t_bad))
    wait_until(lambda: (h := w.last_health()) is not None and h.drops.get("clock") == 1, 10.0, "the drop in health")


def test_a_sensor_clock_jump_is_degraded_in_health_and_output_keeps_flowing(site_run: Any) -> None:
    tracker, _t, w, scene = site_run
    scene.offset_ns["right"] = 1_500_000_000  # within the accepted window, but a jump of 1.5 s
    t_jump = time.time_ns()

    def degraded() -> Health | None:
        h = w.last_health()
        if h and h.stamp_ns > t_jump and h.sensors["right"].status == "degraded":
            return h
        return None

    h = wait_until(degraded, 20.0, "sensor right degraded after its clock jump")
    assert "jump" in h.sensors["right"].detail and h.status == "degraded" and "right" in h.detail
    assert h.sensors["left"].status == "ok"
    wait_flowing(w, t_jump, 20.0, "output after the jump")
    # A clock far off: every frame of that sensor refused, counted, the other sensor still tracked.
    scene.offset_ns["right"] = DAY_NS
    t_far = time.time_ns()
    wait_until(lambda: dropped(tracker, "clock") >= 10, 20.0, "the far-off frames counted as 'clock'")
    wait_flowing(w, t_far, 20.0, "output while one sensor's clock is a day off")
    assert all(f.stamp_ns < r + 2_000_000_000 for r, f in w.since(t_far))


def flood(
    t: Transport, stop: threading.Event, frames_per_s: float, boxes: int, sensors: list[str], sent: list[int]
) -> None:
    """Publish valid DetectionFrames stamped now at ``frames_per_s`` in total (as fast as possible if 0)."""
    pubs = {s: t.publisher(keys.detections_key("hq", s), congestion="drop") for s in sensors}
    rng = np.random.default_rng(7)
    seq = dict.fromkeys(sensors, 10**6)
    start = time.monotonic()
    n = 0
    while not stop.is_set():
        for s in sensors:
            seq[s] += 1
            pubs[s].put(det_frame(s, time.time_ns(), seq[s], boxes, rng))
            n += 1
        sent[0] = n
        if frames_per_s > 0:
            ahead = n / frames_per_s - (time.monotonic() - start)
            if ahead > 0:
                time.sleep(ahead)


def test_a_flood_of_valid_detections_keeps_output_flowing_and_every_drop_counted(
    router_proc: RouterProc, procs: list[Proc], tmp_path: Path
) -> None:
    # A small input queue: the flood overflows it, and those drops must be counted like any other.
    tracker = tracker_proc(tmp_path / "tracker", router_proc.endpoint, input_capacity=64)
    procs.append(tracker.start())
    tracker.metrics_port()
    stop = threading.Event()
    stop_flood = threading.Event()
    with open_transport(client(router_proc.endpoint)) as t:
        w, th = watch(t, stop)
        try:
            wait_until(lambda: len(w.since(0)) >= 5, 60.0, "the tracker's idle TrackFrames")
            sent = [0]
            flooder = threading.Thread(
                target=flood, args=(t, stop_flood, 2400.0, 3, ["left", "right"], sent), daemon=True
            )
            t_start = time.time_ns()
            flooder.start()
            time.sleep(8.0)
            stop_flood.set()
            flooder.join(10)
            t_end = time.time_ns()
            time.sleep(2.0)
            during = [(r, f) for r, f in w.since(t_start) if r <= t_end]
            assert len(during) >= 20, f"only {len(during)} TrackFrames during an 8 s flood"
            gap = max_gap_s([(t_start, during[0][1]), *during, (t_end, during[-1][1])])
            assert gap < 3.0, f"output stopped for {gap:.1f} s during the flood"
            lags = sorted((r - f.stamp_ns) / 1e9 for r, f in during)
            assert lags[int(0.9 * (len(lags) - 1))] < 3.0, f"tracks {lags[-1]:.1f} s behind their stamps"
            # Every drop is a Prometheus counter with a reason and shows in health, with the same figures.
            drops_prom = {
                dict(lbl)["reason"]: v
                for (name, lbl), v in tracker.metrics().items()
                if name == "spb_tracker_dropped_inputs_total" and v > 0
            }
            handled = tracker.metric("spb_tracker_inputs_total")
            assert sum(drops_prom.values()) > 0, "a flood of superseding frames without a single drop counted"
            assert handled + sum(drops_prom.values()) >= 0.5 * sent[0]  # the rest: lost before the tracker

            def health_agrees() -> bool:
                h = w.last_health()
                if h is None:
                    return False
                in_health = {k: v for k, v in h.drops.items() if v > 0 and k != "upstream_lost"}
                return in_health == {k: int(v) for k, v in drops_prom.items()}

            wait_until(health_agrees, 10.0, f"health drops equal to Prometheus' {drops_prom}")
            h = w.last_health()
            assert h is not None
            lost = tracker.metric("spb_tracker_upstream_lost_frames_total")
            assert h.drops.get("upstream_lost", 0) == int(lost)
            # Seq gaps of the flood are the tracker's own queue drops, not losses upstream.
            assert lost <= 0.05 * sent[0], f"{lost} frames counted lost upstream of {sent[0]} sent"
            assert any(x.status == "degraded" for x in w.health), "a flood that sheds most inputs is degraded"
        finally:
            stop_flood.set()
            stop.set()
            th.join(5)


def test_sigkill_and_restart_never_republish_a_seq_nor_reuse_an_id(site_run: Any) -> None:
    tracker, _t, w, _scene = site_run
    time.sleep(2.5)  # at least one periodic checkpoint, then frames published after it
    tracker.kill()
    before = w.since(0)
    max_seq = max(f.seq for _, f in before)
    max_id = max((tr.id for _, f in before for tr in f.tracks), default=0)
    ids_before = {tr.id for _, f in before for tr in f.tracks}
    t_restart = time.time_ns()
    tracker.start()
    wait_flowing(w, t_restart, 30.0, "output after the restart")
    after = w.since(t_restart)
    assert min(f.seq for _, f in after) > max_seq, "a TrackFrame seq was published twice"
    new_ids = {tr.id for _, f in after for tr in f.tracks} - ids_before
    assert all(i > max_id for i in new_ids), f"ids {sorted(new_ids)} reuse ids up to {max_id}"
    first = after[0][0]
    assert (first - t_restart) / 1e9 < 30.0


def test_sigstop_of_the_tracker_sheds_the_backlog_and_resumes_at_real_time(site_run: Any) -> None:
    tracker, t, w, scene = site_run
    # Detections sent with blocking congestion control (as the detectors do) pile up while the tracker is stopped.
    scene.close()
    scene = LiveScene(t, congestion="block").start()
    try:
        time.sleep(1.0)
        tracker.signal(signal.SIGSTOP)
        time.sleep(5.0)
        tracker.signal(signal.SIGCONT)
        t_cont = time.time_ns()
        wait_flowing(w, t_cont, 20.0, "output after SIGCONT", n=5)
        after = w.since(t_cont)
        # The backlog is shed, not replayed: within a few frames the output is back at real time, and few TrackFrames
        # of the stopped interval (stamps older than the stop's end) come out.
        replayed = [f for _, f in after if f.stamp_ns < t_cont - 1_500_000_000]
        assert len(replayed) <= 5, f"{len(replayed)} TrackFrames of the stopped interval replayed"
        fresh_at = next(r for r, f in after if abs(r - f.stamp_ns) < 1_500_000_000)
        assert (fresh_at - t_cont) / 1e9 < 10.0
        assert_drops_agree(tracker, w)
    finally:
        scene.close()


def test_a_stopped_subscriber_does_not_stop_the_output_to_another(
    router_proc: RouterProc, procs: list[Proc], tmp_path: Path
) -> None:
    """Large TrackFrames (a crowd) to a SIGSTOPped subscriber process: the other subscriber sees no stall."""
    tracker = tracker_proc(tmp_path / "tracker", router_proc.endpoint)
    procs.append(tracker.start())
    tracker.metrics_port()
    sub_script = tmp_path / "slow_sub.py"
    sub_script.write_text(
        "import sys, time\n"
        "from shared.config import TransportConfig\n"
        "from shared.transport import open_transport\n"
        f"cfg = TransportConfig(mode='client', connect=['{router_proc.endpoint}'], lease_ms=60000)\n"
        "with open_transport(cfg) as t:\n"
        "    sub = t.subscribe('spb/hq/tracks', 'fifo', 100000)\n"
        "    print('subscribed', flush=True)\n"
        "    while True:\n"
        "        sub.recv(1.0)\n"
    )
    slow = subprocess.Popen(
        [sys.executable, str(sub_script)],
        cwd=REPO_ROOT,
        env={"PYTHONPATH": str(REPO_ROOT), "PATH": "/usr/bin:/bin"},
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
    )
    stop = threading.Event()
    stop_flood = threading.Event()
    try:
        assert slow.stdout is not None and slow.stdout.readline().startswith(b"subscribed")
        with open_transport(client(router_proc.endpoint)) as t:
            w, th = watch(t, stop)
            try:
                # A crowd of 100 people seen by both sensors at 10 Hz: TrackFrames of ~100 tracks fill a stopped
                # reader's buffers within seconds.
                wide = [SimSensor("left", (0.0, 0.0), 100.0, 0.05), SimSensor("right", (10.0, 0.0), 100.0, 0.05)]
                scene = LiveScene(t, crowd(100, (0.0, -10.0, 10.0, 10.0), seed=3, duration_s=600.0), wide)
                scene.start()
                wait_until(lambda: len(w.since(0)) >= 50, 60.0, "TrackFrames of the crowd")
                t_before = time.time_ns()
                time.sleep(5.0)
                baseline = max_gap_s(w.since(t_before))
                slow.send_signal(signal.SIGSTOP)
                t_stop = time.time_ns()
                time.sleep(15.0)
                t_end = time.time_ns()
                slow.send_signal(signal.SIGCONT)
                during = [(r, f) for r, f in w.since(t_stop) if r <= t_end]
                assert during, "no TrackFrame at all while a subscriber was stopped"
                gap = max_gap_s([(t_stop, during[0][1]), *during, (t_end, during[-1][1])])
                assert gap < 3.0, f"the other subscriber saw no TrackFrame for {gap:.1f} s (before: {baseline:.1f} s)"
            finally:
                if "scene" in locals():
                    scene.close()
                stop_flood.set()
                stop.set()
                th.join(5)
    finally:
        slow.send_signal(signal.SIGCONT)
        slow.kill()
        slow.wait(10)


def test_router_restart_output_resumes(site_run: Any, router_proc: RouterProc) -> None:
    tracker, _t, w, _scene = site_run
    router_proc.kill()
    time.sleep(2.0)
    router_proc.start()
    t_back = time.time_ns()
    wait_flowing(w, t_back, 60.0, "output through the restarted router")
    assert tracker.alive()
    assert_drops_agree(tracker, w)
