"""The detector worker's metrics and health: Prometheus figures, drop counts, the health document.

:class:`DetectorTelemetry` owns the worker's counters; the worker
(:class:`services.detector.service.DetectorService`) reports what happened through its methods and hands the
ownership state (owned sensors, live workers, resuming) to :meth:`DetectorTelemetry.health`, which runs on the
health thread.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Collection
from typing import TYPE_CHECKING, Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from shared.clock import StampGuard
from shared.degrade import DegradationMonitor, DegradationThresholds
from shared.droplog import DropLog

if TYPE_CHECKING:
    from services.detector.service import DetectorServiceConfig

log = logging.getLogger(__name__)


class DetectorTelemetry:
    """One detector worker's metrics, drop counts and health document.

    Args:
        cfg: the service config (degradation thresholds).
        registry: the Prometheus registry of the worker's context.
        guard: the input stamp guard (its degraded sensors show in health).
    """

    def __init__(self, cfg: DetectorServiceConfig, registry: CollectorRegistry, guard: StampGuard) -> None:
        self.guard = guard
        self.monitor = DegradationMonitor(
            DegradationThresholds(window_s=cfg.degraded_window_s, max_drop_fraction=cfg.degraded_drop_fraction)
        )
        self.drops: dict[str, int] = {}
        """Frames dropped so far, by reason (decode, wrong_key, detect, clock, stale, superseded)."""
        self.drop_log = DropLog(log, "frames")
        """The log side of the drops: the first of each reason at once, then a summary per interval."""
        self.frames_in = 0
        self.detections = 0
        self.skipped = 0
        self.decode_errors = 0
        self.detect_errors = 0
        self.stalls = 0
        self.last_inference_ms = 0.0
        self._health_mark = (time.monotonic(), 0, 0)
        r = registry
        self.m_frames = Counter("spb_detector_frames", "Point frames detected", ["sensor"], registry=r)
        self.m_dets = Counter("spb_detector_detections", "Boxes published", ["sensor"], registry=r)
        self.m_skipped = Counter("spb_detector_skipped_frames", "Frames replaced by newer ones", ["sensor"], registry=r)
        self.m_drops = Counter(
            "spb_detector_dropped_frames",
            "Frames dropped, by reason (decode, wrong_key, detect, clock, stale, superseded)",
            ["reason"],
            registry=r,
        )
        self.m_stalls = Counter(
            "spb_detector_stalls", "Times the worker found it had not run for longer than stall_s", registry=r
        )
        self.m_age = Histogram(
            "spb_detector_input_age_seconds",
            "Receive time minus the PointFrame's stamp, s; negative = arrived before its stamp (never clipped)",
            ["sensor"],
            buckets=(-1.0, -0.1, -0.02, -0.005, 0.0, 0.005, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 5.0),
            registry=r,
        )
        self.m_owned = Gauge("spb_detector_owned_sensors", "Sensors this worker owns", registry=r)
        self.m_infer = Histogram(
            "spb_detector_inference_ms",
            "Detector run time per frame, milliseconds",
            buckets=(1, 2, 5, 10, 20, 35, 50, 75, 100, 200, 500),
            registry=r,
        )

    # -- what happened -----------------------------------------------------------------------------------------
    def drop(self, reason: str, n: int = 1) -> None:
        """Count ``n`` frames dropped for ``reason``."""
        self.drops[reason] = self.drops.get(reason, 0) + n
        self.m_drops.labels(reason).inc(n)
        self.drop_log.note(reason, n)

    def decode_error(self) -> None:
        """A PointFrame could not be decoded (dropped as ``decode``)."""
        self.decode_errors += 1
        self.drop("decode")

    def detect_error(self) -> None:
        """The detector rejected a frame (dropped as ``detect``)."""
        self.detect_errors += 1
        self.drop("detect")

    def input_age(self, sensor: str, age_s: float) -> None:
        """Receive time minus the stamp of one PointFrame of ``sensor``, seconds."""
        self.m_age.labels(sensor).observe(age_s)

    def detected(self, sensor: str, n_boxes: int, inference_ms: float) -> None:
        """One DetectionFrame of ``sensor`` with ``n_boxes`` boxes was published."""
        self.frames_in += 1
        self.detections += n_boxes
        self.last_inference_ms = inference_ms
        self.m_frames.labels(sensor).inc()
        self.m_dets.labels(sensor).inc(n_boxes)
        self.m_infer.observe(inference_ms)

    def superseded(self, sensor: str, n: int) -> None:
        """``n`` frames of ``sensor`` were replaced by newer ones in its ring channel."""
        self.skipped += n
        self.m_skipped.labels(sensor).inc(n)
        self.drop("superseded", n)

    def stalled(self) -> None:
        """The worker found it had not run for longer than ``stall_s``."""
        self.stalls += 1
        self.m_stalls.inc()

    def owned(self, n: int) -> None:
        """The worker owns ``n`` sensors now."""
        self.m_owned.set(n)

    # -- health ------------------------------------------------------------------------------------------------
    def health(self, owned: Collection[str], live_workers: int, resuming: bool) -> dict[str, Any]:
        """The health document (runs on the health thread).

        Args:
            owned: the sensors the worker owns now.
            live_workers: how many live workers the site has (this one included).
            resuming: True while the worker waits after a stall before publishing again.
        """
        self.drop_log.tick()
        now = time.monotonic()
        last_t, last_frames, last_dets = self._health_mark
        dt = max(now - last_t, 1e-6)
        rates = {
            "frames_per_s": (self.frames_in - last_frames) / dt,
            "detections_per_s": (self.detections - last_dets) / dt,
            "owned_sensors": float(len(owned)),
        }
        self._health_mark = (now, self.frames_in, self.detections)
        drops = dict(self.drops)  # a copy: the worker thread adds to it
        extra = [f"sensor {s} clock: {why}" for s, why in sorted(self.guard.degraded(time.time_ns()).items())]
        if resuming:
            extra.append("resuming after a stall")
        status, reason = self.monitor.evaluate(now, drops, self.frames_in, extra_reasons=extra)
        owns = f"owns {','.join(sorted(owned)) or '-'}; {live_workers} live workers"
        return {
            "status": status,
            "rates": rates,
            "drops": {**drops, "skipped": self.skipped, "stalls": self.stalls},
            "latency_ms": {"inference_last": self.last_inference_ms},
            "detail": f"{reason}; {owns}" if reason else owns,
        }
