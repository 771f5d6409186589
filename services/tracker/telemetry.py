"""The tracker service's metrics and health: Prometheus figures, drop and loss accounting, the health document.

:class:`TrackerTelemetry` owns every figure the loop updates and the health thread reads, and the lock both take.
The service (:class:`services.tracker.service.TrackerService`) reports what happened through its methods; the
health collector (:meth:`TrackerTelemetry.health`) runs on the health thread and reads a snapshot taken under the
lock.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import TYPE_CHECKING, Any

import numpy as np
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from services.tracker.fusion import SensorFrame
from services.tracker.site import SiteStep
from shared.clock import StampGuard
from shared.degrade import DegradationMonitor, DegradationThresholds
from shared.droplog import DropLog
from shared.messages import HealthStatus, SensorHealth

if TYPE_CHECKING:
    from services.tracker.service import TrackerServiceConfig

log = logging.getLogger(__name__)

LATENCY_BUCKETS_S = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)


def _percentiles_ms(values: list[float]) -> tuple[float, float]:
    if not values:
        return 0.0, 0.0
    arr = np.fromiter(values, dtype=np.float64)
    return float(np.percentile(arr, 50) * 1e3), float(np.percentile(arr, 99) * 1e3)


class TrackerTelemetry:
    """One site tracker's metrics, drop/loss accounting and health document.

    Args:
        cfg: the service config (sensor timeout, degradation thresholds).
        site_id: the site, the ``site`` label of every metric.
        known_sensors: the sensors of the site config.
        registry: the Prometheus registry of the service's context.
        guard: the input stamp guard (its degraded sensors show in health).
    """

    def __init__(
        self,
        cfg: TrackerServiceConfig,
        site_id: str,
        known_sensors: set[str],
        registry: CollectorRegistry,
        guard: StampGuard,
    ) -> None:
        self.cfg = cfg
        self.site_id = site_id
        self.known_sensors = known_sensors
        self.guard = guard
        self.monitor = DegradationMonitor(
            DegradationThresholds(
                window_s=cfg.degraded_window_s,
                max_drop_fraction=cfg.degraded_drop_fraction,
                min_drops=cfg.degraded_min_drops,
                max_lag_s=cfg.max_lag_s,
            )
        )
        # The loop mutates the figures below, the health thread reads them: both under this lock.
        self.lock = threading.Lock()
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
        self.drop_log = DropLog(log, "inputs")
        """The log side of the drops: the first of each reason at once, then a summary per interval."""
        self.upstream_lost: dict[str, int] = {}
        self._last_seq: dict[str, int] = {}
        self._shed_of: dict[str, int] = {}  # inputs of a sensor dropped here since its last tracked frame
        self._queue_dropped = 0
        self._queue_credit = 0  # queue drops not yet matched to a seq gap
        self.last_stamp_ns: int | None = None
        self.frames_in = 0
        self.frames_out = 0
        self._started_ns = time.time_ns()
        self._processing_s: deque[float] = deque(maxlen=1000)
        self._e2e_s: deque[float] = deque(maxlen=1000)
        self._step_s: deque[float] = deque(maxlen=1000)
        self._rate_history: deque[tuple[float, int, int]] = deque()  # health side, under its own lock
        self._rate_lock = threading.Lock()
        self._setup_metrics(registry)

    def _setup_metrics(self, r: CollectorRegistry) -> None:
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

    # ---------------------------------------------------------------------------------------- what happened
    def drop(self, reason: str, n: int = 1) -> None:
        """Count ``n`` inputs dropped for ``reason``."""
        with self.lock:
            self.drops[reason] = self.drops.get(reason, 0) + n
        self.m_dropped.labels(self.site_id, reason).inc(n)
        self.drop_log.note(reason, n)

    def dropped_here(self, sensor: str) -> None:
        """One input of ``sensor`` was dropped by this service: not to be counted as lost upstream."""
        with self.lock:
            self._shed_of[sensor] = self._shed_of.get(sensor, 0) + 1

    def stage(self, stage: str, seconds: float) -> None:
        """Observe the time of one pipeline stage."""
        self.m_stage.labels(self.site_id, stage).observe(seconds)

    def track_seq(self, sensor: str, seq: int) -> None:
        """Count the frames of ``sensor`` that never arrived (gaps in its frame seq), not those lost here.

        A DetectionFrame carries the seq of the PointFrame it was detected in (the ingestor's per-sensor frame
        counter), so a frame the detector skipped or lost in a failover is a gap. Frames this service shed unread
        or refused for their stamp are subtracted from their sensor's next gap; the input queue's own drops
        (which do not say whose frame they were) are a credit that later gaps of any sensor use up, so the total
        is never inflated by drops already counted as ``queue``. A seq far below the last one is a restarted
        source (counting starts again); a repeated or slightly older one is ignored.
        """
        with self.lock:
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

    def queue_dropped(self, dropped_total: int) -> None:
        """Carry the input subscription's own drop count (a full queue) into the ``queue`` drop counter."""
        if dropped_total > self._queue_dropped:
            self.drop("queue", dropped_total - self._queue_dropped)
            with self.lock:
                self._queue_credit += dropped_total - self._queue_dropped
                self._queue_dropped = dropped_total

    def input_accepted(self, sensor: str, received_ns: int) -> None:
        """One DetectionFrame of ``sensor`` passed the checks."""
        with self.lock:
            self.frames_in += 1
            self.last_seen_ns[sensor] = received_ns
        self.m_inputs.labels(self.site_id, sensor).inc()

    def slot_stepped(self, step: SiteStep) -> None:
        """A slot was fused and tracked (before its publication)."""
        assert step.fused is not None
        self.m_stage.labels(self.site_id, "fuse").observe(step.fuse_s)
        self.m_merged.inc(step.fused.merged)
        self.m_stage.labels(self.site_id, "step").observe(step.step_s)

    def slot_published(self, step: SiteStep, frames: list[SensorFrame], publish_s: float, published_ns: int) -> None:
        """A slot's TrackFrame went out: its latencies."""
        self.m_stage.labels(self.site_id, "publish").observe(publish_s)
        newest = max(f.received_ns for f in frames)
        oldest = min(f.received_ns for f in frames)
        proc_s = max(0.0, (published_ns - newest) / 1e9)
        self.m_processing.observe(proc_s)
        self.m_wait.observe(max(0.0, (newest - oldest) / 1e9))
        e2es = [max(0.0, (published_ns - f.stamp_ns) / 1e9) for f in frames]
        for e2e in e2es:
            self.m_e2e.observe(e2e)
        with self.lock:
            self._step_s.append(step.step_s)
            self._processing_s.append(proc_s)
            self._e2e_s.extend(e2es)

    def step_counted(self, step: SiteStep) -> None:
        """The births, re-identifications and deaths of one step (slot or idle)."""
        if step.births:
            self.m_births.inc(step.births)
        if step.reids:
            self.m_reids.inc(step.reids)
        if step.deaths:
            self.m_deaths.inc(step.deaths)

    def frame_published(self, step: SiteStep, published_ns: int) -> None:
        """One TrackFrame (of a slot or an idle step) was published at ``published_ns``."""
        self.last_stamp_ns = step.stamp_ns
        with self.lock:
            self.frames_out += 1
        self.m_published.inc()
        self.m_lag.set((published_ns - step.stamp_ns) / 1e9)
        for state, n in step.counts.items():
            self.m_tracks.labels(self.site_id, state).set(n)

    # ---------------------------------------------------------------------------------------- health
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
        stamp = self.last_stamp_ns
        if stamp is None:
            return None
        return ((time.time_ns() if now_ns is None else now_ns) - stamp) / 1e9

    def health(self) -> dict[str, Any]:
        """The health figures, from a snapshot taken under the loop's lock (runs on the health thread)."""
        self.drop_log.tick()
        now_ns = time.time_ns()
        now = time.monotonic()
        with self.lock:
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
