"""Versioned messages that cross a process seam.

Every message carries ``v`` (its schema version), ``site`` and ``stamp_ns`` (Unix epoch, nanoseconds). Arrays are
numpy arrays with a fixed dtype and shape, documented per field; on the wire they travel as raw bytes with dtype and
shape (see :mod:`shared.codec`). Validation checks dtypes, shapes, finiteness and ranges, so a message that passed
validation can be used without further checks.

Frames and units follow the Contracts: points in the sensor frame (x forward, y left, z up, metres); boxes
``(x, y, z, l, w, h, yaw)`` in the site frame with z the box centre and yaw in (-pi, pi]; scores are probabilities.
"""

from __future__ import annotations

import math
import re
from enum import StrEnum
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
import numpy.typing as npt
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PlainSerializer,
    PlainValidator,
    WithJsonSchema,
    field_validator,
    model_validator,
)

from shared.detections import Detections

NAME_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"
_NAME_RE = re.compile(NAME_PATTERN)

#: Largest number of points accepted in one PointFrame (a QT128 dual-return frame holds 230,400 slots).
MAX_POINTS = 2_000_000
#: Largest number of boxes in one DetectionFrame or tracks in one TrackFrame.
MAX_BOXES = 20_000
#: Largest feature dimension of a detection embedding.
MAX_FEATURE_DIM = 1024


def _array_validator(value: Any) -> npt.NDArray[Any]:
    if isinstance(value, np.ndarray):
        return value
    if isinstance(value, list | tuple):
        return np.asarray(value)
    raise ValueError(f"expected a numpy array, got {type(value).__name__}")


def _array_serializer(value: npt.NDArray[Any]) -> list[Any]:
    return value.tolist()


_ARRAY_JSON_SCHEMA = {
    "type": "object",
    "description": (
        "A numpy array on the wire: a msgpack map {'__nd__': true, 'dtype': numpy dtype string such as '<f4', "
        "'shape': list of ints, 'data': raw little-endian bytes in C order}."
    ),
    "properties": {
        "__nd__": {"const": True},
        "dtype": {"type": "string"},
        "shape": {"type": "array", "items": {"type": "integer", "minimum": 0}},
        "data": {"type": "string", "contentEncoding": "binary"},
    },
    "required": ["__nd__", "dtype", "shape", "data"],
}

NDArray = Annotated[
    npt.NDArray[Any],
    PlainValidator(_array_validator),
    PlainSerializer(_array_serializer, when_used="json"),
    WithJsonSchema(_ARRAY_JSON_SCHEMA),
]
"""A numpy array field; the model's validators fix its dtype and shape."""


def check_array(
    value: npt.NDArray[Any] | None,
    name: str,
    dtype: npt.DTypeLike,
    shape: tuple[int | None, ...],
    *,
    finite: bool = False,
    max_rows: int | None = None,
) -> None:
    """Raise ``ValueError`` naming ``name`` when ``value`` does not have ``dtype`` and ``shape``.

    ``None`` in ``shape`` matches any length along that axis.
    """
    if value is None:
        return
    want = np.dtype(dtype)
    if value.dtype != want:
        raise ValueError(f"{name}: dtype {value.dtype} is not {want}")
    if value.ndim != len(shape):
        raise ValueError(f"{name}: expected {len(shape)} dimensions, got shape {value.shape}")
    for axis, (got, expect) in enumerate(zip(value.shape, shape, strict=True)):
        if expect is not None and got != expect:
            raise ValueError(f"{name}: axis {axis} has length {got}, expected {expect}")
    if max_rows is not None and value.ndim > 0 and value.shape[0] > max_rows:
        raise ValueError(f"{name}: {value.shape[0]} rows exceed the limit of {max_rows}")
    if finite and value.size and not np.isfinite(value).all():
        raise ValueError(f"{name}: contains NaN or infinite values")


def check_name(value: str, what: str) -> str:
    """Validate a site, sensor, zone, line, service or instance name (``[A-Za-z0-9_-]{1,64}``)."""
    if not _NAME_RE.match(value):
        raise ValueError(f"{what} {value!r} must match {NAME_PATTERN}")
    return value


Name = Annotated[str, Field(pattern=NAME_PATTERN, description="A name: letters, digits, '_' or '-', 1-64 chars")]
StampNs = Annotated[int, Field(ge=0, lt=2**63, description="Unix epoch time, nanoseconds")]


class Message(BaseModel):
    """Base of every message: frozen, strict about unknown fields, versioned."""

    model_config = ConfigDict(frozen=True, extra="forbid", arbitrary_types_allowed=True)

    #: The schema version written by this code; decoders reject any other.
    VERSION: ClassVar[int] = 1

    v: int = Field(1, description="Schema version of this message type")
    site: Name = Field(description="Site (building) the message belongs to")
    stamp_ns: StampNs = Field(description="Time the message refers to, Unix epoch ns")

    @field_validator("v")
    @classmethod
    def _check_version(cls, value: int) -> int:
        if value != cls.VERSION:
            raise ValueError(f"unsupported {cls.__name__} version {value} (this build reads {cls.VERSION})")
        return value


