"""The counting service end to end: TrackFrames in, Events/Occupancy/metrics/history/HTTP out, restart mid-way."""

from __future__ import annotations

import json
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from pathlib import Path

import pytest

from services.counting.api import HistoryApi
from services.counting.service import CountingService, CountingServiceConfig
from shared import keys
from shared.codec import decode, encode
from shared.config import MetricsConfig, SiteConfig
from shared.messages import Event, Occupancy, Track, TrackFrame, TrackState
from shared.transport import Transport

DT_NS = 100_000_000


def site(name: str) -> SiteConfig:
    return SiteConfig.model_validate(
        {
            "site": name,
            "lines": [{"id": "door", "a": [0.0, -2.0], "b": [0.0, 2.0]}],
            "zones": [{"id": "hall", "polygon": [[-6.0, -3.0], [-1.0, -3.0], [-1.0, 3.0], [-6.0, 3.0]], "limit": 1}],
        }
    )


def tf(site_id: str, i: int, people: dict[int, float], t0_ns: int) -> bytes:
    """A TrackFrame ``i`` frames after ``t0_ns`` (stamps near the host clock: counting refuses others)."""
    tracks = [
        Track(
            id=tid,
            state=TrackState.ACTIVE,
            box=(x, 0.3 * tid, 0.85, 0.5, 0.5, 1.7, 0.0),
            velocity_mps=(0.0, 0.0),
            acceleration_mps2=(0.0, 0.0),
            score=0.9,
            age_s=1.0,
            hits=5,
            since_update_s=0.0,
        )
        for tid, x in people.items()
    ]
    return encode(TrackFrame(site=site_id, stamp_ns=t0_ns + i * DT_NS, seq=i, tracks=tracks))


def positions(i: int) -> dict[int, float]:
    """Three people walk from x = 3 to x = -4 (0.2 m per frame), starting 5 frames apart, then stand there."""
    out = {}
    for tid in range(3):
        k = i - 5 * tid
        if k >= 0:
            out[tid + 1] = 3.0 - 0.2 * min(k, 35)
    return out


def make_service(cfg: CountingServiceConfig, t: Transport) -> tuple[CountingService, threading.Event, threading.Thread]:
    svc = CountingService(cfg, [site("hq"), site("annex")], t)
    stop = threading.Event()
    th = threading.Thread(target=svc.run, args=(stop,), daemon=True)
    th.start()
    return svc, stop, th


