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
  host; noticed after the wait for input and between any two inputs of a turn) everything older than ``max_lag_s``
  is shed rather than replayed.
* **Every drop counted** in ``spb_tracker_dropped_inputs{reason}`` and in health; frames lost before the tracker
  (DetectionFrame ``seq`` gaps) in ``spb_tracker_upstream_lost_frames{sensor}``.
* **Crash consistency.** After an unclean stop, ``seq`` and ids skip past anything that can have been published since
  the checkpoint.
* Live TrackFrames are published with ``drop`` congestion control: a stopped subscriber never stalls the tracker.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any, Literal

from prometheus_client import Counter, Gauge
from pydantic import Field, model_validator

from services.tracker.checkpoint import CheckpointError, TrackerCheckpoints
from services.tracker.core import StaleFrameError, Tracker, TrackerConfig
from services.tracker.fusion import SensorFrame, SlotBuffer
from services.tracker.presets import TRACKER_PRESETS, preset_options
from services.tracker.site import SiteStep, SiteTracker
from services.tracker.telemetry import TrackerTelemetry
from shared import keys
from shared.clock import StampGuard
from shared.codec import CodecError, decode, encode
from shared.config import ClockWindowConfig, LogConfig, MetricsConfig, ServiceSettings, SiteConfig, TransportConfig
from shared.messages import DetectionFrame, TrackFrame
from shared.service import ServiceContext
from shared.transport import ChannelClosed, Closeable, Publisher, Sample, Subscription, Transport

