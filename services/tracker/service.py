"""The per-site tracker service: every sensor's detections in, one identity per person, TrackFrames out.

Pipeline per output slot (see :mod:`services.tracker.fusion`): decode DetectionFrames of ``spb/<site>/*/detections``
-> slot buffer (bounded reorder window; late frames counted, never waited for) -> cross-sensor duplicate merge ->
:meth:`Tracker.step` -> TrackFrame on ``spb/<site>/tracks`` (one per slot, i.e. at the output rate while sensors
deliver; idle steps at the same rate when no input arrives, so tracks age out). The latest frame answers the
``spb/<site>/tracks/snapshot`` queryable. The state (tracker core + output sequence + per-track sensors) is
checkpointed atomically every ``checkpoint_period_s`` and on stop, and restored at start, so IDs survive a restart.

Reliability rules (see docs/site.md, "Tracker service"):

* **Time sanity.** Every DetectionFrame's stamp is checked against its receive time (:class:`shared.clock.StampGuard`,
  window ``clock.ahead_s`` / ``clock.behind_s``) before it can touch the slot buffer or the tracker; outside it the
  frame is dropped with reason ``clock``. A checkpoint whose tracker time is ahead of the host clock is restored
  without that time (tracks and ids kept, the clock starts afresh). A sensor whose clock jumped is degraded.
* **Bounded work per turn.** Each loop turn handles at most ``max_batch`` inputs, then releases the slots that are
  ready, so output keeps its rate under a flood; an input that waited longer than ``max_queue_age_s`` in the queue
  is shed unread (oldest first, reason ``backlog``), and after the loop itself was suspended (SIGSTOP, a stalled
  host) everything older than ``max_lag_s`` is shed rather than replayed.
* **Every drop counted** in ``spb_tracker_dropped_inputs{reason}`` and in health; frames lost before the tracker
  (DetectionFrame ``seq`` gaps) in ``spb_tracker_upstream_lost_frames{sensor}``.
* **Crash consistency.** After an unclean stop, ``seq`` and ids skip past anything that can have been published since
  the checkpoint.
* Live TrackFrames are published with ``drop`` congestion control: a stopped subscriber never stalls the tracker.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any, Literal

import numpy as np
from prometheus_client import Counter, Gauge, Histogram
from pydantic import Field, model_validator

from services.tracker.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from services.tracker.core import StaleFrameError, Tracker, TrackerConfig
from services.tracker.fusion import SensorFrame, SlotBuffer
from services.tracker.presets import TRACKER_PRESETS, preset_options
from services.tracker.site import SiteStep, SiteTracker
from shared import keys
from shared.clock import StampGuard, clamp_to_host
from shared.codec import CodecError, decode, encode
from shared.config import ClockWindowConfig, LogConfig, MetricsConfig, ServiceSettings, SiteConfig, TransportConfig
from shared.degrade import DegradationMonitor, DegradationThresholds
from shared.messages import DetectionFrame, HealthStatus, SensorHealth, TrackFrame
from shared.service import ServiceContext
from shared.transport import ChannelClosed, Closeable, Publisher, Sample, Subscription, Transport

log = logging.getLogger(__name__)

LATENCY_BUCKETS_S = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)


class TrackerServiceConfig(ServiceSettings, env_prefix="SPB_TRACK__"):
    """Config of ``spbtrack track``."""

    site: Path | None = Field(None, description="Site config YAML (sensors, poses); --site overrides it")
    instance: str | None = Field(None, description="Instance id; <hostname>-<pid> when unset")
    transport: TransportConfig = Field(default_factory=TransportConfig, description="Zenoh connection")
    metrics: MetricsConfig = Field(default_factory=MetricsConfig, description="Prometheus endpoint")
    log: LogConfig = Field(default_factory=LogConfig, description="Logging")
    tracker_preset: Literal["indoor", "core"] = Field(
        "indoor",
        description="Tracker core options that 'tracker' is merged onto: 'indoor' (tuned on the QT128 indoor "
        "scenes, see services/tracker/presets.py) or 'core' (the core defaults, tuned on KITTI)",
    )
    tracker: TrackerConfig = Field(
        default_factory=lambda: TrackerConfig.model_validate(TRACKER_PRESETS["indoor"]),
        description="Tracker core options, merged over the tracker_preset's (nested keys merge)",
    )
    rate_hz: float = Field(10.0, gt=0.0, le=100.0, description="Output rate = slot rate, Hz")
    reorder_window_ms: float = Field(
        30.0, ge=0.0, le=1000.0, description="How long stragglers of a slot are waited for, milliseconds"
    )
    merge_distance_m: float = Field(
        0.6, ge=0.0, le=5.0, description="Boxes of two sensors closer than this (BEV centres) are one person, m"
    )
    box_times: bool = Field(
        True,
        description="Use the time each box was seen (DetectionFrame.time_offset_ns, from the points' times): "
        "tracks are compared with a detection at its own time, so two sensors sweeping a walker at different "
        "moments agree; off = every box at its frame's stamp",
    )
    sensor_timeout_s: float = Field(
        2.0, gt=0.0, le=600.0, description="A sensor silent this long is not waited for and reported down, s"
    )
    idle_step_s: float = Field(
        0.5, gt=0.0, le=60.0, description="With no input for this long, empty steps run at the output rate, s"
    )
    accept_unknown_sensors: bool = Field(
        False, description="Track detections of sensors missing from the site config (else dropped, counted)"
    )
    ego_xy_m: tuple[float, float] | None = Field(
        None, description="Reference point of the distance decay, metres; centroid of the sensor poses if unset"
    )
    checkpoint_path: Path | None = Field(
        Path("var/tracker-checkpoint.msgpack"), description="Checkpoint file; unset disables checkpoints"
    )
    checkpoint_period_s: float = Field(2.0, gt=0.0, le=3600.0, description="Checkpoint period, seconds")
    restore_id_gap: int = Field(
        1000,
        ge=0,
        le=10**9,
        description="After an unclean stop, new ids start this far past the checkpoint's (ids are never reused)",
    )
    restore_seq_margin: int = Field(
        100,
        ge=0,
        le=10**9,
        description="After an unclean stop, seq skips twice the output rate times the time since the checkpoint "
        "(plus one checkpoint period) plus this margin, so no seq is ever published twice",
    )
    input_capacity: int = Field(1024, ge=1, le=1_000_000, description="DetectionFrames queued before drops")
    max_batch: int = Field(
        64,
        ge=1,
        le=100_000,
        description="Inputs handled per loop turn before the ready slots are released (bounded work per turn)",
    )
    max_queue_age_s: float = Field(
        0.5,
        gt=0.0,
        le=60.0,
        description="An input that waited longer than this in the queue is shed unread, oldest first "
        "(reason 'backlog'), s",
    )
    max_lag_s: float = Field(
        1.0,
        gt=0.0,
        le=60.0,
        description="Output lag bound, s: lag above it is degraded; after the loop was suspended this long, "
        "older inputs are shed (reason 'backlog') instead of replayed",
    )
    clock: ClockWindowConfig = Field(
        default_factory=ClockWindowConfig,
        description="Accepted DetectionFrame stamps (frames older than the released slot are 'late' anyway; "
        "behind_s bounds what a fresh tracker accepts, and lets a pipeline that fell a few seconds behind on a "
        "loaded host keep its output)",
    )
    degraded_window_s: float = Field(
        10.0, gt=0.0, le=3600.0, description="Window of the drop fraction that makes health degraded, s"
    )
    degraded_drop_fraction: float = Field(
        0.02, ge=0.0, le=1.0, description="Drops above this fraction of the window's inputs are degraded, 0-1"
    )
    degraded_min_drops: int = Field(
        3, ge=1, le=10**9, description="Fewer drops than this in the window never make health degraded"
    )
    max_buffered_slots: int = Field(64, ge=1, le=10_000, description="Cap of slots in the reorder buffer")
    health_period_s: float = Field(1.0, gt=0.0, le=60.0, description="Health publishing period, seconds")

    @model_validator(mode="before")
    @classmethod
    def _apply_preset(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        preset = data.get("tracker_preset", "indoor")
        given = data.get("tracker")
        if isinstance(given, TrackerConfig) or preset not in TRACKER_PRESETS:
            return data  # a built config is taken as is; an unknown preset fails on its own field
        if given is not None and not isinstance(given, dict):
            return data
        return {**data, "tracker": preset_options(preset, given)}


def _percentiles_ms(values: list[float]) -> tuple[float, float]:
    if not values:
        return 0.0, 0.0
    arr = np.fromiter(values, dtype=np.float64)
    return float(np.percentile(arr, 50) * 1e3), float(np.percentile(arr, 99) * 1e3)


class TrackerService:
    """One site's tracker on an open transport; :meth:`run` until ``stop`` is set.

    Args:
        cfg: the service config.
        site: the site config.
        transport: an open transport.
    """

    def __init__(self, cfg: TrackerServiceConfig, site: SiteConfig, transport: Transport) -> None:
        self.cfg = cfg
        self.site = site
        self.site_id = site.site
        self.transport = transport
        self.core = SiteTracker(site, cfg)
        """The pipeline itself (slots, fusion, tracker, life cycle); this class adds transport, checkpoints,
        metrics and health."""
        self.period_ns = self.core.period_ns
        self.known_sensors = {s.id for s in site.sensors}
        self.guard = StampGuard(cfg.clock.window(), what="DetectionFrame")
        self.monitor = DegradationMonitor(
            DegradationThresholds(
                window_s=cfg.degraded_window_s,
                max_drop_fraction=cfg.degraded_drop_fraction,
                min_drops=cfg.degraded_min_drops,
                max_lag_s=cfg.max_lag_s,
            )
        )
        # The loop mutates the figures below, the health thread reads them: both under this lock.
        self._lock = threading.Lock()
        self.last_seen_ns: dict[str, int] = {}
        self.drops: dict[str, int] = {
            "late": 0,
            "decode": 0,
            "unknown_sensor": 0,
            "site": 0,
            "superseded": 0,
            "stale": 0,
            "queue": 0,
            "clock": 0,
            "backlog": 0,
        }
        self.upstream_lost: dict[str, int] = {}
        self._last_seq: dict[str, int] = {}
        self._shed_of: dict[str, int] = {}  # inputs of a sensor dropped here since its last tracked frame
        self._queue_dropped = 0
        self._queue_credit = 0  # queue drops not yet matched to a seq gap
        self._last_turn_mono: float | None = None
        self._last_stamp_ns: int | None = None
        self.frames_in = 0
        self.frames_out = 0
        self._last_step_wall_ns = time.time_ns()
        self._last_published_ns = 0
        self._started_ns = time.time_ns()
        self._first_input_ns: int | None = None
        # After a start, idle steps wait a sensor timeout longer: a restored state must not be aged by empty
        # steps before the subscriptions deliver again.
        self._last_input_wall_ns = time.time_ns() + int(cfg.sensor_timeout_s * 1e9)
        self._input_delay_ns = 0
        self._processing_s: deque[float] = deque(maxlen=1000)
        self._e2e_s: deque[float] = deque(maxlen=1000)
        self._step_s: deque[float] = deque(maxlen=1000)
        self._rate_history: deque[tuple[float, int, int]] = deque()  # health side, under its own lock
        self._rate_lock = threading.Lock()
        self._snapshot: bytes = encode(TrackFrame(site=self.site_id, stamp_ns=time.time_ns(), tracks=[]))
        self._last_checkpoint = time.monotonic()
        self.restored = self._restore()
        self.ctx = ServiceContext(
            transport, self.site_id, "tracker", cfg.instance, cfg.metrics, cfg.health_period_s, self._health
        )
        self._setup_metrics()
        self._pub: Publisher | None = None
        self._query: Closeable | None = None
        self._sub_or_none: Subscription | None = None

    def start(self) -> TrackerService:
        """Declare the output, the snapshot queryable and the input subscription, then the liveliness token and
        health (:meth:`ServiceContext.start`); idempotent. :meth:`run` calls it."""
        if self._sub_or_none is not None:
            return self
        # Live output never blocks: a stopped subscriber must not stall the tracker (and everyone else) via the router.
        self._pub = self.transport.publisher(keys.tracks_key(self.site_id), congestion="drop")
        self._query = self.transport.queryable(keys.snapshot_key(self.site_id), self._on_snapshot_query)
        self._sub_or_none = self.transport.subscribe(
            keys.all_sensors_key(self.site_id, "detections"), "fifo", self.cfg.input_capacity
        )
        self.ctx.start()
        return self

    @property
    def _sub(self) -> Subscription:
        if self._sub_or_none is None:
            raise RuntimeError("TrackerService.start() was not called")
        return self._sub_or_none

    @property
    def tracker(self) -> Tracker:
        """The site's tracker core."""
        return self.core.tracker

    @property
    def buffer(self) -> SlotBuffer:
        """The site's slot buffer."""
        return self.core.buffer

    @property
    def seq(self) -> int:
        """Sequence number of the last TrackFrame published."""
        return self.core.seq

    # ---------------------------------------------------------------------------------------- metrics/health
    def _setup_metrics(self) -> None:
        r = self.ctx.registry
        s = self.site_id
        self.m_tracks = Gauge("spb_tracker_tracks", "Published tracks by state", ["site", "state"], registry=r)
        self.m_births = Counter("spb_tracker_births", "New track ids", ["site"], registry=r).labels(s)
        self.m_deaths = Counter("spb_tracker_deaths", "Tracks that left the output", ["site"], registry=r).labels(s)
        self.m_reids = Counter(
            "spb_tracker_reidentifications", "Tracks back in the output after leaving it", ["site"], registry=r
        ).labels(s)
        self.m_stage = Histogram(
            "spb_tracker_stage_seconds",
            "Time per pipeline stage",
            ["site", "stage"],
            registry=r,
            buckets=LATENCY_BUCKETS_S,
        )
        self.m_processing = Histogram(
            "spb_tracker_processing_latency_seconds",
            "Newest input of a slot received -> its tracks published",
            ["site"],
            registry=r,
            buckets=LATENCY_BUCKETS_S,
        ).labels(s)
        self.m_wait = Histogram(
            "spb_tracker_input_wait_seconds",
            "Oldest to newest input of a slot received (waiting for sensors)",
            ["site"],
            registry=r,
            buckets=LATENCY_BUCKETS_S,
        ).labels(s)
        self.m_e2e = Histogram(
            "spb_tracker_end_to_end_latency_seconds",
            "Frame stamp -> tracks published, per input frame",
            ["site"],
            registry=r,
            buckets=LATENCY_BUCKETS_S,
        ).labels(s)
        self.m_inputs = Counter("spb_tracker_inputs", "DetectionFrames received", ["site", "sensor"], registry=r)
        self.m_dropped = Counter(
            "spb_tracker_dropped_inputs", "DetectionFrames dropped, by reason", ["site", "reason"], registry=r
        )
        for reason in self.drops:
            self.m_dropped.labels(s, reason)
        self.m_upstream_lost = Counter(
            "spb_tracker_upstream_lost_frames",
            "DetectionFrames that never reached the tracker (gaps in a sensor's frame seq)",
            ["site", "sensor"],
            registry=r,
        )
        self.m_lag = Gauge(
            "spb_tracker_lag_seconds", "Real time minus the stamp of the latest TrackFrame", ["site"], registry=r
        ).labels(s)
        self.m_published = Counter(
            "spb_tracker_frames_published", "TrackFrames published", ["site"], registry=r
        ).labels(s)
        self.m_merged = Counter(
            "spb_tracker_merged_detections", "Boxes merged into another sensor's box", ["site"], registry=r
        ).labels(s)
        self.m_sensor_up = Gauge(
            "spb_tracker_sensor_up", "1 while a sensor's detections arrive", ["site", "sensor"], registry=r
        )
        self.m_sensor_age = Gauge(
            "spb_tracker_sensor_last_frame_age_seconds",
            "Time since a sensor's last DetectionFrame",
            ["site", "sensor"],
            registry=r,
        )
        for sensor in sorted(self.known_sensors):
            self.m_sensor_up.labels(s, sensor).set(0)

    def _drop(self, reason: str, n: int = 1) -> None:
        with self._lock:
            self.drops[reason] = self.drops.get(reason, 0) + n
        self.m_dropped.labels(self.site_id, reason).inc(n)

    def _sensor_states(
        self, now_ns: int, last_seen: dict[str, int], lost: dict[str, int], clock: dict[str, str]
    ) -> dict[str, SensorHealth]:
        out = {}
        timeout_ns = int(self.cfg.sensor_timeout_s * 1e9)
        for sensor in sorted(self.known_sensors | set(last_seen) | set(clock)):
            seen = last_seen.get(sensor)
            notes = []
            if sensor in clock:
                notes.append(f"clock: {clock[sensor]}")
            if lost.get(sensor):
                notes.append(f"{lost[sensor]} frames lost upstream")
            if seen is None:
                status, detail = HealthStatus.DOWN, "no usable detections yet"
            elif now_ns - seen > timeout_ns:
                status, detail = HealthStatus.DOWN, f"no usable detections for {(now_ns - seen) / 1e9:.1f} s"
            else:
                status = HealthStatus.DEGRADED if sensor in clock else HealthStatus.OK
                detail = ""
            text = "; ".join([d for d in (detail, *notes) if d])[:512]
            out[sensor] = SensorHealth(status=status, no_packets=status == HealthStatus.DOWN, detail=text)
        return out

    def lag_s(self, now_ns: int | None = None) -> float | None:
        """Real time minus the stamp of the latest TrackFrame, seconds; None before the first."""
        stamp = self._last_stamp_ns
        if stamp is None:
            return None
        return ((time.time_ns() if now_ns is None else now_ns) - stamp) / 1e9

    def _health(self) -> dict[str, Any]:
        """The health figures, from a snapshot taken under the loop's lock (runs on the health thread)."""
        now_ns = time.time_ns()
        now = time.monotonic()
        with self._lock:
            last_seen = dict(self.last_seen_ns)
            drops = dict(self.drops)
            lost = dict(self.upstream_lost)
            processing = list(self._processing_s)
            e2e = list(self._e2e_s)
            step = list(self._step_s)
            frames_in, frames_out = self.frames_in, self.frames_out
        clock = self.guard.degraded(now_ns)
        sensors = self._sensor_states(now_ns, last_seen, lost, clock)
        for sensor, st in sensors.items():
            self.m_sensor_up.labels(self.site_id, sensor).set(1 if st.status != HealthStatus.DOWN else 0)
            seen = last_seen.get(sensor)
            if seen is not None:
                self.m_sensor_age.labels(self.site_id, sensor).set((now_ns - seen) / 1e9)
        proc50, proc99 = _percentiles_ms(processing)
        e2e50, e2e99 = _percentiles_ms(e2e)
        step50, step99 = _percentiles_ms(step)
        with self._rate_lock:
            hist = self._rate_history
            hist.append((now, frames_in, frames_out))
            while len(hist) > 1 and hist[1][0] <= now - 5.0:
                hist.popleft()
            t0, in0, out0 = hist[0]
            n_hist = len(hist)
        if n_hist > 1:
            span_s = max(1e-3, now - t0)
            rate_in, rate_out = (frames_in - in0) / span_s, (frames_out - out0) / span_s
        else:
            span_s = max(1e-3, min(5.0, (now_ns - self._started_ns) / 1e9))
            rate_in, rate_out = frames_in / span_s, frames_out / span_s
        lag = self.lag_s(now_ns)
        if lag is not None:
            self.m_lag.set(lag)
        down = [k for k, v in sensors.items() if v.status == HealthStatus.DOWN]
        extra = [f"sensors down: {', '.join(down)}"] if down else []
        extra += [f"sensor {k} clock: {v}" for k, v in sorted(clock.items())]
        own = {k: v for k, v in drops.items() if k != "upstream_lost"}
        status, detail = self.monitor.evaluate(now, own, frames_in, lag_s=lag, extra_reasons=extra)
        if lost:
            drops["upstream_lost"] = sum(lost.values())
        return {
            "status": status,
            "rates": {"frames_in": rate_in, "frames_out": rate_out},
            "drops": drops,
            "latency_ms": {
                "processing_p50": proc50,
                "processing_p99": proc99,
                "end_to_end_p50": e2e50,
                "end_to_end_p99": e2e99,
                "step_p50": step50,
                "step_p99": step99,
            },
            "sensors": sensors,
            "detail": detail,
        }

    # ---------------------------------------------------------------------------------------- checkpoint
    def _restore(self) -> bool:
        path = self.cfg.checkpoint_path
        if path is None:
            return False
        try:
            body = load_checkpoint(path, self.site_id)
        except CheckpointError as exc:
            log.error("checkpoint %s not restored, starting fresh: %s", path, exc)
            self._skip_unknown_ids()
            return False
        if body is None:
            return False
        now_ns = time.time_ns()
        try:
            # The running config wins over the one stored with the state.
            state = {**body["tracker"], "config": self.cfg.tracker.model_dump(mode="json")}
            svc = body["service"]
            saved_ns = int(body.get("saved_ns", now_ns))
            self._clamp_restored_time(state, min(saved_ns, now_ns), now_ns)
            seq = int(svc.get("seq", 0))
            if not svc.get("clean", False):
                # The process died after this checkpoint: ids born since then are unknown, so skip past them
                # (ids are never reused), and so are the seqs published since (never republished).
                state["next_id"] = int(state["next_id"]) + self.cfg.restore_id_gap
                seq += self._seq_skip(saved_ns, now_ns)
            tracker = Tracker.from_state_dict(state)
            sensors = {int(k): [str(x) for x in v] for k, v in svc.get("track_sensors", {}).items()}
            max_id = int(svc.get("max_id_seen", 0))
        except (ValueError, TypeError, KeyError) as exc:
            log.error("checkpoint %s not usable, starting fresh: %s", path, exc)
            self._skip_unknown_ids()
            return False
        if not svc.get("clean", False):
            log.warning("unclean stop before this start: track ids and TrackFrame seq skip ahead (seq %d)", seq)
        self.core.restore(tracker, seq, sensors, max_id)
        log.info(
            "checkpoint restored from %s: %d live tracks, stamp %s, seq %d",
            path,
            tracker.num_live,
            tracker.stamp_ns,
            seq,
        )
        return True

    def _seq_skip(self, saved_ns: int, now_ns: int) -> int:
        """How far ``seq`` skips after an unclean stop: more than can have been published since the checkpoint.

        At most one TrackFrame per slot goes out, at the output rate (bursts of released slots included, twice
        the rate is a safe bound), during at most the time since the checkpoint was written; one checkpoint period
        and ``restore_seq_margin`` cover a host clock that moved in between.
        """
        elapsed_s = max(0.0, (now_ns - saved_ns) / 1e9) + self.cfg.checkpoint_period_s
        return math.ceil(2.0 * elapsed_s * self.cfg.rate_hz) + self.cfg.restore_seq_margin

    def _clamp_restored_time(self, state: dict[str, Any], ref_ns: int, now_ns: int) -> None:
        """Restore a checkpoint without a tracker time from the future (the tracks and ids are kept).

        A checkpoint saved after a frame stamped ahead of the host clock would hold the site's clock there: every
        real input after the restart would be late. The stored time is dropped (the clock starts afresh from the
        next input) and the tracks' times are brought back to the checkpoint's wall time at the latest.
        """
        stamp = state.get("stamp_ns")
        if stamp is None or clamp_to_host(int(stamp), now_ns, self.cfg.clock.ahead_s) is not None:
            return
        log.warning(
            "checkpoint tracker time %.3f s ahead of the host clock: restored without it (tracks and ids kept)",
            (int(stamp) - now_ns) / 1e9,
            extra={"reason": "clock"},
        )
        state["stamp_ns"] = None
        for name in ("born_ns", "updated_ns"):
            if name in state:
                state[name] = np.minimum(np.asarray(state[name], dtype=np.int64), np.int64(ref_ns))

    def _skip_unknown_ids(self) -> None:
        """Start a fresh tracker's ids past any id an earlier instance can have given out.

        A checkpoint file exists but cannot be used, so the ids already published are unknown; ids are never
        reused, so new ones start at the current Unix time in milliseconds (an earlier instance would have had to
        give out more than one id per millisecond of its life to reach it).
        """
        state = self.tracker.state_dict()
        state["next_id"] = max(int(state["next_id"]), time.time_ns() // 1_000_000)
        self.core.tracker = Tracker.from_state_dict(state)
        # The same for the output seq: fewer than one TrackFrame per millisecond was ever published.
        self.core.seq = max(self.core.seq, time.time_ns() // 1_000_000)
        log.warning("track ids and seq start at %d (the checkpoint's are unknown)", state["next_id"])

    def checkpoint(self, clean: bool = False) -> None:
        """Write the checkpoint now (atomically); ``clean`` marks the last one of an orderly stop."""
        path = self.cfg.checkpoint_path
        if path is None:
            return
        t0 = time.perf_counter()
        tracker_state, site_state = self.core.state()
        service = {**site_state, "clean": clean}
        try:
            save_checkpoint(path, self.site_id, time.time_ns(), tracker_state, service)
        except (OSError, CheckpointError) as exc:
            log.error("checkpoint %s not written: %s", path, exc)
            self.ctx.errors.labels("checkpoint").inc()
            return
        self.m_stage.labels(self.site_id, "checkpoint").observe(time.perf_counter() - t0)

    # ---------------------------------------------------------------------------------------- input
    def _on_snapshot_query(self, key: str, parameters: str) -> bytes:
        return self._snapshot

    def _release_through(self, slot: int, reason: str) -> None:
        """Declare every slot up to ``slot`` done; the frames still buffered there are dropped as ``reason``."""
        dropped = self.core.release_through(slot)
        if dropped:
            self._drop(reason, dropped)

    def _shed(self, sample: Sample) -> None:
        """Drop an input unread because it waited too long (reason ``backlog``)."""
        self._drop("backlog")
        parts = sample.key.split("/")
        if len(parts) >= 3:
            with self._lock:
                self._shed_of[parts[2]] = self._shed_of.get(parts[2], 0) + 1

    def _track_seq(self, sensor: str, seq: int) -> None:
        """Count the frames of ``sensor`` that never arrived (gaps in its frame seq), not those lost here.

        A DetectionFrame carries the seq of the PointFrame it was detected in (the ingestor's per-sensor frame
        counter), so a frame the detector skipped or lost in a failover is a gap. Frames this service shed unread
        or refused for their stamp are subtracted from their sensor's next gap; the input queue's own drops
        (which do not say whose frame they were) are a credit that later gaps of any sensor use up, so the total
        is never inflated by drops already counted as ``queue``. A seq far below the last one is a restarted
        source (counting starts again); a repeated or slightly older one is ignored.
        """
        with self._lock:
            last = self._last_seq.get(sensor)
            own = self._shed_of.pop(sensor, 0)
            if last is None or seq > last or seq < last - 100:
                self._last_seq[sensor] = seq
            gap = seq - last - 1 - own if last is not None and seq > last + 1 else 0
            used = min(max(gap, 0), self._queue_credit)
            self._queue_credit -= used
            lost = gap - used
            if lost > 0:
                self.upstream_lost[sensor] = self.upstream_lost.get(sensor, 0) + lost
        if lost > 0:
            self.m_upstream_lost.labels(self.site_id, sensor).inc(lost)

    def handle_sample(self, sample: Sample) -> None:
        """Decode one DetectionFrame, check its stamp and put it in the slot buffer (or count why not)."""
        t0 = time.perf_counter()
        try:
            msg = decode(sample.payload, DetectionFrame)
        except CodecError as exc:
            self._drop("decode")
            log.warning("DetectionFrame on %s dropped: %s", sample.key, exc)
            return
        if msg.site != self.site_id:
            self._drop("site")
            return
        if self.known_sensors and msg.sensor not in self.known_sensors and not self.cfg.accept_unknown_sensors:
            self._drop("unknown_sensor")
            log.warning("detections of sensor %r not in site %r dropped", msg.sensor, self.site_id)
            return
        # Before the stamp can touch the buffer or the tracker (the guard logs, once per sensor per period). A
        # refused frame moves nothing, not even the sensor's seq: it is counted as 'clock', not as lost upstream.
        if not self.guard.check(msg.sensor, msg.stamp_ns, sample.received_ns):
            self._drop("clock")
            with self._lock:
                self._shed_of[msg.sensor] = self._shed_of.get(msg.sensor, 0) + 1
            return
        self._track_seq(msg.sensor, msg.seq)
        self.m_stage.labels(self.site_id, "decode").observe(time.perf_counter() - t0)
        with self._lock:
            self.frames_in += 1
            self.last_seen_ns[msg.sensor] = sample.received_ns
        self.m_inputs.labels(self.site_id, msg.sensor).inc()
        if self._first_input_ns is None:
            self._first_input_ns = sample.received_ns
        self._last_input_wall_ns = sample.received_ns
        # How far the inputs' timeline is behind the host clock: idle steps follow it (see idle_step).
        self._input_delay_ns = sample.received_ns - msg.stamp_ns
        frame = SensorFrame(msg.sensor, msg.seq, msg.stamp_ns, sample.received_ns, msg.detections(self.cfg.box_times))
        refused = self.core.push(frame)
        if refused is not None:
            self._drop(refused)

    def expected_sensors(self, now_ns: int) -> set[str]:
        """Sensors whose frames a slot waits for: those heard from within ``sensor_timeout_s``.

        For the first ``sensor_timeout_s`` after the first input of this process, every sensor of the site config
        as well.
        """
        timeout_ns = int(self.cfg.sensor_timeout_s * 1e9)
        seen = {s for s, t in self.last_seen_ns.items() if now_ns - t <= timeout_ns}
        if self._first_input_ns is None or now_ns < self._first_input_ns + timeout_ns:
            # Until the inputs have flowed for a sensor timeout every configured sensor is presumed alive: a slot
            # holding only the first sensor heard from would make the people seen by the others look gone.
            seen |= self.known_sensors
        return seen

    # ---------------------------------------------------------------------------------------- processing
    def process_slot(self, frames: list[SensorFrame]) -> None:
        """Fuse, track and publish one slot."""
        site = self.site_id
        try:
            step = self.core.step(frames)
        except StaleFrameError:
            self._drop("stale", len(frames))
            return
        except ValueError as exc:
            self._drop("invalid", len(frames))
            log.warning("slot of %d frames dropped: %s", len(frames), exc)
            return
        assert step.fused is not None
        self.m_stage.labels(site, "fuse").observe(step.fuse_s)
        self.m_merged.inc(step.fused.merged)
        self.m_stage.labels(site, "step").observe(step.step_s)
        t2 = time.perf_counter()
        self._publish(step)
        t3 = time.perf_counter()
        self.m_stage.labels(site, "publish").observe(t3 - t2)
        published_ns = self._last_published_ns
        newest = max(f.received_ns for f in frames)
        oldest = min(f.received_ns for f in frames)
        proc_s = max(0.0, (published_ns - newest) / 1e9)
        self.m_processing.observe(proc_s)
        self.m_wait.observe(max(0.0, (newest - oldest) / 1e9))
        e2es = [max(0.0, (published_ns - f.stamp_ns) / 1e9) for f in frames]
        for e2e in e2es:
            self.m_e2e.observe(e2e)
        with self._lock:
            self._step_s.append(step.step_s)
            self._processing_s.append(proc_s)
            self._e2e_s.extend(e2es)

    def idle_step(self, now_ns: int) -> None:
        """An empty step at ``now - idle_step_s`` on the inputs' timeline (no input arrived): tracks coast and age out.

        The inputs' timeline is the host clock less the delay of the latest accepted input (receive time minus
        stamp, at least 0): when the stamps lag the host clock (a replay fallen behind real time, a sensor clock a
        few seconds slow, within the clock window), an empty step at host time would release slots ahead of the
        next inputs' stamps and every later input would be late.
        """
        stamp = now_ns - int(self.cfg.idle_step_s * 1e9) - max(0, self._input_delay_ns)
        if self.tracker.stamp_ns is not None and stamp <= self.tracker.stamp_ns:
            return
        self._release_through(self.buffer.slot_of(stamp), "late")
        self._publish(self.core.idle(stamp))

    def _publish(self, step: SiteStep) -> None:
        for track_id, reason in step.invalid:
            self.ctx.errors.labels("invalid_track").inc()
            log.warning("track %d left out of the frame: %s", track_id, reason)
        if step.births:
            self.m_births.inc(step.births)
        if step.reids:
            self.m_reids.inc(step.reids)
        if step.deaths:
            self.m_deaths.inc(step.deaths)
        frame = self.core.frame(step, published_ns=time.time_ns())
        payload = encode(frame)
        if self._pub is None:
            raise RuntimeError("TrackerService.start() was not called")
        self._pub.put(payload)
        self._snapshot = payload
        self._last_published_ns = time.time_ns()  # after the put: latency figures include encoding and sending
        self._last_step_wall_ns = self._last_published_ns
        self._last_stamp_ns = step.stamp_ns
        with self._lock:
            self.frames_out += 1
        self.m_published.inc()
        self.m_lag.set((self._last_published_ns - step.stamp_ns) / 1e9)
        for state, n in step.counts.items():
            self.m_tracks.labels(self.site_id, state).set(n)

    # ---------------------------------------------------------------------------------------- loop
    def _count_queue_drops(self) -> None:
        """Carry the subscription's own drop count (a full input queue) into the ``queue`` drop counter."""
        dropped = self._sub.dropped
        if dropped > self._queue_dropped:
            self._drop("queue", dropped - self._queue_dropped)
            with self._lock:
                self._queue_credit += dropped - self._queue_dropped
                self._queue_dropped = dropped

    def _resumed(self, timeout_s: float) -> None:
        """Called after the loop was away far longer than it waits: shed what is older than ``max_lag_s``.

        The process was suspended (SIGSTOP, a stalled VM) or starved: the inputs that piled up meanwhile are
        history, and replaying them slot by slot would hold the output behind real time. Every buffered slot
        older than ``max_lag_s`` is dropped (``backlog``), and later frames of those slots count as ``late``.
        """
        now = time.time_ns()
        slot = self.buffer.slot_of(now - int(self.cfg.max_lag_s * 1e9))
        log.warning("loop resumed after a stall: inputs older than %.1f s are shed", self.cfg.max_lag_s)
        self._release_through(slot, "backlog")

    def poll(self, timeout_s: float) -> None:
        """One loop turn: receive a bounded batch (waiting at most ``timeout_s`` for the first), release the
        slots that are ready, idle steps, checkpoints.

        At most ``max_batch`` inputs are handled per turn, so slots are released as they complete even while a
        flood keeps the queue full; inputs that already waited ``max_queue_age_s`` are shed unread.
        """
        max_age_ns = int(self.cfg.max_queue_age_s * 1e9)
        try:
            sample = self._sub.recv(timeout_s)
            mono = time.monotonic()
            if self._last_turn_mono is not None and mono - self._last_turn_mono > timeout_s + self.cfg.max_lag_s:
                self._resumed(timeout_s)
            handled = 0
            while sample is not None:
                self._count_queue_drops()
                if time.time_ns() - sample.received_ns > max_age_ns:
                    self._shed(sample)
                else:
                    self.handle_sample(sample)
                    handled += 1
                if handled >= self.cfg.max_batch:
                    break
                sample = self._sub.try_recv()
            self._count_queue_drops()
        except ChannelClosed:
            self.ctx.stop.set()
            return
        now = time.time_ns()
        for frames in self.buffer.pop_ready(now, self.expected_sensors(now)):
            try:
                self.process_slot(frames)
            except Exception:  # a bug or a numerical failure must cost one slot, not the service
                log.exception("slot of %d frames failed", len(frames))
                self._drop("error", len(frames))
                self.ctx.errors.labels("slot").inc()
        quiet_ns = now - self._last_input_wall_ns
        if (
            len(self.buffer) == 0
            and quiet_ns >= self.cfg.idle_step_s * 1e9
            and now - self._last_step_wall_ns >= self.period_ns
        ):
            try:
                self.idle_step(now)
            except Exception:
                log.exception("idle step failed")
                self.ctx.errors.labels("idle_step").inc()
                self._last_step_wall_ns = now
        if time.monotonic() - self._last_checkpoint >= self.cfg.checkpoint_period_s:
            self._last_checkpoint = time.monotonic()
            self.checkpoint()
        self._last_turn_mono = time.monotonic()

    def _next_timeout_s(self) -> float:
        if len(self._sub.channel):
            return 0.0  # a backlog: no waiting
        now = time.time_ns()
        deadline = self.buffer.next_deadline_ns()
        wait_ns = self.period_ns if deadline is None else max(0, deadline - now)
        return min(wait_ns / 1e9, self.period_ns / 1e9)

    def run(self, stop: threading.Event | None = None) -> None:
        """Track until ``stop`` (default: the context's stop event) is set; checkpoint on the way out."""
        stop = stop or self.ctx.stop
        self.start()
        try:
            while not stop.is_set() and not self.ctx.stop.is_set():
                self.poll(self._next_timeout_s())
        finally:
            self.checkpoint(clean=True)

    def close(self) -> None:
        """Undeclare everything."""
        for part in (self._sub_or_none, self._query, self._pub):
            if part is not None:
                part.close()
        self.ctx.close()