class Clock(StrEnum):
    """Which clock a PointFrame's ``stamp_ns`` comes from."""

    SENSOR = "sensor"
    HOST = "host"


class PointFrame(Message):
    """One sensor revolution (or file frame) of points, in the sensor frame.

    Arrays:
        points: float32 (N, 4): x, y, z in metres (x forward, y left, z up) and intensity (0-255 for Hesai).
        time_offset_ns: uint32 (N,) or None: point time minus ``stamp_ns``.
        ring: uint16 (N,) or None: laser channel index.
        return_id: uint8 (N,) or None: 0 for the first or only return, 1 for the second return of a dual pair.
    """

    sensor: Name = Field(description="Sensor id from the site config")
    seq: int = Field(ge=0, description="Frame sequence number per sensor, increasing by one")
    received_ns: StampNs = Field(description="Host time when the frame was complete, Unix epoch ns")
    replay: bool = Field(False, description="True when the frame comes from a recording shifted to the present")
    clock: Clock = Field(Clock.HOST, description="Clock of stamp_ns: sensor (trusted PTP/GPS) or host")
    model: str = Field(max_length=32, description="Sensor model, e.g. qt128, xt32, qt64, kitti")
    points: NDArray = Field(description="float32 (N, 4): x, y, z [m], intensity")
    time_offset_ns: NDArray | None = Field(None, description="uint32 (N,): point time - stamp_ns [ns]")
    ring: NDArray | None = Field(None, description="uint16 (N,): laser channel")
    return_id: NDArray | None = Field(None, description="uint8 (N,): return index of dual-return pairs")

    @model_validator(mode="after")
    def _check_arrays(self) -> PointFrame:
        check_array(self.points, "points", np.float32, (None, 4), finite=True, max_rows=MAX_POINTS)
        n = self.points.shape[0]
        check_array(self.time_offset_ns, "time_offset_ns", np.uint32, (n,))
        check_array(self.ring, "ring", np.uint16, (n,))
        check_array(self.return_id, "return_id", np.uint8, (n,))
        return self


class DetectionFrame(Message):
    """The detector's boxes for one PointFrame, in the site frame.

    Arrays:
        boxes: float32 (M, 7): x, y, z (box centre), l, w, h [m], yaw [rad] in (-pi, pi].
        scores: float32 (M,): probabilities in [0, 1].
        features: float32 (M, D) or None: L2-normalised appearance embeddings.
        time_offset_ns: uint32 (M,) or None: when each box was seen (the sweep passing it) minus ``stamp_ns``.
    """

    sensor: Name = Field(description="Sensor whose frame was detected")
    seq: int = Field(ge=0, description="seq of the source PointFrame")
    detector: str = Field(max_length=64, description="Detector backend name")
    detector_version: str = Field("", max_length=64, description="Detector backend version or weights id")
    boxes: NDArray = Field(description="float32 (M, 7) boxes in the site frame")
    scores: NDArray = Field(description="float32 (M,) probabilities")
    features: NDArray | None = Field(None, description="float32 (M, D) L2-normalised embeddings")
    time_offset_ns: NDArray | None = Field(
        None, description="uint32 (M,): time each box was seen - stamp_ns [ns] (None: all at stamp_ns)"
    )
    received_ns: StampNs = Field(description="Host time when the source frame reached the detector")
    inference_ms: float = Field(ge=0.0, description="Detector run time for this frame, milliseconds")

    @model_validator(mode="after")
    def _check_arrays(self) -> DetectionFrame:
        check_array(self.boxes, "boxes", np.float32, (None, 7), finite=True, max_rows=MAX_BOXES)
        m = self.boxes.shape[0]
        check_array(self.scores, "scores", np.float32, (m,), finite=True)
        if m and ((self.scores < 0.0).any() or (self.scores > 1.0).any()):
            raise ValueError("scores: must be probabilities in [0, 1]")
        if m and (self.boxes[:, 3:6] < 0.0).any():
            raise ValueError("boxes: l, w, h must be non-negative")
        if self.features is not None:
            check_array(self.features, "features", np.float32, (m, None), finite=True)
            if self.features.shape[1] > MAX_FEATURE_DIM:
                raise ValueError(f"features: dimension {self.features.shape[1]} exceeds {MAX_FEATURE_DIM}")
        check_array(self.time_offset_ns, "time_offset_ns", np.uint32, (m,))
        return self

    def detections(self, box_times: bool = True) -> Detections:
        """The frame's boxes as a :class:`~shared.detections.Detections` (float32, as on the wire), with the
        per-box time offsets unless ``box_times`` is False."""
        offsets = self.time_offset_ns if box_times else None
        return Detections(self.boxes, self.scores, self.features, offsets_ns=offsets)


class TrackState(StrEnum):
    """Life-cycle state of a track. Consumers count only ``active`` tracks."""

    CANDIDATE = "candidate"
    ACTIVE = "active"
    LOST = "lost"