log = logging.getLogger(__name__)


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
    slot_phase: Literal["sensors", "epoch"] = Field(
        "sensors",
        description="Where slots begin: sensors = in the largest gap between the sensors' scan phases, so one slot "
        "holds the scans of one instant (phase-locked sensors near a period multiple are not split, groups at other "
        "phases are not paired with the next scan); epoch = at multiples of the period (services/tracker/fusion.py)",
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
        """The pipeline itself (slots, fusion, tracker, life cycle); this class adds transport and the loop,
        :attr:`checkpoints` and :attr:`telemetry` the rest."""
        self.period_ns = self.core.period_ns
        self.known_sensors = {s.id for s in site.sensors}
        self.guard = StampGuard(cfg.clock.window(), what="DetectionFrame")
        self._last_turn_mono: float | None = None
        self._last_step_wall_ns = time.time_ns()
        self._last_published_ns = 0
        self._first_input_ns: int | None = None
        # After a start, idle steps wait a sensor timeout longer: a restored state must not be aged by empty
        # steps before the subscriptions deliver again.
        self._last_input_wall_ns = time.time_ns() + int(cfg.sensor_timeout_s * 1e9)
        self._input_delay_ns = 0
        self._snapshot: bytes = encode(TrackFrame(site=self.site_id, stamp_ns=time.time_ns(), tracks=[]))
        self._last_checkpoint = time.monotonic()
        self.checkpoints = TrackerCheckpoints(cfg, self.site_id, self.core)
        """Checkpoint restore and writes."""
        self.restored = self.checkpoints.restore()
        self.ctx = ServiceContext(
            transport, self.site_id, "tracker", cfg.instance, cfg.metrics, cfg.health_period_s, self._health
        )
        self.telemetry = TrackerTelemetry(cfg, self.site_id, self.known_sensors, self.ctx.registry, self.guard)
        """Metrics, drop accounting and the health document."""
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

    @property
    def drops(self) -> dict[str, int]:
        """Inputs dropped so far, by reason (the telemetry's figures)."""
        return self.telemetry.drops

    @property
    def upstream_lost(self) -> dict[str, int]:
        """Frames lost before this service, by sensor (gaps in their seq)."""
        return self.telemetry.upstream_lost

    @property
    def last_seen_ns(self) -> dict[str, int]:
        """Receive time of each sensor's latest accepted DetectionFrame."""
        return self.telemetry.last_seen_ns

    @property
    def frames_in(self) -> int:
        """DetectionFrames accepted so far."""
        return self.telemetry.frames_in

    @property
    def frames_out(self) -> int:
        """TrackFrames published so far."""
        return self.telemetry.frames_out

    @property
    def m_merged(self) -> Counter:
        """The merged-detections counter of this site."""
        return self.telemetry.m_merged

    @property
    def m_tracks(self) -> Gauge:
        """The published-tracks gauge."""
        return self.telemetry.m_tracks

    def lag_s(self, now_ns: int | None = None) -> float | None:
        """Real time minus the stamp of the latest TrackFrame, seconds; None before the first."""
        return self.telemetry.lag_s(now_ns)

    def _health(self) -> dict[str, Any]:
        """The health document (runs on the health thread; see :meth:`TrackerTelemetry.health`)."""
        return self.telemetry.health()

    def _drop(self, reason: str, n: int = 1) -> None:
        self.telemetry.drop(reason, n)

    # ---------------------------------------------------------------------------------------- checkpoint
    def checkpoint(self, clean: bool = False) -> None:
        """Write the checkpoint now (atomically); ``clean`` marks the last one of an orderly stop."""
        path = self.cfg.checkpoint_path
        if path is None:
            return
        t0 = time.perf_counter()
        try:
            self.checkpoints.save(clean)
        except (OSError, CheckpointError) as exc:
            log.error("checkpoint %s not written: %s", path, exc)
            self.ctx.errors.labels("checkpoint").inc()
            return
        self.telemetry.stage("checkpoint", time.perf_counter() - t0)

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
            self.telemetry.dropped_here(parts[2])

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
            self.telemetry.dropped_here(msg.sensor)
            return
        self.telemetry.track_seq(msg.sensor, msg.seq)
        self.telemetry.stage("decode", time.perf_counter() - t0)
        self.telemetry.input_accepted(msg.sensor, sample.received_ns)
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
        try:
            step = self.core.step(frames)
        except StaleFrameError:
            self._drop("stale", len(frames))
            return
        except ValueError as exc:
            self._drop("invalid", len(frames))
            log.warning("slot of %d frames dropped: %s", len(frames), exc)
            return
        self.telemetry.slot_stepped(step)
        t2 = time.perf_counter()
        self._publish(step)
        self.telemetry.slot_published(step, frames, time.perf_counter() - t2, self._last_published_ns)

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
        self.telemetry.step_counted(step)
        frame = self.core.frame(step, published_ns=time.time_ns())
        payload = encode(frame)
        if self._pub is None:
            raise RuntimeError("TrackerService.start() was not called")
        self._pub.put(payload)
        self._snapshot = payload
        self._last_published_ns = time.time_ns()  # after the put: latency figures include encoding and sending
        self._last_step_wall_ns = self._last_published_ns
        self.telemetry.frame_published(step, self._last_published_ns)

    # ---------------------------------------------------------------------------------------- loop
    def _count_queue_drops(self) -> None:
        """Carry the subscription's own drop count (a full input queue) into the ``queue`` drop counter."""
        self.telemetry.queue_dropped(self._sub.dropped)

    def _check_suspended(self, waited_s: float) -> None:
        """Shed the backlog (:meth:`_resumed`) when more than ``waited_s`` (the time the loop meant to wait) plus
        ``max_lag_s`` passed since the last check: the process was away (SIGSTOP, a stalled host) at some point of
        the turn, not only while it waited for input."""
        mono = time.monotonic()
        if self._last_turn_mono is not None and mono - self._last_turn_mono > waited_s + self.cfg.max_lag_s:
            self._resumed()
        self._last_turn_mono = mono

    def _resumed(self) -> None:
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
            self._check_suspended(timeout_s)
            handled = 0
            while sample is not None:
                # The loop can be stopped between any two inputs of a turn as well: check before each one.
                self._check_suspended(0.0)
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
        self._check_suspended(0.0)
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
        """Undeclare everything (and log the drops not logged yet)."""
        self.telemetry.drop_log.flush()
        for part in (self._sub_or_none, self._query, self._pub):
            if part is not None:
                part.close()
        self.ctx.close()
