"""The detector worker: PointFrames of the sensors it owns in, DetectionFrames out.

A worker serves one site. Every worker of the site declares a liveliness token; each one watches the others' tokens
and owns the sensors that rendezvous hashing over the live workers gives it (:mod:`services.detector.ownership`), so
N workers share the sensors with no coordinator, and a dead worker's sensors move to the others as soon as its token
disappears. Per owned sensor the worker subscribes with a ring channel of ``input_capacity`` (latest frame wins:
a slow worker skips frames, counted, instead of building a backlog) and keeps its own detector (the background
model is per sensor, persisted under ``background_dir``).

Back-pressure never crosses workers: DetectionFrames are published with drop congestion (a stopped consumer loses
its own samples, it never blocks this worker). A worker that was itself stopped (SIGSTOP, a frozen VM) for longer
than ``stall_s`` has been declared gone by the router and its sensors have moved; on resuming it drops the frames it
queued meanwhile (``stale``) and publishes nothing until the router reports its liveliness token again and the
others have had ``resume_settle_s`` to hand the sensors back, so it never republishes a frame another worker
already detected. Every PointFrame's stamp is checked against its receive time (:class:`~shared.clock.StampGuard`,
drop reason ``clock``); every drop is a Prometheus counter by reason and is in health, which turns ``degraded``
(:class:`~shared.degrade.DegradationMonitor`) when drops pass a threshold or a sensor's clock jumped.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

from pydantic import Field

from services.detector.ownership import owned_by
from services.detector.presets import backend_options, check_options
from services.detector.range_image import state_path_for
from services.detector.registry import BACKENDS
from services.detector.sensor import SensorDetector
from services.detector.telemetry import DetectorTelemetry
from shared import keys
from shared.atomic import STATE_WRITER
from shared.clock import StampGuard
from shared.codec import CodecError, decode, encode
from shared.config import (
    ClockWindowConfig,
    LogConfig,
    MetricsConfig,
    SensorConfig,
    ServiceSettings,
    SiteConfig,
    TransportConfig,
)
from shared.messages import DetectionFrame, PointFrame
from shared.service import ServiceContext
from shared.transport import ChannelClosed, Publisher, Subscription, Transport

log = logging.getLogger(__name__)

SERVICE = "detector"


class DetectorServiceConfig(ServiceSettings, env_prefix="SPB_DETECT__"):
    """Config of ``spbtrack detect``."""

    site: Path | None = Field(None, description="Site config YAML whose sensors this pool serves")
    instance: str | None = Field(None, description="Instance id; <hostname>-<pid> when unset")
    transport: TransportConfig = Field(default_factory=TransportConfig, description="Zenoh connection")
    metrics: MetricsConfig = Field(default_factory=MetricsConfig, description="Prometheus endpoint")
    log: LogConfig = Field(default_factory=LogConfig, description="Logging")
    backend: str = Field("geometric", description="Detector backend name (see the registry)")
    detector: dict[str, Any] = Field(
        default_factory=dict, description="Backend options, merged over the sensor model's preset"
    )
    background_dir: Path | None = Field(
        Path("var/background"),
        description="Folder of the per-sensor background files (<site>-<sensor>.npz); unset keeps them in memory",
    )
    input_capacity: int = Field(1, ge=1, le=16, description="Ring channel size per sensor, frames (1 = latest)")
    relearn_check_s: float = Field(
        1.0, gt=0.0, le=60.0, description="Period of checking for relearn requests (marker files), seconds"
    )
    idle_sleep_s: float = Field(
        0.05,
        gt=0.0,
        le=0.1,
        description="Longest wait when no owned sensor has a frame waiting, seconds (a frame or a change of the "
        "live workers ends it at once; it bounds how late the stall and relearn checks run on an idle worker)",
    )
    stall_s: float | None = Field(
        None,
        gt=0.0,
        le=600.0,
        description="Time the worker may spend not running (SIGSTOP, a frozen VM) before its queued frames count "
        "as stale and its ownership is re-established before it publishes again, seconds; None = the lease",
    )
    resume_settle_s: float = Field(
        1.0,
        ge=0.0,
        le=60.0,
        description="After a stall, how long the worker waits once the router sees its token again (the others "
        "release its sensors meanwhile) before it publishes, seconds",
    )
    clock: ClockWindowConfig = Field(default_factory=ClockWindowConfig, description="Accepted PointFrame stamps")
    degraded_window_s: float = Field(10.0, gt=0.0, le=3600.0, description="Window of the degraded verdict, s")
    degraded_drop_fraction: float = Field(
        0.1, ge=0.0, le=1.0, description="Dropped fraction of the window's frames that makes the worker degraded"
    )


def transport_lease_s(transport: TransportConfig) -> float:
    """The link lease of a transport config, seconds."""
    return transport.lease_ms / 1000.0


def background_path(background_dir: Path, site: str, sensor: str) -> Path:
    """The background state file of one sensor."""
    return background_dir / f"{site}-{sensor}.npz"


def relearn_marker(background_dir: Path, site: str, sensor: str) -> Path:
    """The file whose presence asks the sensor's owner to relearn its background (``spbtrack detect-relearn``)."""
    return background_dir / f"{site}-{sensor}.relearn"


