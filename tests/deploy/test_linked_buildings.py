"""Two buildings' routers linked over mutual TLS: results cross, raw data does not, and a building is its own voice.

The ``hq`` router runs ``deploy/zenoh/router.json5``; the ``north`` router runs the same file turned into north's
(as operators do for another site); both have certificates of one CA, ``north`` connects to ``hq``. Each side's
"linked-routers" subject names the other router.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from pathlib import Path

import pytest

from shared import keys
from shared.transport import ZenohTransport, open_transport
from tests.deploy.secure_router import (
    SITE,
    Certs,
    free_port,
    load_make_certs,
    router_config_for_site,
    running_router,
    tls_client,
    wait_until,
)

pytestmark = pytest.mark.integration

NORTH = "north"
Open = Callable[[str, str], ZenohTransport]


@pytest.fixture(params=["north-enforces", "north-compromised"])
def buildings(request: pytest.FixtureRequest, pki: Certs, tmp_path: Path) -> Iterator[Open]:
    """Routers of ``hq`` and ``north`` linked; yields ``open(site, service)`` for client sessions.

    ``north-compromised`` runs north's router with its access control off (a building whose router was taken
    over): hq's router alone must then keep north's clients from speaking for hq.
    """
    make_certs = load_make_certs()
    north_certs: Certs = make_certs.generate(
        tmp_path / NORTH,
        NORTH,
        router_dns=["localhost"],
        router_ips=["127.0.0.1"],
        ca=make_certs.load_ca(pki["ca"][0].parent),
    )
    north_certs["ca"] = pki["ca"]
    hq_port, north_port = free_port(), free_port()
    hq_cfg = router_config_for_site(pki, hq_port, SITE, linked=[f"router-{NORTH}"])
    north_cfg = router_config_for_site(
        north_certs, north_port, NORTH, linked=[f"router-{SITE}"], connect=[f"tls/127.0.0.1:{hq_port}"]
    )
    if request.param == "north-compromised":
        north_cfg["access_control"]["enabled"] = False
    certs = {SITE: pki, NORTH: north_certs}
    with (
        running_router(pki, hq_cfg, hq_port) as hq_ep,
        running_router(north_certs, north_cfg, north_port) as north_ep,
        ExitStack() as stack,
    ):
        endpoints = {SITE: hq_ep, NORTH: north_ep}

        def open_as(site: str, service: str) -> ZenohTransport:
            cert, key = certs[site][f"{service}-{site}"]
            return stack.enter_context(open_transport(tls_client(endpoints[site], pki["ca"][0], cert, key)))

        yield open_as


def test_results_cross_buildings_and_raw_data_does_not(buildings: Open) -> None:
    hq_dashboard = buildings(SITE, "dashboard")
    tracks = hq_dashboard.subscribe(keys.all_sites_key("tracks"))
    health = hq_dashboard.subscribe(keys.all_sites_key("health"))
    hq_detector = buildings(SITE, "detector")
    points = hq_detector.subscribe("spb/*/*/points")  # (denied for the detector too: it may read hq's only)
    hq_points = hq_detector.subscribe(keys.all_sensors_key(SITE, "points"))

    north_tracker = buildings(NORTH, "tracker")
    north_ingestor = buildings(NORTH, "ingestor")
    north_tracks = north_tracker.publisher(keys.tracks_key(NORTH))
    north_health = north_tracker.publisher(keys.health_key(NORTH, "tracker", "n1"))
    north_points = north_ingestor.publisher(keys.points_key(NORTH, "lidar1"))
    # Forgeries by the north building: tracks, points and presence claiming to be hq's.
    forged = north_tracker.publisher(keys.tracks_key(SITE))
    forged_points = north_ingestor.publisher(keys.points_key(SITE, "lidar1"))
    north_tracker.liveliness_token(keys.liveliness_key(SITE, "tracker", "forged"))
    north_tracker.liveliness_token(keys.liveliness_key(NORTH, "tracker", "n1"))
    live = hq_dashboard.liveliness_watch("spb/@live/**")
    assert wait_until(lambda: north_tracks.has_subscribers() and north_health.has_subscribers(), 10.0)

    forged.put(b"forged-hq-tracks")
    forged_points.put(b"forged-hq-points")
    north_points.put(b"north-points")
    north_tracks.put(b"north-tracks")
    north_health.put(b"north-health")
    got = tracks.recv(timeout_s=5.0)
    assert got is not None and (got.key, got.payload) == (keys.tracks_key(NORTH), b"north-tracks")
    got_health = health.recv(timeout_s=5.0)
    assert got_health is not None and got_health.payload == b"north-health"
    assert tracks.recv(timeout_s=0.5) is None  # the forged hq tracks never arrive
    assert points.recv(timeout_s=0.1) is None and hq_points.recv(timeout_s=0.1) is None
    assert wait_until(lambda: keys.liveliness_key(NORTH, "tracker", "n1") in live.alive(), 5.0)
    time.sleep(0.3)
    assert live.alive() == {keys.liveliness_key(NORTH, "tracker", "n1")}  # no forged hq token


def test_snapshots_and_presence_cross_buildings(buildings: Open) -> None:
    north_tracker = buildings(NORTH, "tracker")
    north_tracker.queryable(keys.snapshot_key(NORTH), lambda key, params: b"north-snapshot")
    north_tracker.liveliness_token(keys.liveliness_key(NORTH, "tracker", "n1"))
    hq_dashboard = buildings(SITE, "dashboard")
    live = hq_dashboard.liveliness_watch("spb/@live/**")
    assert wait_until(lambda: keys.liveliness_key(NORTH, "tracker", "n1") in live.alive(), 10.0), live.alive()
    assert wait_until(lambda: hq_dashboard.get(keys.snapshot_key(NORTH), timeout_s=1.0) == [b"north-snapshot"], 5.0)
