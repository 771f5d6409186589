"""The production router config enforces mutual TLS and per-service access control.

Certificates come from ``deploy/certs/make-certs.py``; the router runs ``deploy/zenoh/router.json5`` itself (only
the certificate paths and the listen port substituted) in this process on loopback; services connect as clients
through ``shared.transport`` with their own certificates. Zenoh drops denied messages silently, so a denial shows as
non-delivery: every denied message is published *before* allowed control messages from the same client on the
same link, so once the controls have arrived the denied ones would have too.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh
from cryptography import x509
from cryptography.hazmat.primitives.serialization import load_pem_private_key

from shared import keys
from shared.config import TransportConfig
from shared.transport import Publisher, Subscription, TransportError, open_transport
from tests.deploy.secure_router import (
    ROUTER_CONFIG,
    SERVICES,
    SITE,
    Certs,
    Connect,
    free_port,
    load_make_certs,
    production_router_config,
    router_config_for_test,
    tls_client,
    wait_until,
)

pytestmark = pytest.mark.integration

#: What each service may publish (ingress ``put`` at the router), as concrete keys of the test.
POINTS = keys.points_key(SITE, "lidar1")
DETECTIONS = keys.detections_key(SITE, "lidar1")
TRACKS = keys.tracks_key(SITE)
OCCUPANCY = keys.occupancy_key(SITE, "lobby")
EVENT = keys.event_key(SITE, "line_cross")
HEALTH = {svc: keys.health_key(SITE, svc, "t1") for svc in SERVICES}
ALL_KEYS = (POINTS, DETECTIONS, TRACKS, OCCUPANCY, EVENT, *HEALTH.values())
ALLOWED_PUT: dict[str, set[str]] = {
    "ingestor": {POINTS, HEALTH["ingestor"]},
    "detector": {DETECTIONS, HEALTH["detector"]},
    "tracker": {TRACKS, HEALTH["tracker"]},
    "counting": {OCCUPANCY, EVENT, HEALTH["counting"]},
    "dashboard": {HEALTH["dashboard"]},
    "mqtt": {HEALTH["mqtt"]},
}


class Collector:
    """Gathers ``(publisher, key)`` pairs from the payloads received by several subscriptions."""

    def __init__(self, subs: list[Subscription]) -> None:
        self.subs = subs
        self.seen: set[tuple[str, str]] = set()
        self.keys_seen: set[str] = set()

    def poll(self) -> set[tuple[str, str]]:
        for sub in self.subs:
            for sample in sub.drain():
                publisher, key, _round = sample.payload.decode().split("|")
                assert key == sample.key
                self.seen.add((publisher, key))
                self.keys_seen.add(sample.key)
        return self.seen


def test_each_service_publishes_only_its_own_keys(connect: Connect) -> None:
    """Every service publishes on every topic; only its own topics reach the (authorised) subscribers."""
    # Publishers and readers are separate sessions: a session delivers its own publications to its own
    # subscribers locally, without the router.
    clients = {svc: connect(svc) for svc in SERVICES}
    # Authorised readers: the detector reads points, the tracker detections, the dashboard the results and health.
    detector_r, tracker_r, dashboard_r = connect("detector"), connect("tracker"), connect("dashboard")
    readers = Collector(
        [
            detector_r.subscribe(keys.all_sensors_key(SITE, "points"), capacity=1024),
            tracker_r.subscribe(keys.all_sensors_key(SITE, "detections"), capacity=1024),
            dashboard_r.subscribe(keys.all_sites_key("tracks"), capacity=1024),
            dashboard_r.subscribe(keys.all_sites_key("occupancy"), capacity=1024),
            dashboard_r.subscribe(keys.all_sites_key("events"), capacity=1024),
            dashboard_r.subscribe(keys.all_sites_key("health"), capacity=1024),
        ]
    )
    # Unauthorised readers: raw points are not for the dashboard, counting or the MQTT bridge (nor detections);
    # tracks are not for the ingestor.
    dashboard_s, counting_s, ingestor_s = connect("dashboard"), connect("counting"), connect("ingestor")
    mqtt_s = connect("mqtt")
    snoopers = Collector(
        [
            dashboard_s.subscribe(keys.all_sensors_key(SITE, "points"), capacity=1024),
            counting_s.subscribe(keys.all_sensors_key(SITE, "points"), capacity=1024),
            mqtt_s.subscribe(keys.all_sensors_key(SITE, "points"), capacity=1024),
            mqtt_s.subscribe(keys.all_sensors_key(SITE, "detections"), capacity=1024),
            ingestor_s.subscribe(TRACKS, capacity=1024),
            ingestor_s.subscribe(DETECTIONS, capacity=1024),
        ]
    )
    pubs: dict[tuple[str, str], Publisher] = {
        (svc, key): clients[svc].publisher(key, congestion="block") for svc in SERVICES for key in ALL_KEYS
    }
    # Every publisher, allowed or not, learns that a subscriber matches its key, so its client does send: a missing
    # message below was dropped by the router, not filtered at the writer.
    assert wait_until(lambda: all(p.has_subscribers() for p in pubs.values()), 5.0), [
        k for k, p in pubs.items() if not p.has_subscribers()
    ]
    rounds = 3
    for r in range(rounds):
        for (svc, key), pub in pubs.items():
            pub.put(f"{svc}|{key}|{r}".encode())

    expected = {(svc, key) for svc, allowed in ALLOWED_PUT.items() for key in allowed}
    assert wait_until(lambda: readers.poll() >= expected, 5.0), sorted(expected - readers.seen)
    time.sleep(0.3)  # grace for anything (wrongly) still in flight
    assert readers.poll() == expected, sorted(readers.seen - expected)
    assert snoopers.poll() == set()
    for sub in readers.subs:
        assert sub.dropped == 0


def test_an_ingestor_cannot_publish_tracks(connect: Connect) -> None:
    """The issue's example: the tracker's tracks arrive, the ingestor's are dropped, its points still arrive."""
    ingestor, tracker, detector, dashboard = (connect(s) for s in ("ingestor", "tracker", "detector", "dashboard"))
    # (readers are other sessions than the publishers: a session delivers to its own subscribers locally)
    tracks_sub = dashboard.subscribe(keys.all_sites_key("tracks"))
    points_sub = detector.subscribe(keys.all_sensors_key(SITE, "points"))
    forged = ingestor.publisher(TRACKS)
    points = ingestor.publisher(POINTS)
    genuine = tracker.publisher(TRACKS)
    assert wait_until(lambda: forged.has_subscribers() and points.has_subscribers() and genuine.has_subscribers(), 5)

    forged.put(b"forged")
    points.put(b"control")  # same client, same link, published after the forged tracks
    genuine.put(b"genuine")
    got_points = points_sub.recv(timeout_s=5.0)
    assert got_points is not None and got_points.payload == b"control"
    got = tracks_sub.recv(timeout_s=5.0)
    assert got is not None and got.payload == b"genuine"
    assert tracks_sub.recv(timeout_s=0.5) is None