def wait_for(cond: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


def test_counting_service_journey(transport_factory: Callable[[], Transport], tmp_path: Path) -> None:
    cfg = CountingServiceConfig(
        sites=[],
        state_path=tmp_path / "state.json",
        history_path=tmp_path / "h.sqlite",
        metrics=MetricsConfig(port=0),
        occupancy_period_s=0.2,
        state_save_s=0.2,
    )
    svc_t, pub_t, watch_t = transport_factory(), transport_factory(), transport_factory()
    ev_sub = watch_t.subscribe("spb/*/events/*", "fifo", 1000)
    occ_sub = watch_t.subscribe(keys.all_sites_key("occupancy"), "fifo", 1000)
    svc, stop, th = make_service(cfg, svc_t)
    pubs = {s: pub_t.publisher(keys.tracks_key(s)) for s in ("hq", "annex")}
    time.sleep(0.5)
    n_frames = 50
    t0_ns = time.time_ns() - n_frames * DT_NS
    for i in range(25):
        pubs["hq"].put(tf("hq", i, positions(i), t0_ns))
        pubs["annex"].put(tf("annex", i, positions(i), t0_ns))
        time.sleep(0.005)
    assert wait_for(lambda: svc.frames == 50)
    # Restart mid-way: the second instance continues from the saved state.
    stop.set()
    th.join(5.0)
    svc.close()
    svc, stop, th = make_service(cfg, transport_factory())
    time.sleep(0.5)
    for i in range(25, n_frames):
        pubs["hq"].put(tf("hq", i, positions(i), t0_ns))
        pubs["annex"].put(tf("annex", i, positions(i), t0_ns))
        time.sleep(0.005)
    assert wait_for(lambda: svc.frames == 50)
    counts = svc.counts()
    for s in ("hq", "annex"):
        assert counts["sites"][s]["lines"]["door"] == {"in": 3, "out": 0}
        assert counts["sites"][s]["zones"]["hall"]["occupancy"] == 3
        assert counts["sites"][s]["zones"]["hall"]["enters"] == 3
    # Nobody is in view at the end; the hall still holds the three (absent for less than 2 s).
    assert counts["rollup"] == {"people": 6, "occupancy": 6, "in": 6, "out": 0, "sites": 2}

    events: list[Event] = []

    def six_crossings() -> bool:
        events.extend(decode(s.payload, Event) for s in ev_sub.drain())
        return sum(1 for e in events if e.kind == "line_cross") == 6

    assert wait_for(six_crossings)
    crosses = sorted((e.site, e.track_id, e.direction) for e in events if e.kind == "line_cross")
    assert crosses == sorted((s, tid, "in") for s in ("hq", "annex") for tid in (1, 2, 3))
    limits = [e for e in events if e.kind == "occupancy_limit"]
    assert {e.site for e in limits} == {"hq", "annex"} and all(e.detail.startswith("exceeded") for e in limits)
    assert len(limits) == 2
    occ: list[Occupancy] = []

    def three_inside() -> bool:
        occ.extend(decode(s.payload, Occupancy) for s in occ_sub.drain())
        return any(o.count == 3 for o in occ)

    assert wait_for(three_inside)
    assert max(o.count for o in occ if o.site == "hq") == 3

    # Prometheus figures by site, zone and line, and the roll-up.
    assert wait_for(lambda: b"spb_rollup_occupancy 6.0" in _metrics(svc))
    text = _metrics(svc).decode()
    assert 'spb_zone_occupancy{site="annex",zone="hall"} 3.0' in text
    assert 'spb_line_count{direction="in",line="door",site="hq"} 3.0' in text
    assert 'spb_zone_over_limit{site="hq",zone="hall"} 1.0' in text

    # History over HTTP: aggregates agree with the events, CSV export, bearer token.
    api = HistoryApi(svc.history, svc.counts, token="s3cret")
    try:
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(f"{api.url}/api/v1/counts", timeout=5)
        assert err.value.code == 401
        hdr = {"Authorization": "Bearer s3cret"}
        q = f"{api.url}/api/v1/history?since_s=0&until_s={2**40}&kind=line&resolution=minute"
        body = json.loads(urllib.request.urlopen(urllib.request.Request(q, headers=hdr), timeout=5).read())
        assert sum(r["n_in"] for r in body["rows"]) == 6
        csv = urllib.request.urlopen(urllib.request.Request(q + "&format=csv", headers=hdr), timeout=5).read()
        lines = csv.decode().splitlines()
        assert lines[0].startswith("site,kind,target") and len(lines) == len(body["rows"]) + 1
        live = json.loads(
            urllib.request.urlopen(urllib.request.Request(f"{api.url}/api/v1/counts", headers=hdr), timeout=5).read()
        )
        assert live["rollup"]["in"] == 6
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(urllib.request.Request(q + "&resolution=week", headers=hdr), timeout=5)
        assert err.value.code == 400
    finally:
        api.close()
        stop.set()
        th.join(5.0)
        svc.close()


def _metrics(svc: CountingService) -> bytes:
    assert svc.ctx.metrics_address is not None
    host, port = svc.ctx.metrics_address
    body: bytes = urllib.request.urlopen(f"http://{host}:{port}/metrics", timeout=5).read()
    return body


def test_bad_payloads_are_counted_not_fatal(tmp_path: Path) -> None:
    from shared.transport_memory import MemoryBus, MemoryTransport

    cfg = CountingServiceConfig(
        sites=[], state_path=tmp_path / "s.json", history_path=None, metrics=MetricsConfig(enabled=False)
    )
    svc = CountingService(cfg, [site("hq")], MemoryTransport(MemoryBus()))
    try:
        t0_ns = time.time_ns()
        assert svc.handle_frame(b"\x00garbage") == []
        assert svc.handle_frame(tf("other", 0, {1: 0.0}, t0_ns)) == []
        assert svc.decode_errors == 1 and svc.unknown_site == 1
        assert svc.handle_frame(tf("hq", 0, {1: 1.0}, t0_ns)) == []
        assert svc.drops() == {**dict.fromkeys(svc.drops(), 0), "decode": 1, "unknown_site": 1}
    finally:
        svc.close()
