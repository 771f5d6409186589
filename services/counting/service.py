"""The counting consumer: TrackFrames of one or more sites in, Occupancy and Events out, history and metrics.

``spbtrack count --site deploy/config/site-hq.yaml [--site ...] [--config counting.yaml]``. Per site it runs a
:class:`~services.counting.core.SiteCounter`, publishes ``spb/<site>/zones/<zone>/occupancy`` (on every change and
every ``occupancy_period_s``) and ``spb/<site>/events/<kind>``, stores events and aggregates in the history, keeps
Prometheus figures by site, zone and line plus a roll-up over all sites, persists its counters atomically and
serves the history over HTTP (:mod:`services.counting.api`).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path
from typing import Any

from prometheus_client import Counter, Gauge, Histogram
from pydantic import BaseModel, ConfigDict, Field

from services.counting.core import CountingOptions, ResetSchedule, SiteCounter, roll_up
from services.counting.history import HistoryStore, SqliteHistory
from shared import keys
from shared.atomic import atomic_write_bytes
from shared.codec import CodecError, decode, encode
from shared.config import LogConfig, MetricsConfig, ServiceSettings, SiteConfig, TransportConfig, load_site
from shared.messages import Event, EventKind, HealthStatus, Occupancy, TrackFrame
from shared.service import ServiceContext
from shared.transport import ChannelClosed, Closeable, Publisher, Transport

log = logging.getLogger(__name__)

STATE_FILE_VERSION = 1


class ApiConfig(BaseModel):
    """The history HTTP API."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    enabled: bool = Field(True, description="Serve the count history and current counts over HTTP")
    host: str = Field("127.0.0.1", description="Bind address; localhost unless exposed on purpose")
    port: int = Field(8091, ge=0, le=65535, description="TCP port; 0 picks a free port (logged at start)")
    token: str | None = Field(None, description="Bearer token required on every request when set")


class CountingServiceConfig(ServiceSettings, env_prefix="SPB_COUNT__"):
    """Config of ``spbtrack count``."""

    sites: list[Path] = Field(default_factory=list, description="Site config YAML files to count (one or more)")
    instance: str | None = Field(None, description="Instance id; <hostname>-<pid> when unset")
    transport: TransportConfig = Field(default_factory=TransportConfig, description="Zenoh connection")
    metrics: MetricsConfig = Field(default_factory=MetricsConfig, description="Prometheus endpoint")
    log: LogConfig = Field(default_factory=LogConfig, description="Logging")
    counting: CountingOptions = Field(default_factory=CountingOptions, description="Counting rules")
    reset: ResetSchedule = Field(default_factory=ResetSchedule, description="When counters go back to zero")
    state_path: Path = Field(Path("var/counting-state.json"), description="Counter state file (atomic writes)")
    state_save_s: float = Field(5.0, gt=0.0, le=3600.0, description="Counter state save period, seconds")
    history_path: Path | None = Field(
        Path("var/count-history.sqlite"), description="SQLite history file; unset keeps no history"
    )
    history_retention_days: float = Field(
        90.0, gt=0.0, le=36_500.0, description="Raw events older than this are pruned (aggregates stay), days"
    )
    occupancy_period_s: float = Field(
        1.0, gt=0.0, le=60.0, description="Occupancy is republished at least this often, seconds"
    )
    input_capacity: int = Field(256, ge=1, le=100_000, description="TrackFrames queued before drops, frames")
    api: ApiConfig = Field(default_factory=ApiConfig, description="History HTTP API")


