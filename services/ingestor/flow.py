"""Flow control of replayed sensors: publish a frame only once the detector has caught up.

The detector reads PointFrames through a ring channel (latest frame wins), so a replay faster than the detector
loses frames. With ``flow_control.max_in_flight_frames = N`` the ingest subscribes to the sensor's
``spb/<site>/<sensor>/detections`` and holds frame ``seq`` back until a DetectionFrame with ``seq >= seq - N``
has arrived (or ``timeout_s`` passes: the frame goes out anyway and the timeout is counted). At most N frames
are then published and not yet detected, so with ``N <=`` the detector's ring capacity (``input_capacity``)
none is overwritten. The replay's pace is the detector's; at speed 0 this is lock-step.
"""

from __future__ import annotations

import logging
import threading
import time

from pydantic import BaseModel, ConfigDict, Field

from shared.codec import CodecError, decode
from shared.messages import DetectionFrame
from shared.transport import ChannelClosed, Subscription

log = logging.getLogger(__name__)


class FlowControlOptions(BaseModel):
    """Flow control of replayed sensors (pcap and KITTI sources; live sensors cannot be held back)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    max_in_flight_frames: int | None = Field(
        None,
        ge=1,
        le=64,
        description="Frames of a sensor published but not yet detected, at most (None = no flow control). "
        "Keep it <= the detector's input_capacity so no frame is overwritten in its ring channel.",
    )
    timeout_s: float = Field(
        10.0, gt=0.0, le=600.0, description="Longest wait for a detection (or for the other sensors), s"
    )
    align_sensors: bool = Field(
        True,
        description="Also keep the replayed sensors of one replay clock in step: a frame waits while it is "
        "more than max_lead_s ahead of another sensor's next frame (the tracker groups sensors by stamp)",
    )
    max_lead_s: float = Field(
        0.1, ge=0.0, le=60.0, description="Recorded time one sensor may run ahead of the others, s"
    )


class FlowGate:
    """The detections of one sensor, read to decide when its next frame may go out.

    Args:
        subscription: the sensor's ``detections`` subscription (a ring channel: only the highest seq matters).
        site: site id (detections of another site are ignored).
        sensor: sensor id (detections of another sensor are ignored).
        max_in_flight: ``N``: frame ``seq`` waits for a detection with ``seq >= seq - N``.
        timeout_s: longest wait, s.
    """

    def __init__(self, subscription: Subscription, site: str, sensor: str, max_in_flight: int, timeout_s: float):
        self.subscription = subscription
        self.site = site
        self.sensor = sensor
        self.max_in_flight = max_in_flight
        self.timeout_s = timeout_s
        self.latest_seq = -1
        """Highest detection seq seen (-1 before the first)."""
        self.timeouts = 0
        self.bad_detections = 0
        self.wait_s_total = 0.0

    def _take(self, payload: bytes) -> None:
        try:
            det = decode(payload, DetectionFrame)
        except CodecError as exc:
            self.bad_detections += 1
            log.debug("sensor %s: undecodable detection ignored: %s", self.sensor, exc)
            return
        if det.site == self.site and det.sensor == self.sensor and det.seq > self.latest_seq:
            self.latest_seq = det.seq

    def _drain(self) -> None:
        for sample in self.subscription.drain():
            self._take(sample.payload)

    def wait(self, seq: int, stop: threading.Event | None = None) -> bool:
        """Wait until frame ``seq`` may be published; False on a timeout (counted, logged) or a stop."""
        need = seq - self.max_in_flight
        if need < 0:
            return True
        self._drain()
        if self.latest_seq >= need:
            return True
        t0 = time.monotonic()
        deadline = t0 + self.timeout_s
        try:
            while self.latest_seq < need:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    self.timeouts += 1
                    log.warning(
                        "sensor %s: no detection of frame %d after %.1f s; publishing frame %d anyway",
                        self.sensor, need, self.timeout_s, seq,
                    )  # fmt: skip
                    return False
                if stop is not None and stop.is_set():
                    return False
                try:
                    sample = self.subscription.recv(min(remaining, 0.05))
                except ChannelClosed:
                    return False
                if sample is not None:
                    self._take(sample.payload)
            return True
        finally:
            self.wait_s_total += time.monotonic() - t0

    def close(self) -> None:
        """Close the subscription."""
        self.subscription.close()