def test_snapshot_queries_reach_only_the_tracker(connect: Connect) -> None:
    """Counting and the dashboard query the tracker's snapshot; an ingestor can neither answer nor ask."""
    tracker, counting, dashboard, ingestor = (connect(s) for s in ("tracker", "counting", "dashboard", "ingestor"))
    tracker.queryable(keys.snapshot_key(SITE), lambda key, params: b"tracker-snapshot")
    ingestor.queryable(keys.snapshot_key(SITE), lambda key, params: b"forged-snapshot")
    time.sleep(0.3)  # queryable declarations reach the router
    assert counting.get(keys.snapshot_key(SITE), timeout_s=2.0) == [b"tracker-snapshot"]
    assert dashboard.get(keys.snapshot_key(SITE), timeout_s=2.0) == [b"tracker-snapshot"]
    # Another ingestor session (a session answers its own queries locally).
    assert connect("ingestor").get(keys.snapshot_key(SITE), timeout_s=1.0) == []


def test_liveliness_tokens_only_under_the_own_service(connect: Connect) -> None:
    """Detectors see each other's tokens (the worker pool); a token claiming another service is dropped."""
    det_a, det_b, dashboard, ingestor = (connect(s) for s in ("detector", "detector", "dashboard", "ingestor"))
    pool = det_a.liveliness_watch(keys.liveliness_pattern(SITE, "detector"))
    everyone = dashboard.liveliness_watch("spb/@live/**")
    det_b.liveliness_token(keys.liveliness_key(SITE, "detector", "w2"))
    ingestor.liveliness_token(keys.liveliness_key(SITE, "ingestor", "i1"))
    ingestor.liveliness_token(keys.liveliness_key(SITE, "tracker", "fake"))  # impersonation: must not show
    want_all = {keys.liveliness_key(SITE, "detector", "w2"), keys.liveliness_key(SITE, "ingestor", "i1")}
    assert wait_until(lambda: want_all <= everyone.alive(), 5.0), everyone.alive()
    assert wait_until(lambda: keys.liveliness_key(SITE, "detector", "w2") in pool.alive(), 5.0)
    time.sleep(0.3)
    assert everyone.alive() == want_all
    assert pool.alive() == {keys.liveliness_key(SITE, "detector", "w2")}


