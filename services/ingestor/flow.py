"""Flow control of replayed sensors: publish a frame only once the detector has caught up.

The detector reads PointFrames through a ring channel (latest frame wins), so a replay faster than the detector
loses frames. With ``flow_control.max_in_flight_frames = N`` the ingest subscribes to the sensor's
``spb/<site>/<sensor>/detections`` and holds frame ``seq`` back until a DetectionFrame with ``seq >= seq - N``
has arrived (or ``timeout_s`` passes: the frame goes out anyway and the timeout is counted). At most N frames
are then published and not yet detected, so with ``N <=`` the detector's ring capacity (``input_capacity``)
none is overwritten. The replay's pace is the detector's; at speed 0 this is lock-step. The waiting itself
lives in the service (``IngestService._hold``), which also keeps the replayed sensors in step.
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
        description="Also keep the pcap sensors of one replay clock in step: a frame waits while another of "
        "them has a frame stamped more than max_lead_s earlier not yet detected (the tracker groups by stamp)",
    )
    max_lead_s: float = Field(
        0.05,
        ge=0.0,
        le=60.0,
        description="Recorded time a sensor's frame may be ahead of another sensor's oldest undetected frame, s; "
        "below the frame period (0.1 s at 10 Hz) a sensor's next scan waits for the others' previous one",
    )


class FlowGate:
    """The detections of one sensor: the highest DetectionFrame seq seen (thread-safe).

    Args:
        subscription: the sensor's ``detections`` subscription (a ring channel: only the highest seq matters).
        site: site id (detections of another site are ignored).
        sensor: sensor id (detections of another sensor are ignored).
    """

    def __init__(self, subscription: Subscription, site: str, sensor: str) -> None:
        self.subscription = subscription
        self.site = site
        self.sensor = sensor
        self._lock = threading.Lock()
        self.latest_seq = -1
        """Highest detection seq seen (-1 before the first)."""
        self.bad_detections = 0

    def _take(self, payload: bytes) -> None:
        try:
            det = decode(payload, DetectionFrame)
        except CodecError as exc:
            self.bad_detections += 1
            log.debug("sensor %s: undecodable detection ignored: %s", self.sensor, exc)
            return
        if det.site == self.site and det.sensor == self.sensor and det.seq > self.latest_seq:
            self.latest_seq = det.seq

    def poll(self) -> int:
        """Read the detections queued so far; returns the highest seq seen."""
        with self._lock:
            for sample in self.subscription.drain():
                self._take(sample.payload)
            return self.latest_seq

    def wait_one(self, timeout_s: float) -> int:
        """Wait up to ``timeout_s`` for one more detection; returns the highest seq seen."""
        try:
            sample = self.subscription.recv(timeout_s)
        except ChannelClosed:
            time.sleep(timeout_s)
            sample = None
        with self._lock:
            if sample is not None:
                self._take(sample.payload)
            return self.latest_seq

    def close(self) -> None:
        """Close the subscription."""
        self.subscription.close()
