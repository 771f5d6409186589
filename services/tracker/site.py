"""One site's tracking pipeline, pure: sensor frames in, TrackFrames and track counts out.

:class:`SiteTracker` is what the live tracker service (:mod:`services.tracker.service`) and every offline run
(``spbtrack eval scene --offline``, ``spbtrack validate``, the KITTI runner, the benchmarks) execute: the slot buffer
(:class:`~services.tracker.fusion.SlotBuffer`), the cross-sensor merge (:func:`~services.tracker.fusion.fuse`), the
tracker core (:meth:`Tracker.step`), the published ``Track`` messages and the track life cycle (births, deaths,
re-identifications). It imports no transport, codec or metrics library and reads no clock except
``time.perf_counter`` for its stage timings: the service adds the transport, checkpoints, metrics and health around
it, the offline path a loop over recorded frames.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt
from pydantic import ValidationError

from services.tracker.core import Tracker, TrackerConfig, TrackOutput
from services.tracker.fusion import Fused, SensorFrame, SlotBuffer, fuse
from services.tracker.output import track_message
from shared.config import SiteConfig
from shared.messages import Track, TrackFrame

FloatArray = npt.NDArray[np.float64]

#: Ids of tracks that left the output, remembered (for re-identification counts) up to this many.
GONE_CAP = 4096


class SiteOptions(Protocol):
    """The options a :class:`SiteTracker` reads (the tracker service config has them all)."""

    @property
    def tracker(self) -> TrackerConfig: ...
    @property
    def rate_hz(self) -> float: ...
    @property
    def reorder_window_ms(self) -> float: ...
    @property
    def merge_distance_m(self) -> float: ...
    @property
    def box_times(self) -> bool: ...
    @property
    def max_buffered_slots(self) -> int: ...
    @property
    def ego_xy_m(self) -> tuple[float, float] | None: ...
    @property
    def slot_phase(self) -> str: ...


@dataclass(frozen=True)
class SiteTrackerOptions:
    """:class:`SiteOptions` outside a service config (the defaults are the tracker service's)."""

    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    rate_hz: float = 10.0
    reorder_window_ms: float = 30.0
    merge_distance_m: float = 0.6
    box_times: bool = True
    max_buffered_slots: int = 64
    ego_xy_m: tuple[float, float] | None = None
    slot_phase: str = "sensors"


@dataclass
class SiteStep:
    """What one step of the site produced.

    Attributes:
        stamp_ns: the step's time.
        tracks: the tracks to publish (the tracker's live tracks the message contract accepts), in id order.
        counts: published tracks by state (``candidate``, ``active``, ``lost``).
        invalid: ``(track id, reason)`` of each track left out (e.g. a diverged filter state with NaN).
        fused: the merged detections (None for an idle step).
        births, deaths, reids: new ids, ids that left the output, ids back in the output after leaving it.
        fuse_s, step_s: time spent merging and tracking, seconds.
    """

    stamp_ns: int
    tracks: list[Track]
    counts: dict[str, int]
    invalid: list[tuple[int, str]] = field(default_factory=list)
    fused: Fused | None = None
    births: int = 0
    deaths: int = 0
    reids: int = 0
    fuse_s: float = 0.0
    step_s: float = 0.0


def ego_point(site: SiteConfig, ego_xy_m: tuple[float, float] | None) -> FloatArray:
    """The distance-decay reference: ``ego_xy_m``, else the centroid of the site's sensors, else the origin."""
    if ego_xy_m is not None:
        return np.asarray(ego_xy_m, dtype=np.float64)
    if site.sensors:
        return np.asarray(np.mean([s.pose.position_m[:2] for s in site.sensors], axis=0), dtype=np.float64)
    return np.zeros(2)


class SiteTracker:
    """The tracking pipeline of one site (see the module docstring).

    Args:
        site: the site config (its id, and its sensors' positions for the default ego point), or just a site id.
        options: slot rate, reorder window, merge distance, box times, buffer cap, ego point and tracker options.
            With a bare site id and no ``options.ego_xy_m`` the tracker core's own ``ego_xy_m`` is used.
    """

    def __init__(self, site: SiteConfig | str, options: SiteOptions) -> None:
        self.site_id = site if isinstance(site, str) else site.site
        self.options = options
        self.period_ns = round(1e9 / options.rate_hz)
        self.buffer = SlotBuffer(
            self.period_ns, int(options.reorder_window_ms * 1e6), options.max_buffered_slots, options.slot_phase
        )
        self.tracker = Tracker(options.tracker)
        self.ego_xy_m: FloatArray | None = (
            ego_point(site, options.ego_xy_m)
            if not isinstance(site, str)
            else (None if options.ego_xy_m is None else np.asarray(options.ego_xy_m, dtype=np.float64))
        )
        self.seq = 0
        """Sequence number of the last TrackFrame built."""
        self.track_sensors: dict[int, list[str]] = {}
        """Per published track, the sensors that saw it in its last update."""
        self.max_id_seen = 0
        self.prev_ids: set[int] = set()
        self.births = 0
        self.deaths = 0
        self.reids = 0
        self._gone: dict[int, int] = {}

    # ------------------------------------------------------------------------------------------------ input
    def push(self, frame: SensorFrame) -> str | None:
        """Buffer a frame; None when accepted, else why not: ``late`` (its slot was released) or ``superseded``
        (accepted, replacing the same sensor's earlier frame of that slot)."""
        superseded = self.buffer.superseded
        if not self.buffer.push(frame):
            return "late"
        return "superseded" if self.buffer.superseded != superseded else None

    def pop_ready(self, now_ns: int, expected: set[str]) -> list[list[SensorFrame]]:
        """The slots ready at ``now_ns`` (complete for the ``expected`` sensors, or waited for long enough)."""
        return self.buffer.pop_ready(now_ns, expected)

    def release_through(self, slot: int) -> int:
        """Declare every slot up to ``slot`` done; returns how many buffered frames that dropped."""
        before = self.buffer.late
        self.buffer.mark_released(slot)
        return self.buffer.late - before

    # ------------------------------------------------------------------------------------------------ steps
    def step(self, frames: Sequence[SensorFrame]) -> SiteStep:
        """Fuse one slot's frames and track them.

        Raises:
            StaleFrameError: the slot is older than the tracker's time (nothing changed).
            ValueError: malformed detections (nothing changed).
        """
        t0 = time.perf_counter()
        velocity_at = self.tracker.velocity_near if self.options.box_times else None
        fused = fuse(list(frames), self.options.merge_distance_m, velocity_at)
        t1 = time.perf_counter()
        outputs = self.tracker.step(fused.stamp_ns, fused.detections, self.ego_xy_m)
        t2 = time.perf_counter()
        out = self._finish(fused.stamp_ns, outputs, fused.sensors)
        out.fused, out.fuse_s, out.step_s = fused, t1 - t0, t2 - t1
        return out

    def idle(self, stamp_ns: int) -> SiteStep:
        """An empty step at ``stamp_ns`` (no input): tracks coast and age out; the slots up to it are released
        (see :meth:`release_through` for what that drops: call it first to count them)."""
        self.release_through(self.buffer.slot_of(stamp_ns))
        outputs = self.tracker.step(stamp_ns, None, self.ego_xy_m)
        return self._finish(stamp_ns, outputs, [])

    def frame(self, step: SiteStep, published_ns: int) -> TrackFrame:
        """The next TrackFrame (``seq`` + 1) of a step."""
        self.seq += 1
        return TrackFrame(
            site=self.site_id, stamp_ns=step.stamp_ns, seq=self.seq, published_ns=published_ns, tracks=step.tracks
        )

    def _finish(self, stamp_ns: int, outputs: list[TrackOutput], fused_sensors: list[list[str]]) -> SiteStep:
        tracks: list[Track] = []
        invalid: list[tuple[int, str]] = []
        ids: set[int] = set()
        counts = {"candidate": 0, "active": 0, "lost": 0}
        for o in outputs:
            ids.add(o.id)
            if o.detection_index is not None and o.detection_index < len(fused_sensors):
                self.track_sensors[o.id] = fused_sensors[o.detection_index]
            sensors = self.track_sensors.get(o.id, []) if o.detection_index is not None else []
            try:
                track = track_message(o, sensors)
            except ValidationError as exc:  # e.g. a diverged filter state: never publish NaN
                invalid.append((o.id, str(exc.errors()[0].get("msg"))))
                continue
            counts[o.state] += 1
            tracks.append(track)
        births, deaths, reids = self._life_cycle(ids, stamp_ns)
        return SiteStep(stamp_ns, tracks, counts, invalid, births=births, deaths=deaths, reids=reids)

    def _life_cycle(self, ids: set[int], stamp_ns: int) -> tuple[int, int, int]:
        new = [i for i in ids if i > self.max_id_seen]
        back = [i for i in ids if i not in self.prev_ids and i in self._gone]
        left = self.prev_ids - ids
        if new:
            self.max_id_seen = max(new)
        for i in back:
            del self._gone[i]
        for i in left:
            self._gone[i] = stamp_ns
        if len(self._gone) > GONE_CAP:
            for i in sorted(self._gone, key=self._gone.__getitem__)[: len(self._gone) - GONE_CAP]:
                del self._gone[i]
                self.track_sensors.pop(i, None)
        self.prev_ids = ids
        self.births += len(new)
        self.deaths += len(left)
        self.reids += len(back)
        return len(new), len(left), len(back)

    # ------------------------------------------------------------------------------------------------ state
    def state(self) -> tuple[dict[str, Any], dict[str, Any]]:
        """``(tracker state, site state)`` for a checkpoint: the tracker core's state dict, and the output seq,
        the sensors of each track and the highest id published."""
        site = {
            "seq": self.seq,
            "track_sensors": {str(k): v for k, v in self.track_sensors.items()},
            "max_id_seen": self.max_id_seen,
        }
        return self.tracker.state_dict(), site

    def restore(self, tracker: Tracker, seq: int, track_sensors: dict[int, list[str]], max_id_seen: int) -> None:
        """Take over a restored state (the slots up to the tracker's time are released)."""
        self.tracker, self.seq, self.track_sensors, self.max_id_seen = tracker, seq, track_sensors, max_id_seen
        self.prev_ids = set(track_sensors)
        if tracker.stamp_ns is not None:
            self.release_through(self.buffer.slot_of(tracker.stamp_ns))