def test_a_valid_certificate_with_an_unknown_name_gets_nothing_through(
    connect: Connect, secure_router: str, pki: Certs, tmp_path: Path
) -> None:
    """A certificate of the right CA whose common name is in no subject connects, but default deny stops it all.

    This is also how one certificate is revoked without a new CA: remove its name from the router's subjects.
    """
    make_certs = load_make_certs()
    ca_cert, ca_key = pki["ca"]
    ca = make_certs.Issued(
        load_pem_private_key(ca_key.read_bytes(), None), x509.load_pem_x509_certificate(ca_cert.read_bytes())
    )
    cert, key = make_certs.issue(ca, f"intruder-{SITE}", server=False).write(tmp_path, "intruder")
    detector, ingestor = connect("detector"), connect("ingestor")
    points_sub = detector.subscribe(keys.all_sensors_key(SITE, "points"))
    intruder_cfg = tls_client(secure_router, ca_cert, cert, key)
    with open_transport(intruder_cfg) as intruder, open_transport(intruder_cfg) as spy_session:
        spy = spy_session.subscribe(keys.all_sensors_key(SITE, "points"))
        forged = intruder.publisher(POINTS)
        genuine = ingestor.publisher(POINTS)
        assert wait_until(genuine.has_subscribers, 5.0)
        forged.put(b"forged")
        genuine.put(b"genuine")
        got = points_sub.recv(timeout_s=5.0)
        assert got is not None and got.payload == b"genuine"
        assert points_sub.recv(timeout_s=0.5) is None
        assert spy.recv(timeout_s=0.2) is None  # and it cannot read either


@pytest.mark.parametrize("case", ["cert-from-another-ca", "no-client-cert", "client-distrusts-router"])
def test_a_client_without_a_valid_mutual_tls_identity_cannot_connect(
    case: str, connect: Connect, secure_router: str, pki: Certs, rogue_pki: Certs
) -> None:
    """Mutual TLS, both ways: no session without a certificate of the deployment's CA, or without trusting the router.

    ``cert-from-another-ca``: a valid-looking common name signed by another CA; ``no-client-cert``: knowing the CA
    is not enough; ``client-distrusts-router``: the client checks the router's certificate too.
    """
    connect("tracker")  # control: the router accepts a valid client right now
    ca, (cert, key) = pki["ca"][0], pki[f"tracker-{SITE}"]
    if case == "cert-from-another-ca":
        cert, key = rogue_pki[f"tracker-{SITE}"]
        client = tls_client(secure_router, ca, cert, key, 1500)
    elif case == "no-client-cert":
        client = tls_client(secure_router, ca, None, None, 1500)
    else:
        client = tls_client(secure_router, rogue_pki["ca"][0], cert, key, 1500)
    with pytest.raises(TransportError), open_transport(client):
        pass


def test_plain_tcp_is_not_accepted(pki: Certs) -> None:
    """The router config whitelists TLS only: a plain TCP listener cannot be added by mistake."""
    cfg = router_config_for_test(pki, free_port())
    cfg["listen"]["endpoints"].append(f"tcp/127.0.0.1:{free_port()}")
    with pytest.raises(zenoh.ZError, match="Unsupported protocol: tcp"):
        session = zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))
        session.close()


# ---- the file's structure, without a network ----


def _rules_by_subject(acl: dict[str, Any]) -> dict[str, list[dict[str, Any]]]:
    rules = {r["id"]: r for r in acl["rules"]}
    cns = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    out: dict[str, list[dict[str, Any]]] = {}
    for policy in acl["policies"]:
        for subject in policy["subjects"]:
            for cn in cns[subject]:
                out.setdefault(cn, []).extend(rules[r] for r in policy["rules"])
    return out