def _finite_tuple(values: tuple[float, ...], name: str) -> tuple[float, ...]:
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name}: contains NaN or infinite values")
    return values


class Track(BaseModel):
    """One person track in a TrackFrame."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    id: int = Field(ge=0, description="Track id, unique per site and never reused")
    state: TrackState = Field(description="candidate, active or lost")
    box: tuple[float, float, float, float, float, float, float] = Field(
        description="(x, y, z, l, w, h, yaw): site frame, z = box centre, metres and radians"
    )
    velocity_mps: tuple[float, float] = Field(description="(vx, vy) in the site frame, m/s")
    acceleration_mps2: tuple[float, float] = Field(description="(ax, ay) in the site frame, m/s^2")
    score: float = Field(ge=0.0, le=1.0, description="Smoothed track confidence")
    age_s: float = Field(ge=0.0, description="Time since the track was born, seconds")
    hits: int = Field(ge=0, description="Number of detections associated so far")
    since_update_s: float = Field(ge=0.0, description="Time since the last associated detection, seconds")
    sensors: list[str] = Field(default_factory=list, description="Sensors that saw it in the last update")

    @field_validator("box", "velocity_mps", "acceleration_mps2")
    @classmethod
    def _finite(cls, value: tuple[float, ...]) -> tuple[float, ...]:
        return _finite_tuple(value, "track vector")


class TrackFrame(Message):
    """All tracks of a site at one time."""

    seq: int = Field(0, ge=0, description="Output sequence number of the tracker instance")
    published_ns: StampNs = Field(0, description="Host time when the frame was published, Unix epoch ns")
    tracks: list[Track] = Field(default_factory=list, max_length=MAX_BOXES, description="Tracks, any state")


class Occupancy(Message):
    """Live occupancy of one zone."""

    zone: Name = Field(description="Zone id from the site config")
    count: int = Field(ge=0, description="Active tracks inside the zone")
    track_ids: list[int] = Field(default_factory=list, description="Ids of the tracks inside")
    limit: int | None = Field(None, ge=0, description="Configured occupancy limit, if any")


class EventKind(StrEnum):
    """Kinds of events published on ``spb/<site>/events/<kind>``."""

    ZONE_ENTER = "zone_enter"
    ZONE_EXIT = "zone_exit"
    LINE_CROSS = "line_cross"
    OCCUPANCY_LIMIT = "occupancy_limit"


class Event(Message):
    """A counting or zone event."""

    kind: EventKind = Field(description="Event kind")
    zone: Name | None = Field(None, description="Zone id for zone events")
    line: Name | None = Field(None, description="Line id for line_cross")
    track_id: int | None = Field(None, ge=0, description="Track that caused the event")
    direction: Literal["in", "out"] | None = Field(None, description="Crossing direction for line_cross")
    count: int | None = Field(None, ge=0, description="Occupancy at the time of an occupancy_limit event")
    dwell_s: float | None = Field(None, ge=0.0, description="Time spent in the zone, for zone_exit")
    detail: str = Field("", max_length=512, description="Human-readable detail")


class HealthStatus(StrEnum):
    """Overall state of a service instance."""

    OK = "ok"
    DEGRADED = "degraded"
    DOWN = "down"


class SensorHealth(BaseModel):
    """Per-sensor state reported by ingestors (and detector workers for the sensors they own)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    status: HealthStatus = Field(HealthStatus.OK, description="Sensor state")
    no_packets: bool = Field(False, description="No packets received recently")
    packet_loss: float = Field(0.0, ge=0.0, le=1.0, description="Fraction of packets lost recently")
    incomplete_frames: int = Field(0, ge=0, description="Frames closed with missing azimuth coverage")
    fault_codes: list[int] = Field(default_factory=list, description="Sensor functional-safety fault codes")
    lidar_state: int | None = Field(None, description="Sensor-reported operating state, if any")
    clock_offset_ms: float | None = Field(None, description="Sensor clock minus host clock, milliseconds")
    detail: str = Field("", max_length=512, description="Human-readable detail")


class Health(Message):
    """Health of one service instance, published every second."""

    service: Name = Field(description="Service name: ingestor, detector, tracker, counting, dashboard")
    instance: Name = Field(description="Instance id of the service")
    status: HealthStatus = Field(description="ok, degraded or down")
    rates: dict[str, float] = Field(default_factory=dict, description="Input/output rates, per second")
    drops: dict[str, int] = Field(default_factory=dict, description="Dropped inputs by reason, totals")
    latency_ms: dict[str, float] = Field(default_factory=dict, description="Latency figures, milliseconds")
    sensors: dict[str, SensorHealth] = Field(default_factory=dict, description="Per-sensor state")
    detail: str = Field("", max_length=1024, description="Human-readable detail")


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.__name__: cls for cls in (PointFrame, DetectionFrame, TrackFrame, Occupancy, Event, Health)
}
"""Every message type by its wire name (the ``type`` field of an encoded message)."""
