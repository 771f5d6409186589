"""Flow control of replayed sensors: publish a frame only once the detector has caught up.

The detector reads PointFrames through a ring channel (latest frame wins), so a replay faster than the detector
loses frames. With ``flow_control.max_in_flight_frames = N`` the ingest subscribes to the sensor's
``spb/<site>/<sensor>/detections`` and holds frame ``seq`` back until a DetectionFrame with ``seq >= seq - N``
has arrived (or ``timeout_s`` passes: the frame goes out anyway and the timeout is counted). At most N frames
are then published and not yet detected, so with ``N <=`` the detector's ring capacity (``input_capacity``)
none is overwritten. The replay's pace is the detector's; at speed 0 this is lock-step. The waiting itself
lives in the service (``IngestService._hold``), which also keeps the replayed sensors in step; what each sensor has
in flight is in :class:`FlowLedger`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field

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


@dataclass
class _Entry:
    """The flow book-keeping of one sensor (under :class:`FlowLedger`'s lock)."""

    gate: FlowGate
    pending_ns: int | None = None
    last_ns: int | None = None
    in_flight: deque[tuple[int, int]] = field(default_factory=lambda: deque(maxlen=1024))


class FlowLedger:
    """What each flow-controlled sensor has published and not yet seen detected, and the frame it holds back.

    Each sensor's thread writes its own entry (:meth:`holding`, :meth:`published`) and reads the others'
    (:meth:`behind`), all under one lock.

    Args:
        max_lead_s: recorded time a sensor's frame may be ahead of another sensor's oldest undetected frame, s.
    """

    def __init__(self, max_lead_s: float) -> None:
        self._lock = threading.Lock()
        self._lead_ns = int(max_lead_s * 1e9)
        self._entries: dict[str, _Entry] = {}

    def track(self, sensor: str, gate: FlowGate) -> None:
        """Keep the book of ``sensor``, whose detections ``gate`` reports."""
        with self._lock:
            self._entries[sensor] = _Entry(gate)

    def _progress_ns(self, entry: _Entry) -> int | None:
        """Stamp up to which a sensor is done: its oldest published frame not yet detected, else the frame it
        holds, else its last published frame (None before its first frame). Caller holds the lock."""
        detected = entry.gate.poll()
        while entry.in_flight and entry.in_flight[0][0] <= detected:
            entry.in_flight.popleft()
        if entry.in_flight:
            return entry.in_flight[0][1]
        return entry.pending_ns if entry.pending_ns is not None else entry.last_ns

    def behind(self, others: Iterable[str], stamp_ns: int) -> list[str]:
        """Those of ``others`` still busy with a frame more than ``max_lead_s`` older than ``stamp_ns``."""
        out = []
        with self._lock:
            for sensor in others:
                done = self._progress_ns(self._entries[sensor])
                if done is None or stamp_ns - done > self._lead_ns:
                    out.append(sensor)
        return out

    def holding(self, sensor: str, stamp_ns: int) -> None:
        """``sensor`` holds back its frame stamped ``stamp_ns``."""
        with self._lock:
            self._entries[sensor].pending_ns = stamp_ns

    def published(self, sensor: str, seq: int, stamp_ns: int) -> None:
        """Frame ``seq`` of ``sensor`` is out (or failed: a later detection clears it)."""
        with self._lock:
            entry = self._entries[sensor]
            entry.pending_ns = None
            entry.last_ns = stamp_ns
            entry.in_flight.append((seq, stamp_ns))