def test_router_config_is_tls_only_with_mtls_and_default_deny() -> None:
    """The production file: router mode, TLS-only listener and links, mTLS, no multicast, ACL on, default deny."""
    cfg = production_router_config()
    assert cfg["mode"] == "router"
    assert cfg["listen"]["endpoints"] and all(ep.startswith("tls/") for ep in cfg["listen"]["endpoints"])
    assert all(ep.startswith("tls/") for ep in cfg["connect"]["endpoints"])
    link = cfg["transport"]["link"]
    assert link["protocols"] == ["tls"]
    assert link["tls"]["enable_mtls"] is True
    assert link["tls"]["verify_name_on_connect"] is True
    assert cfg["scouting"]["multicast"]["enabled"] is False
    assert link["rx"]["max_message_size"] == TransportConfig().max_message_size_bytes
    acl = cfg["access_control"]
    assert acl["enabled"] is True
    assert acl["default_permission"] == "deny"
    # zenoh itself accepts the file as it is (unknown keys or bad values are errors).
    zenoh.Config.from_json5(ROUTER_CONFIG.read_text(encoding="utf-8"))


def test_router_acl_ids_and_references_are_consistent() -> None:
    """Ids unique; policies name existing rules and subjects; every one used; allow rules but one linked deny."""
    acl = production_router_config()["access_control"]
    rule_ids = [r["id"] for r in acl["rules"]]
    subject_ids = [s["id"] for s in acl["subjects"]]
    assert len(rule_ids) == len(set(rule_ids))
    assert len(subject_ids) == len(set(subject_ids))
    used_rules = {r for p in acl["policies"] for r in p["rules"]}
    used_subjects = {s for p in acl["policies"] for s in p["subjects"]}
    assert used_rules == set(rule_ids)
    assert used_subjects == set(subject_ids)
    linked_rules = {r for p in acl["policies"] if p["subjects"] == ["linked-routers"] for r in p["rules"]}
    for rule in acl["rules"]:
        # Default deny: rules open what a service needs; the one deny keeps linked routers off this site's keys.
        if rule["permission"] == "deny":
            assert rule["id"] in linked_rules and rule["flows"] == ["ingress"], rule["id"]
            assert sorted(rule["key_exprs"]) == sorted([f"spb/{SITE}/**", f"spb/@live/{SITE}/**"])
        else:
            assert rule["permission"] == "allow", rule["id"]
        assert rule["flows"], rule["id"]
        for ke in rule["key_exprs"]:
            assert ke.startswith("spb/"), (rule["id"], ke)
            zenoh.KeyExpr(ke)  # a valid key expression
        if rule["id"] in linked_rules and rule["permission"] == "allow":
            # Raw points and detections never leave the building.
            for key in (POINTS, DETECTIONS):
                assert not any(zenoh.KeyExpr(ke).intersects(zenoh.KeyExpr(key)) for ke in rule["key_exprs"])
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    linked = subjects.pop("linked-routers")
    assert subjects == {svc: [f"{svc}-{SITE}"] for svc in SERVICES}
    assert linked and all(cn.startswith("router-") and cn != f"router-{SITE}" for cn in linked)


def test_router_acl_grants_publications_exactly_as_the_security_test_expects() -> None:
    """Ingress ``put`` per certificate name in the file equals the table the network tests check, key by key."""
    by_cn = _rules_by_subject(production_router_config()["access_control"])
    for svc in SERVICES:
        granted = [
            ke
            for rule in by_cn[f"{svc}-{SITE}"]
            if "put" in rule["messages"] and "ingress" in rule["flows"]
            for ke in rule["key_exprs"]
        ]
        for key in ALL_KEYS:
            matched = any(zenoh.KeyExpr(ke).includes(zenoh.KeyExpr(key)) for ke in granted)
            assert matched == (key in ALLOWED_PUT[svc]), (svc, key)


def test_the_mqtt_bridge_reads_the_site_results_but_no_raw_data(connect: Connect) -> None:
    """The bridge's certificate gets occupancy, events and tracks of its site; points and detections never."""
    counting, tracker, ingestor, bridge = (connect(s) for s in ("counting", "tracker", "ingestor", "mqtt"))
    results = [bridge.subscribe(k, capacity=64) for k in (OCCUPANCY, EVENT, TRACKS)]
    raw = bridge.subscribe(POINTS, capacity=64)
    pubs = [counting.publisher(OCCUPANCY), counting.publisher(EVENT), tracker.publisher(TRACKS)]
    points = ingestor.publisher(POINTS)
    assert wait_until(lambda: all(p.has_subscribers() for p in pubs), 5.0)
    for p in pubs:
        p.put(b"result")
    points.put(b"raw")
    for sub in results:
        got = sub.recv(timeout_s=5.0)
        assert got is not None and got.payload == b"result"
    assert raw.recv(timeout_s=0.5) is None
