"""The real site services work through the production router's TLS and access control, and forgeries do not.

The tracker and counting services run in this process, each on its own session with its own certificate, behind
the router built from ``deploy/zenoh/router.json5``. A detector session publishes a person walking out through a
door; an ingestor session forges detections of a second person walking in. The dashboard's session must see the
real person's track, the count and events, both services' health and the tracker's snapshot, and nothing of the
forged person; the dashboard's own intake (``DashboardHub``) shows the same.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

from services.counting.service import CountingService, CountingServiceConfig
from services.dashboard.hub import DashboardHub
from services.tracker.service import TrackerService, TrackerServiceConfig
from shared import keys
from shared.codec import decode, encode
from shared.config import MetricsConfig, SiteConfig
from shared.messages import Event, Health, Occupancy, TrackFrame
from tests.deploy.secure_router import SITE, Connect, wait_until
from tests.synthetic import Scene, SimSensor, Walker

pytestmark = pytest.mark.integration

PERIOD_S = 0.1
SITE_DOC = {
    "site": SITE,
    "timezone": "UTC",
    "sensors": [
        {"id": "left", "model": "qt128", "source": {"kind": "udp", "port": 2368}, "pose": {"position_m": [0, 0, 3]}}
    ],
    # a -> b along +y at x = 4: walking +x crosses "out", walking -x crosses "in".
    "lines": [{"id": "door", "a": [4.0, -3.0], "b": [4.0, 3.0]}],
    "zones": [{"id": "east", "polygon": [[4.5, -3.0], [9.0, -3.0], [9.0, 3.0], [4.5, 3.0]]}],
}
REAL = Walker(1, (1.0, 0.0), (6.0, 0.0), 1.6)
GHOST = Walker(2, (6.0, 2.0), (1.0, 2.0), 1.6)  # y = 2: far enough from the real person to be its own track
SENSOR = SimSensor("left", (0.0, 0.0), 6.5, 0.03)
SCENE_S = 3.4


def test_tracker_and_counting_through_the_secure_router(connect: Connect, tmp_path: Path) -> None:
    site = SiteConfig.model_validate(SITE_DOC)
    dashboard = connect("dashboard")
    tracks_sub = dashboard.subscribe(keys.all_sites_key("tracks"), capacity=10_000)
    events_sub = dashboard.subscribe(keys.all_sites_key("events"), capacity=1000)
    occupancy_sub = dashboard.subscribe(keys.all_sites_key("occupancy"), capacity=1000)
    health_sub = dashboard.subscribe(keys.all_sites_key("health"), capacity=1000)

    tracker = TrackerService(
        TrackerServiceConfig(
            checkpoint_path=tmp_path / "tracker.ckpt", metrics=MetricsConfig(enabled=False), health_period_s=0.5
        ),
        site,
        connect("tracker"),
    )
    counting = CountingService(
        CountingServiceConfig(
            state_path=tmp_path / "counts.json",
            history_path=tmp_path / "history.sqlite",
            metrics=MetricsConfig(enabled=False),
        ),
        [site],
        connect("counting"),
    )
    hub = DashboardHub(connect("dashboard"), [site])  # the dashboard's real intake, on its own session
    stop = threading.Event()
    threads = [threading.Thread(target=s.run, args=(stop,), daemon=True) for s in (tracker, counting)]
    for th in threads:
        th.start()
    try:
        detector = connect("detector").publisher(keys.detections_key(SITE, SENSOR.id))
        forger = connect("ingestor").publisher(keys.detections_key(SITE, SENSOR.id))
        # Both see the tracker's subscription, so both clients really send.
        assert wait_until(lambda: detector.has_subscribers() and forger.has_subscribers(), 5.0)
        assert tracks_sub.recv(timeout_s=10.0) is not None, "the tracker did not publish through the router"

        real, ghost = Scene(SITE, [REAL], [SENSOR], seed=1), Scene(SITE, [GHOST], [SENSOR], seed=2)
        period_ns = int(PERIOD_S * 1e9)
        epoch_ns = (time.time_ns() // period_ns + 2) * period_ns
        for k in range(int(SCENE_S / PERIOD_S) + 1):
            t_s = k * PERIOD_S
            send_at = epoch_ns + int((t_s + 0.12) * 1e9)
            while time.time_ns() < send_at:
                time.sleep(0.001)
            now = time.time_ns()
            (forged,) = ghost.frames(t_s, epoch_ns, now)
            forger.put(encode(forged))
            (frame,) = real.frames(t_s, epoch_ns, now)
            detector.put(encode(frame))

        assert wait_until(lambda: counting.counts()["sites"][SITE]["lines"]["door"]["out"] >= 1, 5.0)
        time.sleep(0.5)
        snapshot = dashboard.get(keys.snapshot_key(SITE), timeout_s=3.0)
        counts = counting.counts()
        assert wait_until(lambda: {"tracker", "counting"} <= {r["service"] for r in hub.services() if r["up"]}, 5.0)
        view = hub.state(SITE)
        services_seen = hub.services()
    finally:
        hub.close()
        stop.set()
        for th in threads:
            th.join(5.0)
        tracker.close()
        counting.close()

    frames = [decode(s.payload, TrackFrame) for s in tracks_sub.drain()]
    scene_tracks = [t for f in frames if f.stamp_ns >= epoch_ns for t in f.tracks]
    assert any(t.state == "active" and abs(t.box[1]) < 0.5 for t in scene_tracks), "the real person is not tracked"
    assert not [t for t in scene_tracks if abs(t.box[1] - 2.0) < 0.8], "a forged detection became a track"
    assert counts["sites"][SITE]["lines"]["door"] == {"in": 0, "out": 1}

    events = [decode(s.payload, Event) for s in events_sub.drain()]
    assert [(e.kind, e.line, e.direction) for e in events if e.kind == "line_cross"] == [("line_cross", "door", "out")]
    occupancy = [decode(s.payload, Occupancy) for s in occupancy_sub.drain()]
    assert occupancy and all(o.zone == "east" for o in occupancy)
    assert max(o.count for o in occupancy) == 1
    services = {decode(s.payload, Health).service for s in health_sub.drain()}
    assert {"tracker", "counting"} <= services
    assert snapshot and decode(snapshot[0], TrackFrame).site == SITE
    # The dashboard's view: the count, and the services up with their health; no forged service.
    assert view is not None and view["lines"] == [{"id": "door", "a": [4.0, -3.0], "b": [4.0, 3.0], "in": 0, "out": 1}]
    assert {r["service"] for r in services_seen} == {"tracker", "counting"}
    assert all(r["up"] and "status" in r for r in services_seen), services_seen  # liveliness and health arrived
