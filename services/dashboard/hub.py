"""The dashboard's view of the deployment, kept current from Zenoh subscriptions (no web code here).

One background thread drains the subscriptions (``spb/*/tracks``, occupancy, events, health, liveliness) into a
per-site state: latest tracks with short trails, zone occupancy, line in/out totals (from the running totals carried
by ``line_cross`` events), recent events, frame rates, and the services that are up. :meth:`DashboardHub.state`
returns a JSON-able snapshot of one site for the browser.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from prometheus_client import CollectorRegistry, Counter

from shared import keys
from shared.codec import CodecError, decode
from shared.config import SiteConfig
from shared.messages import Event, EventKind, Health, Occupancy, TrackFrame
from shared.transport import ChannelClosed, Transport

log = logging.getLogger(__name__)

MAX_TRAIL_POINTS = 200
MAX_EVENTS = 50


@dataclass
class _SiteView:
    config: SiteConfig | None
    frame: TrackFrame | None = None
    frame_received_ns: int = 0
    trails: dict[int, deque[tuple[int, float, float]]] = field(default_factory=dict)
    occupancy: dict[str, Occupancy] = field(default_factory=dict)
    lines: dict[str, dict[str, int]] = field(default_factory=dict)
    events: deque[Event] = field(default_factory=lambda: deque(maxlen=MAX_EVENTS))
    frame_times: deque[float] = field(default_factory=lambda: deque(maxlen=200))
    latency_ms: deque[float] = field(default_factory=lambda: deque(maxlen=200))


class DashboardHub:
    """Subscribes to every site's outputs on ``transport`` and keeps the dashboard's state.

    Args:
        transport: an open transport.
        sites: site configs with the geometry to draw (zones, lines, sensors); sites seen on the bus but not
            configured are shown too, without geometry.
        trail_s: length of the track trails, seconds.
        max_sites: cap of distinct sites kept.
        registry: Prometheus registry for ``spb_dashboard_bad_messages_total{reason}`` (a private one when None).
    """

    def __init__(
        self,
        transport: Transport,
        sites: list[SiteConfig],
        trail_s: float = 10.0,
        max_sites: int = 256,
        registry: CollectorRegistry | None = None,
    ) -> None:
        if trail_s <= 0:
            raise ValueError(f"trail_s must be > 0, got {trail_s}")
        self.transport = transport
        self.trail_ns = int(trail_s * 1e9)
        self.max_sites = max_sites
        self._lock = threading.Lock()
        self._sites: dict[str, _SiteView] = {s.site: _SiteView(s) for s in sites}
        self._health: dict[tuple[str, str, str], tuple[Health, int]] = {}
        self.decode_errors = 0
        self._bad: dict[str, int] = {}
        self._bad_counter = Counter(
            "spb_dashboard_bad_messages",
            "Messages the dashboard dropped, by reason (decode: not a valid message; apply: could not be shown)",
            ["reason"],
            registry=registry if registry is not None else CollectorRegistry(),
        )
        self._subs = [
            transport.subscribe(keys.all_sites_key("tracks"), "ring", 64),
            transport.subscribe(keys.all_sites_key("occupancy"), "fifo", 1024),
            transport.subscribe(keys.all_sites_key("events"), "fifo", 1024),
            transport.subscribe(keys.all_sites_key("health"), "fifo", 1024),
        ]
        self._live = transport.liveliness_watch(f"{keys.ROOT}/{keys.LIVE}/**")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="dashboard-hub", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------------------------------ intake
    def _view(self, site: str) -> _SiteView | None:
        view = self._sites.get(site)
        if view is None and len(self._sites) < self.max_sites:
            view = self._sites[site] = _SiteView(None)
        return view

    def _on_tracks(self, payload: bytes, received_ns: int) -> None:
        frame = decode(payload, TrackFrame)
        with self._lock:
            view = self._view(frame.site)
            if view is None:
                return
            view.frame = frame
            view.frame_received_ns = received_ns
            view.frame_times.append(time.monotonic())
            if frame.published_ns:
                view.latency_ms.append(max(0.0, (received_ns - frame.stamp_ns) / 1e6))
            live = set()
            for t in frame.tracks:
                live.add(t.id)
                trail = view.trails.setdefault(t.id, deque(maxlen=MAX_TRAIL_POINTS))
                trail.append((frame.stamp_ns, t.box[0], t.box[1]))
                while trail and frame.stamp_ns - trail[0][0] > self.trail_ns:
                    trail.popleft()
            for tid in [tid for tid in view.trails if tid not in live]:
                del view.trails[tid]

    def _on_occupancy(self, payload: bytes) -> None:
        occ = decode(payload, Occupancy)
        with self._lock:
            view = self._view(occ.site)
            if view is not None:
                view.occupancy[occ.zone] = occ

    def _on_event(self, payload: bytes) -> None:
        ev = decode(payload, Event)
        with self._lock:
            view = self._view(ev.site)
            if view is None:
                return
            view.events.append(ev)
            if ev.kind == EventKind.LINE_CROSS and ev.line is not None and ev.direction and ev.count is not None:
                totals = view.lines.setdefault(ev.line, {"in": 0, "out": 0})
                totals[ev.direction] = ev.count

    def _on_health(self, payload: bytes, received_ns: int) -> None:
        h = decode(payload, Health)
        with self._lock:
            self._health[(h.site, h.service, h.instance)] = (h, received_ns)
            if len(self._health) > 4096:
                oldest = min(self._health, key=lambda k: self._health[k][1])
                del self._health[oldest]

    def _run(self) -> None:
        handlers = (
            lambda s: self._on_tracks(s.payload, s.received_ns),
            lambda s: self._on_occupancy(s.payload),
            lambda s: self._on_event(s.payload),
            lambda s: self._on_health(s.payload, s.received_ns),
        )
        while not self._stop.is_set():
            got = False
            for sub, handle in zip(self._subs, handlers, strict=True):
                try:
                    for sample in sub.drain():
                        got = True
                        try:
                            handle(sample)
                        except CodecError as exc:
                            self._count_bad("decode")
                            log.warning("message on %s dropped: %s", sample.key, exc)
                        except Exception:
                            self._count_bad("apply")
                            log.exception("message on %s could not be applied", sample.key)
                except ChannelClosed:
                    return
            if not got:
                self._stop.wait(0.02)

    def _count_bad(self, reason: str) -> None:
        with self._lock:
            self.decode_errors += 1
            self._bad[reason] = self._bad.get(reason, 0) + 1
        self._bad_counter.labels(reason).inc()

    # ------------------------------------------------------------------------------------------ views
    def bad_messages(self) -> dict[str, int]:
        """Messages dropped so far, by reason (``decode``, ``apply``)."""
        with self._lock:
            return dict(self._bad)

    def sites(self) -> list[str]:
        """Every site known (configured or seen), sorted."""
        with self._lock:
            return sorted(self._sites)

    def services(self) -> list[dict[str, Any]]:
        """Every service instance: up (liveliness), last health, per site."""
        alive = self._live.alive()
        now = time.time_ns()
        rows: dict[tuple[str, str, str], dict[str, Any]] = {}
        for key in alive:
            try:
                pk = keys.parse_key(key)
            except ValueError:
                continue
            if pk.service and pk.instance:
                rows[(pk.site, pk.service, pk.instance)] = {"up": True}
        with self._lock:
            health = dict(self._health)
        for k, (h, received) in health.items():
            row = rows.setdefault(k, {"up": False})
            row.update(
                status=h.status.value,
                rates=h.rates,
                drops=h.drops,
                latency_ms=h.latency_ms,
                sensors={s: v.model_dump(mode="json") for s, v in h.sensors.items()},
                detail=h.detail,
                health_age_s=(now - received) / 1e9,
            )
        out = []
        for (site, service, instance), row in sorted(rows.items()):
            out.append({"site": site, "service": service, "instance": instance, **row})
        return out

    def state(self, site: str) -> dict[str, Any] | None:
        """A JSON-able snapshot of one site for the browser; None for an unknown site."""
        now = time.monotonic()
        with self._lock:
            view = self._sites.get(site)
            if view is None:
                return None
            cfg = view.config
            frame = view.frame
            tracks = []
            if frame is not None:
                for t in frame.tracks:
                    x, y, z, length, width, height, yaw = t.box
                    tracks.append(
                        {
                            "id": t.id,
                            "state": t.state.value,
                            "x": x,
                            "y": y,
                            "z": z,
                            "h": height,
                            "yaw": yaw,
                            "l": length,
                            "w": width,
                            "vx": t.velocity_mps[0],
                            "vy": t.velocity_mps[1],
                            "sensors": t.sensors,
                            "age_s": t.age_s,
                            "score": t.score,
                        }
                    )
            trails = {str(tid): [[round(px, 3), round(py, 3)] for _, px, py in tr] for tid, tr in view.trails.items()}
            recent = [ft for ft in view.frame_times if now - ft < 5.0]
            rate_hz = (
                (len(recent) - 1) / (recent[-1] - recent[0]) if len(recent) > 1 and recent[-1] > recent[0] else 0.0
            )
            lat = sorted(view.latency_ms)
            zones = []
            zone_ids = [z.id for z in cfg.zones] if cfg else []
            zone_ids += [z for z in view.occupancy if z not in zone_ids]
            for zid in zone_ids:
                zc = next((z for z in cfg.zones if z.id == zid), None) if cfg else None
                occ = view.occupancy.get(zid)
                zones.append(
                    {
                        "id": zid,
                        "polygon": [list(p) for p in zc.polygon] if zc else [],
                        "count": occ.count if occ else None,
                        "limit": zc.limit if zc else (occ.limit if occ else None),
                    }
                )
            lines = []
            line_ids = [ln.id for ln in cfg.lines] if cfg else []
            line_ids += [ln for ln in view.lines if ln not in line_ids]
            for lid in line_ids:
                lc = next((ln for ln in cfg.lines if ln.id == lid), None) if cfg else None
                totals = view.lines.get(lid, {"in": 0, "out": 0})
                lines.append({"id": lid, "a": list(lc.a) if lc else None, "b": list(lc.b) if lc else None, **totals})
            sensors = [
                {"id": s.id, "x": s.pose.position_m[0], "y": s.pose.position_m[1], "yaw_deg": s.pose.rotation_deg[2]}
                for s in (cfg.sensors if cfg else [])
            ]
            events = [
                {
                    "stamp_ns": e.stamp_ns,
                    "kind": e.kind.value,
                    "zone": e.zone,
                    "line": e.line,
                    "track_id": e.track_id,
                    "direction": e.direction,
                    "detail": e.detail,
                }
                for e in list(view.events)[-20:]
            ]
            stamp = frame.stamp_ns if frame else None
            seq = frame.seq if frame else None
        active = sum(1 for t in tracks if t["state"] == "active")
        return {
            "site": site,
            "stamp_ns": stamp,
            "seq": seq,
            "tracks": tracks,
            "trails": trails,
            "zones": zones,
            "lines": lines,
            "sensors": sensors,
            "events": events,
            "totals": {
                "active": active,
                "in": sum(ln["in"] for ln in lines),
                "out": sum(ln["out"] for ln in lines),
            },
            "rates": {
                "tracks_hz": round(rate_hz, 2),
                "latency_p50_ms": round(lat[len(lat) // 2], 1) if lat else None,
                "latency_p99_ms": round(lat[min(len(lat) - 1, int(len(lat) * 0.99))], 1) if lat else None,
            },
        }

    def close(self) -> None:
        """Stop the thread and undeclare the subscriptions."""
        self._stop.set()
        self._thread.join(timeout=2.0)
        for sub in self._subs:
            sub.close()
        self._live.close()