class CountingService:
    """Counts one or more sites on an open transport; :meth:`run` until ``stop`` is set.

    Args:
        cfg: the service config.
        sites: the site configs (loaded from ``cfg.sites`` by the command).
        transport: an open transport.
        history: history store; from ``cfg.history_path`` when None.
    """

    def __init__(
        self,
        cfg: CountingServiceConfig,
        sites: list[SiteConfig],
        transport: Transport,
        history: HistoryStore | None = None,
    ) -> None:
        if not sites:
            raise ValueError("the counting service needs at least one site")
        self.cfg = cfg
        self.transport = transport
        self.counters: dict[str, SiteCounter] = {s.site: SiteCounter(s, cfg.counting, cfg.reset) for s in sites}
        if len(self.counters) != len(sites):
            raise ValueError("duplicate site ids among the counted sites")
        self.history: HistoryStore | None = history
        if self.history is None and cfg.history_path is not None:
            self.history = SqliteHistory(cfg.history_path)
        self.lock = threading.Lock()
        self.ctx = ServiceContext(
            transport, sites[0].site, "counting", cfg.instance, cfg.metrics, collect_health=self._health
        )
        self._extra_tokens: list[Closeable] = [
            transport.liveliness_token(keys.liveliness_key(s.site, "counting", self.ctx.instance)) for s in sites[1:]
        ]
        self._setup_metrics()
        self._occ_pubs: dict[tuple[str, str], Publisher] = {}
        self._event_pubs: dict[tuple[str, str], Publisher] = {}
        for s in sites:
            for z in s.zones:
                self._occ_pubs[(s.site, z.id)] = transport.publisher(keys.occupancy_key(s.site, z.id), "block")
            for kind in EventKind:
                self._event_pubs[(s.site, kind.value)] = transport.publisher(keys.event_key(s.site, kind), "block")
        self._last_occ: dict[tuple[str, str], tuple[int, ...]] = {}
        self._last_occ_publish = 0.0
        self._last_save = time.monotonic()
        self._last_prune = 0.0
        self.frames = 0
        self.decode_errors = 0
        self.unknown_site = 0
        self._frame_times: list[float] = []
        self._load_state()
        self._subs = [transport.subscribe(keys.tracks_key(s.site), "fifo", cfg.input_capacity) for s in sites]

    # ------------------------------------------------------------------------------------------ metrics
    def _setup_metrics(self) -> None:
        r = self.ctx.registry
        self.m_occupancy = Gauge("spb_zone_occupancy", "Active tracks inside a zone", ["site", "zone"], registry=r)
        self.m_limit = Gauge("spb_zone_limit", "Occupancy limit of a zone (absent: none)", ["site", "zone"], registry=r)
        self.m_over = Gauge("spb_zone_over_limit", "1 while a zone is above its limit", ["site", "zone"], registry=r)
        self.m_zone_events = Counter("spb_zone_events", "Zone enters and exits", ["site", "zone", "kind"], registry=r)
        self.m_dwell = Histogram(
            "spb_zone_dwell_seconds",
            "Time spent in a zone per visit",
            ["site", "zone"],
            registry=r,
            buckets=(1, 5, 15, 30, 60, 120, 300, 600, 1800, 3600, 7200),
        )
        self.m_crossings = Counter(
            "spb_line_crossings", "Line crossings (monotonic)", ["site", "line", "direction"], registry=r
        )
        self.m_line_count = Gauge(
            "spb_line_count",
            "Line crossings since the last scheduled reset",
            ["site", "line", "direction"],
            registry=r,
        )
        self.m_people = Gauge("spb_site_people", "Active tracks of a site", ["site"], registry=r)
        self.m_frames = Counter("spb_counting_frames", "TrackFrames counted", ["site"], registry=r)
        self.m_drops = Counter("spb_counting_drops", "TrackFrames dropped, by reason", ["reason"], registry=r)
        self.m_lag = Gauge("spb_counting_lag_seconds", "Now minus the stamp of the last frame", ["site"], registry=r)
        self.m_roll_people = Gauge("spb_rollup_people", "Active tracks over all counted sites", registry=r)
        self.m_roll_occ = Gauge("spb_rollup_occupancy", "Zone occupancy summed over all counted sites", registry=r)
        self.m_roll_line = Gauge(
            "spb_rollup_line_count", "Line crossings since reset summed over all sites", ["direction"], registry=r
        )
        for site, c in self.counters.items():
            for z in c.zones:
                if z.limit is not None:
                    self.m_limit.labels(site, z.id).set(z.limit)

    def _update_metrics(self) -> None:
        for site, c in self.counters.items():
            self.m_people.labels(site).set(c.active_tracks)
            for z in c.zones:
                self.m_occupancy.labels(site, z.id).set(len(c.occupancy_ids(z.id)))
                self.m_over.labels(site, z.id).set(1 if c.over_limit(z.id) else 0)
            for line_id, t in c.line_totals.items():
                self.m_line_count.labels(site, line_id, "in").set(t.n_in)
                self.m_line_count.labels(site, line_id, "out").set(t.n_out)
            if c.last_stamp_ns is not None:
                self.m_lag.labels(site).set(max(0.0, (time.time_ns() - c.last_stamp_ns) / 1e9))
        ru = roll_up(self.counters)
        self.m_roll_people.set(ru.people)
        self.m_roll_occ.set(ru.occupancy)
        self.m_roll_line.labels("in").set(ru.n_in)
        self.m_roll_line.labels("out").set(ru.n_out)

    def _health(self) -> dict[str, Any]:
        now = time.monotonic()
        recent = [t for t in self._frame_times if now - t < 5.0]
        self._frame_times = recent
        drops = {"decode": self.decode_errors, "unknown_site": self.unknown_site}
        drops["queue"] = sum(s.dropped for s in self._subs) if hasattr(self, "_subs") else 0
        status = HealthStatus.OK if recent else HealthStatus.DEGRADED
        return {
            "status": status,
            "rates": {"frames_in": len(recent) / 5.0},
            "drops": drops,
            "detail": "" if recent else "no TrackFrames in the last 5 s",
        }

    # ------------------------------------------------------------------------------------------ state
    def _load_state(self) -> None:
        path = self.cfg.state_path
        if not path.exists():
            return
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
            if data.get("version") != STATE_FILE_VERSION:
                raise ValueError(f"state file version {data.get('version')!r} is not {STATE_FILE_VERSION}")
            for site, state in data.get("sites", {}).items():
                if site in self.counters:
                    self.counters[site].load_state(state)
            log.info("counter state restored from %s", path)
        except (OSError, ValueError) as exc:
            log.error("counter state %s not restored, starting from zero: %s", path, exc)
            self.ctx.errors.labels("state_restore").inc()

    def save_state(self) -> None:
        """Write every site's counter state to ``state_path`` atomically."""
        with self.lock:
            data = {
                "version": STATE_FILE_VERSION,
                "saved_ns": time.time_ns(),
                "sites": {site: c.state_dict() for site, c in self.counters.items()},
            }
        try:
            atomic_write_bytes(self.cfg.state_path, json.dumps(data).encode())
        except OSError as exc:
            log.error("counter state not saved to %s: %s", self.cfg.state_path, exc)
            self.ctx.errors.labels("state_save").inc()

    # ------------------------------------------------------------------------------------------ loop
    def handle_frame(self, payload: bytes) -> list[Event]:
        """Decode and count one TrackFrame payload; returns its events (empty on a dropped frame)."""
        try:
            frame = decode(payload, TrackFrame)
        except CodecError as exc:
            self.decode_errors += 1
            self.m_drops.labels("decode").inc()
            log.warning("TrackFrame dropped: %s", exc)
            return []
        counter = self.counters.get(frame.site)
        if counter is None:
            self.unknown_site += 1
            self.m_drops.labels("unknown_site").inc()
            return []
        with self.lock:
            before = counter.out_of_order
            events = counter.process(frame)
            if counter.out_of_order != before:
                self.m_drops.labels("out_of_order").inc()
        self.frames += 1
        self._frame_times.append(time.monotonic())
        if len(self._frame_times) > 10_000:
            self._frame_times = self._frame_times[-5_000:]
        self.m_frames.labels(frame.site).inc()
        for e in events:
            self._publish_event(e)
        if self.history is not None and events:
            try:
                self.history.record_events(events)
            except Exception as exc:  # a full disk must not stop the counting
                log.error("history write failed: %s", exc)
                self.ctx.errors.labels("history").inc()
        self._publish_occupancy(frame.site, force=False)
        return events

    def _publish_event(self, e: Event) -> None:
        self._event_pubs[(e.site, e.kind.value)].put(encode(e))
        if e.kind == EventKind.LINE_CROSS and e.line is not None and e.direction is not None:
            self.m_crossings.labels(e.site, e.line, e.direction).inc()
        elif e.kind in (EventKind.ZONE_ENTER, EventKind.ZONE_EXIT) and e.zone is not None:
            self.m_zone_events.labels(e.site, e.zone, e.kind.value).inc()
            if e.kind == EventKind.ZONE_EXIT and e.dwell_s is not None:
                self.m_dwell.labels(e.site, e.zone).observe(e.dwell_s)

    def _publish_occupancy(self, site: str, force: bool) -> None:
        counter = self.counters[site]
        with self.lock:
            msgs: list[Occupancy] = counter.occupancy(counter.last_stamp_ns or time.time_ns())
        for occ in msgs:
            ids = tuple(occ.track_ids)
            key = (site, occ.zone)
            if not force and self._last_occ.get(key) == ids:
                continue
            self._last_occ[key] = ids
            self._occ_pubs[key].put(encode(occ))
            if self.history is not None:
                try:
                    self.history.record_occupancy(site, occ.zone, occ.stamp_ns, occ.count)
                except Exception as exc:
                    log.error("history write failed: %s", exc)
                    self.ctx.errors.labels("history").inc()

    def tick(self) -> None:
        """Periodic work: occupancy republish, metrics, state save, history pruning."""
        now = time.monotonic()
        if now - self._last_occ_publish >= self.cfg.occupancy_period_s:
            self._last_occ_publish = now
            for site in self.counters:
                self._publish_occupancy(site, force=True)
            self._update_metrics()
        if now - self._last_save >= self.cfg.state_save_s:
            self._last_save = now
            self.save_state()
        if self.history is not None and now - self._last_prune >= 3600.0:
            self._last_prune = now
            cutoff = time.time_ns() - int(self.cfg.history_retention_days * 86_400e9)
            try:
                self.history.prune(cutoff)
            except Exception as exc:
                log.error("history prune failed: %s", exc)

    def run(self, stop: threading.Event) -> None:
        """Count until ``stop`` is set, then save the state."""
        try:
            while not stop.is_set():
                got = False
                for sub in self._subs:
                    try:
                        while (sample := sub.try_recv()) is not None:
                            got = True
                            try:
                                self.handle_frame(sample.payload)
                            except Exception:  # one bad frame must not stop the counting
                                log.exception("TrackFrame on %s could not be counted", sample.key)
                                self.ctx.errors.labels("frame").inc()
                    except ChannelClosed:
                        stop.set()
                self.tick()
                if not got:
                    stop.wait(0.02)
        finally:
            self.save_state()

    def counts(self) -> dict[str, Any]:
        """Current totals of every site and the roll-up, as JSON-able values."""
        with self.lock:
            sites: dict[str, Any] = {}
            for site, c in self.counters.items():
                zones = {}
                for z in c.zones:
                    t = c.zone_totals[z.id]
                    zones[z.id] = {
                        "occupancy": len(c.occupancy_ids(z.id)),
                        "limit": z.limit,
                        "over_limit": c.over_limit(z.id),
                        "enters": t.enters,
                        "exits": t.exits,
                        "mean_dwell_s": t.dwell_total_s / t.exits if t.exits else None,
                        "max_occupancy": t.max_occupancy,
                    }
                sites[site] = {
                    "period": c.period,
                    "people": c.active_tracks,
                    "last_stamp_ns": c.last_stamp_ns,
                    "lines": {k: {"in": v.n_in, "out": v.n_out} for k, v in c.line_totals.items()},
                    "zones": zones,
                }
            ru = roll_up(self.counters)
        return {
            "sites": sites,
            "rollup": {
                "people": ru.people,
                "occupancy": ru.occupancy,
                "in": ru.n_in,
                "out": ru.n_out,
                "sites": ru.sites,
            },
        }

    def close(self) -> None:
        """Undeclare everything and release the history."""
        for sub in self._subs:
            sub.close()
        for t in self._extra_tokens:
            t.close()
        self.ctx.close()
        if self.history is not None:
            self.history.close()


def load_sites(paths: list[Path]) -> list[SiteConfig]:
    """Load site config files (``ConfigError`` naming the file on a bad one)."""
    return [load_site(p) for p in paths]
