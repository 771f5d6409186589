"""The per-site tracker service: every sensor's detections in, one identity per person, TrackFrames out.

Pipeline per output slot (see :mod:`services.tracker.fusion`): decode DetectionFrames of ``spb/<site>/*/detections``
-> slot buffer (bounded reorder window; late frames counted, never waited for) -> cross-sensor duplicate merge ->
:meth:`Tracker.step` -> TrackFrame on ``spb/<site>/tracks`` (one per slot, i.e. at the output rate while sensors
deliver; idle steps at the same rate when no input arrives, so tracks age out). The latest frame answers the
``spb/<site>/tracks/snapshot`` queryable. The state (tracker core + output sequence + per-track sensors) is
checkpointed atomically every ``checkpoint_period_s`` and on stop, and restored at start, so IDs survive a restart.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any, Literal

import numpy as np
from prometheus_client import Counter, Gauge, Histogram
from pydantic import Field, ValidationError, model_validator

from services.tracker.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from services.tracker.core import StaleFrameError, Tracker, TrackerConfig, TrackOutput
from services.tracker.fusion import SensorFrame, SlotBuffer, fuse
from services.tracker.output import track_message
from services.tracker.presets import TRACKER_PRESETS, preset_options
from shared import keys
from shared.codec import CodecError, decode, encode
from shared.config import LogConfig, MetricsConfig, ServiceSettings, SiteConfig, TransportConfig
from shared.messages import DetectionFrame, HealthStatus, SensorHealth, TrackFrame
from shared.service import ServiceContext
from shared.transport import ChannelClosed, Sample, Transport

log = logging.getLogger(__name__)

LATENCY_BUCKETS_S = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)
_GONE_CAP = 4096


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
    input_capacity: int = Field(1024, ge=1, le=1_000_000, description="DetectionFrames queued before drops")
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


def _percentiles_ms(values: deque[float]) -> tuple[float, float]:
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
        self.period_ns = round(1e9 / cfg.rate_hz)
        self.buffer = SlotBuffer(self.period_ns, int(cfg.reorder_window_ms * 1e6), cfg.max_buffered_slots)
        self.known_sensors = {s.id for s in site.sensors}
        if cfg.ego_xy_m is not None:
            self.ego_xy_m = np.asarray(cfg.ego_xy_m, dtype=np.float64)
        elif site.sensors:
            self.ego_xy_m = np.mean([s.pose.position_m[:2] for s in site.sensors], axis=0)
        else:
            self.ego_xy_m = np.zeros(2)
        self.tracker = Tracker(cfg.tracker)
        self.seq = 0
        self.track_sensors: dict[int, list[str]] = {}
        self.last_seen_ns: dict[str, int] = {}
        self.drops: dict[str, int] = {
            "late": 0,
            "decode": 0,
            "unknown_sensor": 0,
            "site": 0,
            "superseded": 0,
            "stale": 0,
            "queue": 0,
        }
        self.frames_in = 0
        self.frames_out = 0
        self.births = 0
        self.deaths = 0
        self.reids = 0
        self._prev_ids: set[int] = set()
        self._max_id_seen = 0
        self._gone: dict[int, int] = {}
        self._last_step_wall_ns = time.time_ns()
        self._last_published_ns = 0
        self._started_ns = time.time_ns()
        self._first_input_ns: int | None = None
        # After a start, idle steps wait a sensor timeout longer: a restored state must not be aged by empty
        # steps before the subscriptions deliver again.
        self._last_input_wall_ns = time.time_ns() + int(cfg.sensor_timeout_s * 1e9)
        self._processing_s: deque[float] = deque(maxlen=1000)
        self._e2e_s: deque[float] = deque(maxlen=1000)
        self._step_s: deque[float] = deque(maxlen=1000)
        self._in_times: deque[float] = deque(maxlen=10_000)
        self._out_times: deque[float] = deque(maxlen=10_000)
        self._snapshot: bytes = encode(TrackFrame(site=self.site_id, stamp_ns=time.time_ns(), tracks=[]))
        self._last_checkpoint = time.monotonic()
        self.restored = self._restore()
        self.ctx = ServiceContext(
            transport, self.site_id, "tracker", cfg.instance, cfg.metrics, cfg.health_period_s, self._health
        )
        self._setup_metrics()
        self._pub = transport.publisher(keys.tracks_key(self.site_id), congestion="block")
        self._query = transport.queryable(keys.snapshot_key(self.site_id), self._on_snapshot_query)
        self._sub = transport.subscribe(keys.all_sensors_key(self.site_id, "detections"), "fifo", cfg.input_capacity)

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
        self.drops[reason] = self.drops.get(reason, 0) + n
        self.m_dropped.labels(self.site_id, reason).inc(n)

    def _sensor_states(self, now_ns: int) -> dict[str, SensorHealth]:
        out = {}
        timeout_ns = int(self.cfg.sensor_timeout_s * 1e9)
        for sensor in sorted(self.known_sensors | set(self.last_seen_ns)):
            seen = self.last_seen_ns.get(sensor)
            if seen is None:
                out[sensor] = SensorHealth(status=HealthStatus.DOWN, no_packets=True, detail="no detections yet")
            elif now_ns - seen > timeout_ns:
                age = (now_ns - seen) / 1e9
                out[sensor] = SensorHealth(
                    status=HealthStatus.DOWN, no_packets=True, detail=f"no detections for {age:.1f} s"
                )
            else:
                out[sensor] = SensorHealth(status=HealthStatus.OK)
        return out

    def _health(self) -> dict[str, Any]:
        now_ns = time.time_ns()
        now = time.monotonic()
        sensors = self._sensor_states(now_ns)
        for sensor, st in sensors.items():
            self.m_sensor_up.labels(self.site_id, sensor).set(1 if st.status == HealthStatus.OK else 0)
            seen = self.last_seen_ns.get(sensor)
            if seen is not None:
                self.m_sensor_age.labels(self.site_id, sensor).set((now_ns - seen) / 1e9)
        proc50, proc99 = _percentiles_ms(self._processing_s)
        e2e50, e2e99 = _percentiles_ms(self._e2e_s)
        step50, step99 = _percentiles_ms(self._step_s)
        span_s = max(1e-3, min(5.0, (now_ns - self._started_ns) / 1e9))
        rate_in = sum(1 for t in self._in_times if now - t < span_s) / span_s
        rate_out = sum(1 for t in self._out_times if now - t < span_s) / span_s
        down = [k for k, v in sensors.items() if v.status != HealthStatus.OK]
        status = HealthStatus.OK if not down else HealthStatus.DEGRADED
        self.drops["queue"] = self._sub.dropped if hasattr(self, "_sub") else 0
        return {
            "status": status,
            "rates": {"frames_in": rate_in, "frames_out": rate_out},
            "drops": dict(self.drops),
            "latency_ms": {
                "processing_p50": proc50,
                "processing_p99": proc99,
                "end_to_end_p50": e2e50,
                "end_to_end_p99": e2e99,
                "step_p50": step50,
                "step_p99": step99,
            },
            "sensors": sensors,
            "detail": f"sensors down: {', '.join(down)}" if down else "",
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
        try:
            # The running config wins over the one stored with the state.
            state = {**body["tracker"], "config": self.cfg.tracker.model_dump(mode="json")}
            svc = body["service"]
            if not svc.get("clean", False):
                # The process died after this checkpoint: ids born since then are unknown, so skip past them
                # (ids are never reused).
                state["next_id"] = int(state["next_id"]) + self.cfg.restore_id_gap
            tracker = Tracker.from_state_dict(state)
            seq = int(svc.get("seq", 0))
            sensors = {int(k): [str(x) for x in v] for k, v in svc.get("track_sensors", {}).items()}
            max_id = int(svc.get("max_id_seen", 0))
        except (ValueError, TypeError, KeyError) as exc:
            log.error("checkpoint %s not usable, starting fresh: %s", path, exc)
            self._skip_unknown_ids()
            return False
        self.tracker, self.seq, self.track_sensors, self._max_id_seen = tracker, seq, sensors, max_id
        self._prev_ids = set(sensors)
        if tracker.stamp_ns is not None:
            self.buffer.mark_released(self.buffer.slot_of(tracker.stamp_ns))
        log.info(
            "checkpoint restored from %s: %d live tracks, stamp %s, seq %d",
            path,
            tracker.num_live,
            tracker.stamp_ns,
            seq,
        )
        return True

    def _skip_unknown_ids(self) -> None:
        """Start a fresh tracker's ids past any id an earlier instance can have given out.

        A checkpoint file exists but cannot be used, so the ids already published are unknown; ids are never
        reused, so new ones start at the current Unix time in milliseconds (an earlier instance would have had to
        give out more than one id per millisecond of its life to reach it).
        """
        state = self.tracker.state_dict()
        state["next_id"] = max(int(state["next_id"]), time.time_ns() // 1_000_000)
        self.tracker = Tracker.from_state_dict(state)
        log.warning("track ids start at %d (the checkpoint's ids are unknown)", state["next_id"])

    def checkpoint(self, clean: bool = False) -> None:
        """Write the checkpoint now (atomically); ``clean`` marks the last one of an orderly stop."""
        path = self.cfg.checkpoint_path
        if path is None:
            return
        t0 = time.perf_counter()
        service = {
            "seq": self.seq,
            "track_sensors": {str(k): v for k, v in self.track_sensors.items()},
            "max_id_seen": self._max_id_seen,
            "clean": clean,
        }
        try:
            save_checkpoint(path, self.site_id, time.time_ns(), self.tracker.state_dict(), service)
        except (OSError, CheckpointError) as exc:
            log.error("checkpoint %s not written: %s", path, exc)
            self.ctx.errors.labels("checkpoint").inc()
            return
        self.m_stage.labels(self.site_id, "checkpoint").observe(time.perf_counter() - t0)

    # ---------------------------------------------------------------------------------------- input
    def _on_snapshot_query(self, key: str, parameters: str) -> bytes:
        return self._snapshot

    def handle_sample(self, sample: Sample) -> None:
        """Decode one DetectionFrame and put it in the slot buffer (or count why not)."""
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
        self.m_stage.labels(self.site_id, "decode").observe(time.perf_counter() - t0)
        self.frames_in += 1
        self._in_times.append(time.monotonic())
        self.m_inputs.labels(self.site_id, msg.sensor).inc()
        self.last_seen_ns[msg.sensor] = sample.received_ns
        if self._first_input_ns is None:
            self._first_input_ns = sample.received_ns
        self._last_input_wall_ns = sample.received_ns
        frame = SensorFrame(
            msg.sensor,
            msg.seq,
            msg.stamp_ns,
            sample.received_ns,
            msg.boxes,
            msg.scores,
            msg.features,
            msg.time_offset_ns if self.cfg.box_times else None,
        )
        superseded = self.buffer.superseded
        if not self.buffer.push(frame):
            self._drop("late")
        elif self.buffer.superseded != superseded:
            self._drop("superseded")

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
        t0 = time.perf_counter()
        fused = fuse(frames, self.cfg.merge_distance_m, self.tracker.velocity_near if self.cfg.box_times else None)
        t1 = time.perf_counter()
        self.m_stage.labels(site, "fuse").observe(t1 - t0)
        self.m_merged.inc(fused.merged)
        try:
            outputs = self.tracker.step(
                fused.stamp_ns,
                fused.boxes,
                fused.scores,
                fused.features,
                sensor_ids=[",".join(s) for s in fused.sensors],
                ego_xy_m=self.ego_xy_m,
                det_stamps_ns=fused.times_ns,
            )
        except StaleFrameError:
            self._drop("stale", len(frames))
            return
        except ValueError as exc:
            self._drop("invalid", len(frames))
            log.warning("slot at %d dropped: %s", fused.stamp_ns, exc)
            return
        t2 = time.perf_counter()
        self.m_stage.labels(site, "step").observe(t2 - t1)
        self._step_s.append(t2 - t1)
        self._publish(fused.stamp_ns, outputs, [s for s in fused.sensors])
        t3 = time.perf_counter()
        self.m_stage.labels(site, "publish").observe(t3 - t2)
        published_ns = self._last_published_ns
        newest = max(f.received_ns for f in frames)
        oldest = min(f.received_ns for f in frames)
        proc_s = max(0.0, (published_ns - newest) / 1e9)
        self.m_processing.observe(proc_s)
        self._processing_s.append(proc_s)
        self.m_wait.observe(max(0.0, (newest - oldest) / 1e9))
        for f in frames:
            e2e = max(0.0, (published_ns - f.stamp_ns) / 1e9)
            self.m_e2e.observe(e2e)
            self._e2e_s.append(e2e)

    def idle_step(self, now_ns: int) -> None:
        """An empty step at ``now - idle_step_s`` (no input arrived): tracks coast and age out."""
        stamp = now_ns - int(self.cfg.idle_step_s * 1e9)
        if self.tracker.stamp_ns is not None and stamp <= self.tracker.stamp_ns:
            return
        self.buffer.mark_released(self.buffer.slot_of(stamp))
        outputs = self.tracker.step(stamp, np.zeros((0, 7)), np.zeros(0), None, [], self.ego_xy_m)
        self._publish(stamp, outputs, [])

    def _publish(self, stamp_ns: int, outputs: list[TrackOutput], fused_sensors: list[list[str]]) -> None:
        tracks = []
        ids = set()
        counts = {"candidate": 0, "active": 0, "lost": 0}
        for o in outputs:
            ids.add(o.id)
            if o.detection_index is not None and o.detection_index < len(fused_sensors):
                self.track_sensors[o.id] = fused_sensors[o.detection_index]
            sensors = self.track_sensors.get(o.id, []) if o.detection_index is not None else []
            try:
                track = track_message(o, sensors)
            except ValidationError as exc:  # e.g. a diverged filter state: never publish NaN
                self.ctx.errors.labels("invalid_track").inc()
                log.warning("track %d left out of the frame: %s", o.id, exc.errors()[0].get("msg"))
                continue
            counts[o.state] += 1
            tracks.append(track)
        self._life_cycle(ids, stamp_ns)
        self.seq += 1
        published_ns = time.time_ns()
        frame = TrackFrame(site=self.site_id, stamp_ns=stamp_ns, seq=self.seq, published_ns=published_ns, tracks=tracks)
        payload = encode(frame)
        self._pub.put(payload)
        self._snapshot = payload
        self._last_published_ns = time.time_ns()  # after the put: latency figures include encoding and sending
        self._last_step_wall_ns = self._last_published_ns
        self.frames_out += 1
        self._out_times.append(time.monotonic())
        self.m_published.inc()
        for state, n in counts.items():
            self.m_tracks.labels(self.site_id, state).set(n)

    def _life_cycle(self, ids: set[int], stamp_ns: int) -> None:
        new = [i for i in ids if i > self._max_id_seen]
        back = [i for i in ids if i not in self._prev_ids and i in self._gone]
        left = self._prev_ids - ids
        if new:
            self.births += len(new)
            self.m_births.inc(len(new))
            self._max_id_seen = max(new)
        if back:
            self.reids += len(back)
            self.m_reids.inc(len(back))
            for i in back:
                del self._gone[i]
        if left:
            self.deaths += len(left)
            self.m_deaths.inc(len(left))
            for i in left:
                self._gone[i] = stamp_ns
            if len(self._gone) > _GONE_CAP:
                for i in sorted(self._gone, key=self._gone.__getitem__)[: len(self._gone) - _GONE_CAP]:
                    del self._gone[i]
                    self.track_sensors.pop(i, None)
        self._prev_ids = ids

    # ---------------------------------------------------------------------------------------- loop
    def poll(self, timeout_s: float) -> None:
        """One loop turn: receive what arrived (waiting at most ``timeout_s``), release ready slots, idle steps."""
        try:
            sample = self._sub.recv(timeout_s)
            while sample is not None:
                self.handle_sample(sample)
                sample = self._sub.try_recv()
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

    def _next_timeout_s(self) -> float:
        now = time.time_ns()
        deadline = self.buffer.next_deadline_ns()
        wait_ns = self.period_ns if deadline is None else max(0, deadline - now)
        return min(wait_ns / 1e9, self.period_ns / 1e9)

    def run(self, stop: threading.Event | None = None) -> None:
        """Track until ``stop`` (default: the context's stop event) is set; checkpoint on the way out."""
        stop = stop or self.ctx.stop
        try:
            while not stop.is_set() and not self.ctx.stop.is_set():
                self.poll(self._next_timeout_s())
        finally:
            self.checkpoint(clean=True)

    def close(self) -> None:
        """Undeclare everything."""
        self._sub.close()
        self._query.close()
        self._pub.close()
        self.ctx.close()