def request_relearn(background_dir: Path, site: str, sensors: list[str]) -> list[Path]:
    """Ask for a new background learning period of ``sensors``: the worker that owns each sensor (now, or at its
    next start) relearns within about a second; returns the marker files written."""
    background_dir.mkdir(parents=True, exist_ok=True)
    out = []
    for sensor in sensors:
        marker = relearn_marker(background_dir, site, sensor)
        marker.write_text("relearn\n")
        out.append(marker)
    return out


class DetectorService:
    """One worker of a site's detector pool; :meth:`run` until its stop event is set.

    Args:
        cfg: the service config.
        site: the site config.
        transport: an open transport.
    """

    def __init__(self, cfg: DetectorServiceConfig, site: SiteConfig, transport: Transport) -> None:
        self.cfg = cfg
        self.site = site
        self.transport = transport
        self.sensors: dict[str, SensorConfig] = {s.id: s for s in site.sensors}
        BACKENDS.get(cfg.backend)  # an unknown backend fails here, with the valid names
        for sensor in self.sensors.values():  # bad detector options fail at start, not at the first frame
            check_options(
                cfg.backend, backend_options(cfg.backend, sensor.model, cfg.detector, self._state_path(sensor))
            )
        self.ctx = ServiceContext(transport, site.site, SERVICE, cfg.instance, cfg.metrics, collect_health=self._health)
        self.instance = self.ctx.instance
        self._wake = threading.Event()
        """Set when a frame arrives on an owned sensor or the live workers change: the idle loop waits on it."""
        self._watch = transport.liveliness_watch(keys.liveliness_pattern(site.site, SERVICE))
        self._watch.wake_on_change(self._wake)
        self._watch_version = -1
        self._subs: dict[str, Subscription] = {}
        self._pubs: dict[str, Publisher] = {}
        self._detectors: dict[str, SensorDetector] = {}
        self._dropped_base: dict[str, int] = {}
        self.stall_s = cfg.stall_s if cfg.stall_s is not None else transport_lease_s(cfg.transport)
        self._resumed_at: float | None = None
        self._token_seen_at: float | None = None
        self._token_check_at = 0.0
        self._mark = (time.monotonic(), time.thread_time())
        self.guard = StampGuard(
            cfg.clock.window(),
            what="PointFrame",
        )
        self.telemetry = DetectorTelemetry(cfg, self.ctx.registry, self.guard)
        """Metrics, drop counts and the health document."""
        self.rebalances = 0
        self.relearns = 0
        self._last_relearn_check = 0.0
        # The token goes out as soon as the worker is built: the others release its sensors when they see it, so
        # the earlier it is seen, the less a restarted worker's first frames overlap theirs.
        self.start()

    def start(self) -> DetectorService:
        """Declare the liveliness token (the other workers then share the sensors with this one) and start
        health; idempotent (the constructor calls it last, once everything health reads exists)."""
        self.ctx.start()
        return self

    # -- ownership ---------------------------------------------------------------------------------------------
    def live_workers(self) -> set[str]:
        """Instance ids of the live workers of this site (this one included)."""
        out = {self.instance}
        for key in self._watch.alive():
            try:
                parsed = keys.parse_key(key)
            except ValueError:
                continue
            if parsed.instance:
                out.add(parsed.instance)
        return out

    @property
    def owned(self) -> set[str]:
        """The sensors this worker serves now."""
        return set(self._subs)

    def rebalance(self) -> None:
        """Subscribe to the sensors this worker owns now and drop the others."""
        want = owned_by(self.instance, self.sensors, self.live_workers())
        for sensor in sorted(set(self._subs) - want):
            self._subs.pop(sensor).close()
            det = self._detectors.pop(sensor, None)
            if det is not None:
                det.close()  # persists the sensor's background for its new owner
            log.info("released sensor %s", sensor)
        for sensor in sorted(want - set(self._subs)):
            self._subs[sensor] = self.transport.subscribe(
                keys.points_key(self.site.site, sensor), "ring", self.cfg.input_capacity
            )
            self._subs[sensor].wake_on_arrival(self._wake)
            self._dropped_base[sensor] = 0
            if sensor not in self._pubs:
                self._pubs[sensor] = self.transport.publisher(keys.detections_key(self.site.site, sensor), "drop")
            log.info("took sensor %s", sensor)
        self.telemetry.owned(len(self._subs))
        self.rebalances += 1

    # -- frames ------------------------------------------------------------------------------------------------
    def _state_path(self, sensor: SensorConfig) -> Path | None:
        """The sensor's backend state file (its background), or None to keep it in memory."""
        if self.cfg.background_dir is None:
            return None
        return background_path(self.cfg.background_dir, self.site.site, sensor.id)

    def _detector(self, sensor: str) -> SensorDetector:
        det = self._detectors.get(sensor)
        if det is None:
            cfg = self.sensors[sensor]
            det = SensorDetector(cfg, self.cfg.backend, self.cfg.detector, self._state_path(cfg))
            self._detectors[sensor] = det
        return det

    def _drop(self, reason: str, n: int = 1) -> None:
        self.telemetry.drop(reason, n)

    def process(self, sensor: str, payload: bytes, received_ns: int) -> DetectionFrame | None:
        """Detect one encoded PointFrame and publish its DetectionFrame; bad input is counted and dropped."""
        try:
            frame = decode(payload, PointFrame)
        except CodecError as exc:
            self.telemetry.decode_error()
            log.warning("dropped an undecodable frame of %s: %s", sensor, exc)
            return None
        if frame.site != self.site.site or frame.sensor != sensor:
            self._drop("wrong_key")
            return None
        self.telemetry.input_age(sensor, (received_ns - frame.stamp_ns) / 1e9)
        # a replayed frame in no-skip or speed-0 mode follows the recording's time, not the host clock: not checked
        if not frame.replay and not self.guard.check(sensor, frame.stamp_ns, received_ns):
            self._drop("clock")
            return None
        try:
            out = self._detector(sensor).detect_frame(frame, received_ns)
        except ValueError as exc:
            self.telemetry.detect_error()
            log.warning("detector rejected frame %d of %s: %s", frame.seq, sensor, exc)
            return None
        ms = out.inference_ms
        if self._stalled() or sensor not in self._subs:
            # stopped while detecting: the frame is stale and the sensor may have moved meanwhile
            self._drop("stale")
            return None
        self._pubs[sensor].put(encode(out))
        self.telemetry.detected(sensor, len(out.scores), ms)
        return out

    def _count_skips(self) -> None:
        for sensor, sub in self._subs.items():
            dropped = sub.dropped
            new = dropped - self._dropped_base.get(sensor, 0)
            if new > 0:
                self.telemetry.superseded(sensor, new)
                self._dropped_base[sensor] = dropped

    # -- stalls ------------------------------------------------------------------------------------------------
    def _stalled(self) -> bool:
        """True (once per stall) when this thread was kept from running for longer than ``stall_s`` since the
        last check: wall time minus this thread's CPU time, so a slow detection is not a stall, a SIGSTOP is."""
        mono, cpu = time.monotonic(), time.thread_time()
        last_mono, last_cpu = self._mark
        self._mark = (mono, cpu)
        off_cpu_s = (mono - last_mono) - (cpu - last_cpu)
        if off_cpu_s <= self.stall_s:
            return False
        self.telemetry.stalled()
        self._resumed_at = mono
        self._token_seen_at = None
        self._token_check_at = 0.0
        log.warning(
            "worker %s did not run for %.1f s (stopped?); dropping its queued frames and re-establishing ownership",
            self.instance,
            off_cpu_s,
        )
        return True

    def _drain_stale(self) -> None:
        for sub in self._subs.values():
            try:
                n = len(sub.drain())
            except ChannelClosed:
                continue
            if n:
                self._drop("stale", n)

    def _resuming(self) -> bool:
        """After a stall: True while the worker must not publish (its frames are dropped as ``stale``).

        It waits until the router reports its own liveliness token again (the link was dropped while it was
        stopped: the session reconnects and redeclares it), then ``resume_settle_s`` more for the other workers to
        see it and hand its sensors back; the frames queued until then are dropped.
        """
        if self._resumed_at is None:
            return False
        now = time.monotonic()
        if self._token_seen_at is None:
            if now < self._token_check_at:
                return True
            self._token_check_at = now + 0.25
            own = keys.liveliness_key(self.site.site, SERVICE, self.instance)
            try:
                seen = own in self.transport.liveliness_get(own, 0.25)
            except Exception as exc:  # the session is reconnecting
                log.debug("liveliness query failed: %s", exc)
                seen = False
            if not seen:
                return True
            self._token_seen_at = time.monotonic()
        if time.monotonic() - self._token_seen_at < self.cfg.resume_settle_s:
            return True
        self._drain_stale()
        self._resumed_at = None
        self._token_seen_at = None
        log.info("worker %s resumed: owns %s", self.instance, ",".join(sorted(self._subs)) or "-")
        return False

    def step(self) -> int:
        """Rebalance if the live workers changed, then detect at most one waiting frame per owned sensor."""
        if self._stalled():
            self._drain_stale()
        if self._watch.version != self._watch_version:
            self._watch_version = self._watch.version
            self.rebalance()
        if self._resuming():
            self._drain_stale()
            self._count_skips()
            return 0
        done = 0
        for sensor, sub in list(self._subs.items()):
            try:
                sample = sub.try_recv()
            except ChannelClosed:
                continue
            if sample is None:
                continue
            self.process(sensor, sample.payload, sample.received_ns)
            done += 1
        self._count_skips()
        if time.monotonic() - self._last_relearn_check >= self.cfg.relearn_check_s:
            self._last_relearn_check = time.monotonic()
            self._check_relearn()
        return done

    def _check_relearn(self) -> None:
        if self.cfg.background_dir is None:
            return
        for sensor in self._subs:
            marker = relearn_marker(self.cfg.background_dir, self.site.site, sensor)
            if not marker.exists():
                continue
            self._detector(sensor).relearn()
            STATE_WRITER.flush()  # a save still on its way would bring the old state back after the unlink
            voxel_file = background_path(self.cfg.background_dir, self.site.site, sensor)
            voxel_file.unlink(missing_ok=True)
            Path(str(state_path_for(str(voxel_file)))).unlink(missing_ok=True)  # the range image's, beside it
            marker.unlink(missing_ok=True)
            self.relearns += 1
            log.info("background of %s: relearning on request", sensor)

    def run(self) -> None:
        """Serve until ``ctx.stop`` is set."""
        self.start()
        log.info("detector worker %s serving site %s (%d sensors)", self.instance, self.site.site, len(self.sensors))
        self._mark = (time.monotonic(), time.thread_time())
        while not self.ctx.stop.is_set():
            self._wake.clear()  # before the step: a frame that arrives during it sets the event again
            if self.step() == 0:
                self._wake.wait(self.cfg.idle_sleep_s)

    def _health(self) -> dict[str, Any]:
        """The health document (runs on the health thread; see :meth:`DetectorTelemetry.health`)."""
        return self.telemetry.health(list(self._subs), len(self.live_workers()), self._resumed_at is not None)

    # -- figures (the telemetry's) -----------------------------------------------------------------------------
    @property
    def drops(self) -> dict[str, int]:
        """Frames dropped so far, by reason (decode, wrong_key, detect, clock, stale, superseded)."""
        return self.telemetry.drops

    @property
    def frames_in(self) -> int:
        """Frames detected and published so far."""
        return self.telemetry.frames_in

    @property
    def detections(self) -> int:
        """Boxes published so far."""
        return self.telemetry.detections

    @property
    def skipped(self) -> int:
        """Frames replaced by newer ones so far."""
        return self.telemetry.skipped

    @property
    def decode_errors(self) -> int:
        """Undecodable frames so far."""
        return self.telemetry.decode_errors

    @property
    def detect_errors(self) -> int:
        """Frames the detector rejected so far."""
        return self.telemetry.detect_errors

    @property
    def stalls(self) -> int:
        """Times the worker found it had not run for longer than ``stall_s``."""
        return self.telemetry.stalls

    @property
    def last_inference_ms(self) -> float:
        """Detector run time of the latest frame, milliseconds."""
        return self.telemetry.last_inference_ms

    def close(self) -> None:
        """Persist detector state, close subscriptions, remove the liveliness token, log pending drops."""
        self.telemetry.drop_log.flush()
        for det in self._detectors.values():
            det.close()
        for sub in self._subs.values():
            sub.close()
        self._subs.clear()
        self._watch.close()
        self.ctx.close()
