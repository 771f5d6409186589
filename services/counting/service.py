"""The counting consumer: TrackFrames of one or more sites in, Occupancy and Events out, history and metrics.

``spbtrack count --site deploy/config/site-hq.yaml [--site ...] [--config counting.yaml]``. Per site it runs a
:class:`~services.counting.core.SiteCounter`, publishes ``spb/<site>/zones/<zone>/occupancy`` (on every change and
every ``occupancy_period_s``) and ``spb/<site>/events/<kind>``, stores events and aggregates in the history, keeps
Prometheus figures by site, zone and line plus a roll-up over all sites, persists its counters atomically and
serves the history over HTTP (:mod:`services.counting.api`).

Reliability (see ``docs/site.md``):

* Each TrackFrame's stamp is checked against its receive time (:class:`~shared.clock.StampGuard`, window ``clock``);
  outside it the frame is dropped as ``clock`` and never moves counting's clock. Day roll-over follows the host
  clock in the site's time zone. A state saved with a time ahead of the host clock is restored without that time.
* The live state's totals are committed with the events they include in one SQLite transaction (in the history
  file), so a crash at any moment leaves totals equal to the history and no count is reused; the per-track memory
  is saved every ``state_save_s`` and, after a crash, brought up to date with the events stored since, so no
  crossing or zone entry is counted twice.
* Occupancy and events are published with ``drop`` congestion: a stopped subscriber never stalls counting (the
  history and ``/api/v1/counts`` are the durable record; ``Event.count`` makes a missed live event visible).
* Every drop is a Prometheus counter ``spb_counting_drops_total{reason}`` (clock, decode, unknown_site, stale,
  queue, missed) and in health, whose status is ``degraded`` with a reason past the ``degraded`` thresholds, when
  the tracker's clock jumped, when no frame came for ``idle_s`` or when history writes fail.
"""

from __future__ import annotations

import json
import logging
import sqlite3
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

from prometheus_client import Counter, Gauge, Histogram
from pydantic import BaseModel, ConfigDict, Field

from services.counting.core import CountingOptions, ResetSchedule, SiteCounter, roll_up
from services.counting.history import HistoryStore, SqliteHistory
from shared import keys
from shared.atomic import atomic_write_bytes
from shared.clock import StampGuard
from shared.codec import CodecError, decode, encode
from shared.config import (
    ClockWindowConfig,
    LogConfig,
    MetricsConfig,
    ServiceSettings,
    SiteConfig,
    TransportConfig,
    load_site,
)
from shared.degrade import DegradationMonitor, DegradationThresholds
from shared.droplog import DropLog
from shared.messages import Event, EventKind, Occupancy, TrackFrame
from shared.service import ServiceContext
from shared.transport import ChannelClosed, Closeable, Publisher, Transport

log = logging.getLogger(__name__)

STATE_FILE_VERSION = 1

#: Drop reasons of ``spb_counting_drops_total`` and of the health ``drops``.
DROP_REASONS = ("clock", "decode", "unknown_site", "stale", "queue", "missed")


class DegradedConfig(BaseModel):
    """When counting reports itself degraded in health."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    window_s: float = Field(10.0, gt=0.0, le=3600.0, description="Window the drop fraction is taken over, seconds")
    max_drop_fraction: float = Field(
        0.02, ge=0.0, le=1.0, description="Dropped TrackFrames above this fraction of the window's are degraded"
    )
    min_drops: int = Field(3, ge=1, le=1_000_000, description="Fewer drops than this in the window never degrade")
    max_lag_s: float = Field(
        2.0, gt=0.0, le=3600.0, description="TrackFrames arriving later than this after their stamp degrade, seconds"
    )
    idle_s: float = Field(5.0, gt=0.0, le=3600.0, description="No TrackFrame for this long is degraded, seconds")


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
    state_path: Path = Field(
        Path("var/counting-state.json"),
        description="Counter state file (atomic writes) when there is no history; with one, the state lives in the "
        "history file (committed with its events) and this file is only read once, to migrate",
    )
    state_save_s: float = Field(
        1.0,
        gt=0.0,
        le=3600.0,
        description="Save period of the per-track memory, seconds (the totals are committed with every event): a "
        "crash can lose the crossings of tracks first seen within this long before it (docs/site.md)",
    )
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
    clock: ClockWindowConfig = Field(
        default_factory=lambda: ClockWindowConfig(behind_s=300.0),
        description="Accepted TrackFrame stamps (behind_s 300 s: counting is the last stage, so a frame of a slow or "
        "lock-step pipeline still counts, while one far from the host clock, a wrong day, does not)",
    )
    degraded: DegradedConfig = Field(default_factory=DegradedConfig, description="Degraded-health thresholds")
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
        # Everything the health thread reads exists before the context starts that thread.
        self.guard = StampGuard(cfg.clock.window(), what="TrackFrame")
        self.monitor = DegradationMonitor(
            DegradationThresholds(
                window_s=cfg.degraded.window_s,
                max_drop_fraction=cfg.degraded.max_drop_fraction,
                min_drops=cfg.degraded.min_drops,
                max_lag_s=cfg.degraded.max_lag_s,
            )
        )
        self.frames = 0
        self._drops: dict[str, int] = dict.fromkeys(DROP_REASONS, 0)
        self._queue_seen = 0
        self._lag_s: dict[str, float] = {}
        self._frame_times: deque[float] = deque(maxlen=100_000)
        self._history_failing = False
        self.ctx = ServiceContext(
            transport, sites[0].site, "counting", cfg.instance, cfg.metrics, collect_health=self._health
        )
        self._extra_tokens: list[Closeable] = [
            transport.liveliness_token(keys.liveliness_key(s.site, "counting", self.ctx.instance)) for s in sites[1:]
        ]
        self._setup_metrics()
        # Live outputs never block: a stopped subscriber must not stall counting. Events are in the history too.
        self._occ_pubs: dict[tuple[str, str], Publisher] = {}
        self._event_pubs: dict[tuple[str, str], Publisher] = {}
        for s in sites:
            for z in s.zones:
                self._occ_pubs[(s.site, z.id)] = transport.publisher(keys.occupancy_key(s.site, z.id), "drop")
            for kind in EventKind:
                self._event_pubs[(s.site, kind.value)] = transport.publisher(keys.event_key(s.site, kind), "drop")
        self._last_occ: dict[tuple[str, str], tuple[int, ...]] = {}
        self._last_occ_publish = 0.0
        self._last_save = time.monotonic()
        self._last_prune = 0.0
        self._load_state()
        self._seq_seen: dict[str, int] = {
            site: c.last_seq for site, c in self.counters.items() if c.last_seq is not None
        }
        self._subs = [transport.subscribe(keys.tracks_key(s.site), "fifo", cfg.input_capacity) for s in sites]
        self.ctx.start()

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
        self.m_drops = Counter("spb_counting_drops", "TrackFrames dropped or missed, by reason", ["reason"], registry=r)
        for reason in DROP_REASONS:
            self.m_drops.labels(reason)
        self.drop_log = DropLog(log, "TrackFrames")
        self.m_lag = Gauge(
            "spb_counting_lag_seconds",
            "Receive time minus stamp of the last counted TrackFrame (negative: it arrived before its stamp)",
            ["site"],
            registry=r,
        )
        self.m_restarts = Counter(
            "spb_counting_tracker_restarts", "Tracker restarts seen (seq and stamp went back)", ["site"], registry=r
        )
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
        ru = roll_up(self.counters)
        self.m_roll_people.set(ru.people)
        self.m_roll_occ.set(ru.occupancy)
        self.m_roll_line.labels("in").set(ru.n_in)
        self.m_roll_line.labels("out").set(ru.n_out)

    def _drop(self, reason: str, n: int = 1) -> None:
        """Count ``n`` dropped (or missed) TrackFrames; the caller holds ``self.lock``."""
        self._drops[reason] = self._drops.get(reason, 0) + n
        self.m_drops.labels(reason).inc(n)
        self.drop_log.note(reason, n)

    def _sync_queue_drops(self) -> None:
        """Fold the input queues' overflow drops into the drop counters."""
        subs = getattr(self, "_subs", [])
        total = sum(s.dropped for s in subs)
        with self.lock:
            if total > self._queue_seen:
                self._drop("queue", total - self._queue_seen)
                self._queue_seen = total

    @property
    def decode_errors(self) -> int:
        """TrackFrames that could not be decoded."""
        with self.lock:
            return self._drops["decode"]

    @property
    def unknown_site(self) -> int:
        """TrackFrames of a site this instance does not count."""
        with self.lock:
            return self._drops["unknown_site"]

    def drops(self) -> dict[str, int]:
        """Dropped or missed TrackFrames so far, by reason."""
        self._sync_queue_drops()
        with self.lock:
            return dict(self._drops)

    def _health(self) -> dict[str, Any]:
        # Runs on the health thread: every figure is read under the lock.
        self.drop_log.tick()
        now = time.monotonic()
        drops = self.drops()
        idle_s = self.cfg.degraded.idle_s
        with self.lock:
            recent = sum(1 for t in self._frame_times if now - t < 5.0)
            last = self._frame_times[-1] if self._frame_times else None
            handled = self.frames
            lags = dict(self._lag_s)
            history_failing = self._history_failing
        extra = [f"TrackFrames of {src}: {why}" for src, why in sorted(self.guard.degraded(time.time_ns()).items())]
        if last is None or now - last > idle_s:
            extra.append(f"no TrackFrames in the last {idle_s:g} s")
        if history_failing:
            extra.append("history writes failing: counts are not persisted")
        lag = max(lags.values()) if lags else None
        status, detail = self.monitor.evaluate(now, drops, handled, lag_s=lag, extra_reasons=extra)
        latency = {f"lag_{site}": v * 1000.0 for site, v in lags.items()}
        return {
            "status": status,
            "rates": {"frames_in": recent / 5.0},
            "drops": drops,
            "latency_ms": latency,
            "detail": detail,
        }

    # ------------------------------------------------------------------------------------------ state
    def _load_state(self) -> None:
        """Restore the live state: from the history (totals committed with the events, per-track memory saved
        every ``state_save_s`` and brought up to date with the events stored since) or, without one, the state
        file."""
        text: str | None = None
        tracks_text: str | None = None
        mark: int | None = None
        where = ""
        try:
            if self.history is not None:
                text, where = self.history.load_state(), "the history"
                saved = self.history.load_tracks() if text is not None else None
                if saved is not None:
                    tracks_text, mark = saved
            if text is None and self.cfg.state_path.exists():
                # No history, or a history written before the state moved into it.
                text, where = self.cfg.state_path.read_text(encoding="utf-8"), str(self.cfg.state_path)
            if text is None:
                return
            data = _state_doc(text)
            tracks = _state_doc(tracks_text)["sites"] if tracks_text is not None else {}
            replay = self.history.events_after(mark) if self.history is not None and mark is not None else []
            now_ns = time.time_ns()
            for site, state in data.get("sites", {}).items():
                if site in self.counters:
                    counter = self.counters[site]
                    if site in tracks:
                        state = {**state, "tracks": tracks[site].get("tracks", {})}
                    counter.load_state(state, now_ns=now_ns, ahead_s=self.cfg.clock.ahead_s)
                    if state.get("last_stamp_ns") is not None and counter.last_stamp_ns is None:
                        log.warning(
                            "counter state of %s was saved with a time ahead of the host clock: its time "
                            "and per-track memory are dropped, its totals kept",
                            site,
                        )
                    elif replay:
                        n = counter.replay(replay)
                        if n:
                            log.info("%d events of %s stored after its per-track memory replayed into it", n, site)
                    counter.check_reset(now_ns)
            log.info("counter state restored from %s", where)
            if self.history is not None and mark is None:
                # A state file, or a history of a build that kept the memory with the totals: from now on the
                # totals are committed without the memory, so the memory gets its own save at once.
                with self.lock:
                    self._persist([], tracks=True)
        except (OSError, ValueError, AttributeError, TypeError, sqlite3.Error) as exc:
            log.error("counter state %s not restored, starting from zero: %s", where, exc)
            self.ctx.errors.labels("state_restore").inc()

    def _state_text(self, tracks: bool = True) -> str:
        """Every site's counter state as JSON text (``tracks=False``: totals only); the caller holds the lock."""
        data = {
            "version": STATE_FILE_VERSION,
            "saved_ns": time.time_ns(),
            "sites": {site: c.state_dict(tracks=tracks) for site, c in self.counters.items()},
        }
        return json.dumps(data)

    def _tracks_text(self) -> str:
        """Every site's per-track memory as JSON text; the caller holds ``self.lock``."""
        data = {
            "version": STATE_FILE_VERSION,
            "saved_ns": time.time_ns(),
            "sites": {site: {"tracks": c.tracks_dict()} for site, c in self.counters.items()},
        }
        return json.dumps(data, separators=(",", ":"))

    def _persist(self, events: list[Event], tracks: bool = False) -> None:
        """Commit ``events`` and the totals that include them together; the caller holds ``self.lock``.

        With a history both go into one SQLite transaction, and the per-track memory only with ``tracks`` (the
        periodic save) or after a change that the events do not tell (a handover): after a crash the memory saved
        last is brought up to date with the events stored after it (:meth:`SiteCounter.replay`), so no crossing or
        zone entry is counted twice. Without a history the state file (totals and memory) is rewritten atomically
        whenever a frame caused events. Either way a running count never goes back after a crash.
        """
        try:
            if self.history is not None:
                # A change of the memory that replaying the events cannot redo (a handover) is saved with them.
                tracks = tracks or any(c.memory_save_due for c in self.counters.values())
                self.history.record_events(
                    events, state=self._state_text(tracks=False), tracks=self._tracks_text() if tracks else None
                )
                if tracks:
                    for c in self.counters.values():
                        c.memory_save_due = False
                        c.memory_saved()
            else:
                atomic_write_bytes(self.cfg.state_path, self._state_text().encode())
            self._history_failing = False
        except Exception as exc:  # a full disk must not stop the counting
            log.error("counter state and history not written: %s", exc)
            self.ctx.errors.labels("history").inc()
            self._history_failing = True

    def save_state(self) -> None:
        """Save every site's counter state, per-track memory included (into the history, or to ``state_path``)."""
        with self.lock:
            self._persist([], tracks=True)

    # ------------------------------------------------------------------------------------------ loop
    def handle_frame(self, payload: bytes, received_ns: int | None = None) -> list[Event]:
        """Decode, check and count one TrackFrame payload; returns its events (empty on a dropped frame).

        Args:
            payload: the encoded TrackFrame.
            received_ns: host time of receipt, Unix ns; now when None.
        """
        received = time.time_ns() if received_ns is None else received_ns
        try:
            frame = decode(payload, TrackFrame)
        except CodecError as exc:
            with self.lock:
                self._drop("decode")
            log.warning("TrackFrame dropped: %s", exc)
            return []
        counter = self.counters.get(frame.site)
        if counter is None:
            with self.lock:
                self._drop("unknown_site")
            return []
        with self.lock:
            # Frames the tracker published that never arrived: a gap in its seq (any frame received, good or not,
            # closes it; a lower seq is a restarted tracker).
            prev_seen = self._seq_seen.get(frame.site)
            if prev_seen is not None and frame.seq > prev_seen + 1:
                self._drop("missed", frame.seq - prev_seen - 1)
            self._seq_seen[frame.site] = frame.seq
        if not self.guard.check(frame.site, frame.stamp_ns, received):
            with self.lock:
                self._drop("clock")  # the guard logs it, once per site and minute
            return []
        with self.lock:
            counter.check_reset(received)  # the host clock rolls the day over, never a stamp
            prev_seq, stale, restarts = counter.last_seq, counter.stale, counter.tracker_restarts
            events = counter.process(frame)
            if counter.stale != stale:
                self._drop("stale")
                return []
            if counter.tracker_restarts != restarts:
                self.m_restarts.labels(frame.site).inc()
                log.warning(
                    "tracker of %s restarted (seq %s -> %d, stamp back): counting follows its new stamps",
                    frame.site,
                    prev_seq,
                    frame.seq,
                )
            if events:
                self._persist(events)  # totals and history in one transaction, before anyone sees the events
            self.frames += 1
            self._frame_times.append(time.monotonic())
            lag_s = (received - frame.stamp_ns) / 1e9
            self._lag_s[frame.site] = lag_s
        self.m_lag.labels(frame.site).set(lag_s)
        self.m_frames.labels(frame.site).inc()
        for e in events:
            self._publish_event(e)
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
        """Periodic work: day roll-over, occupancy republish, metrics, state save, history pruning."""
        now = time.monotonic()
        now_ns = time.time_ns()
        with self.lock:
            reset = [site for site, c in self.counters.items() if c.check_reset(now_ns)]
        if reset:
            log.info("totals of %s reset for the new period", ", ".join(reset))
            self.save_state()
        self._sync_queue_drops()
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
        """Undeclare everything, release the history and log the drops not logged yet."""
        self.drop_log.flush()
        for sub in self._subs:
            sub.close()
        for t in self._extra_tokens:
            t.close()
        self.ctx.close()
        if self.history is not None:
            self.history.close()


def _state_doc(text: str) -> dict[str, Any]:
    """A saved state document (totals or per-track memory) of this version.

    Raises:
        ValueError: not JSON, not a document, or of another version.
    """
    data = json.loads(text)
    if not isinstance(data, dict) or data.get("version") != STATE_FILE_VERSION:
        raise ValueError(f"state version {data.get('version') if isinstance(data, dict) else data!r}")
    if not isinstance(data.get("sites", {}), dict):
        raise ValueError("state sites are not a mapping")
    return data


def load_sites(paths: list[Path]) -> list[SiteConfig]:
    """Load site config files (``ConfigError`` naming the file on a bad one)."""
    return [load_site(p) for p in paths]
