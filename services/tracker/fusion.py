"""Multi-sensor fusion ahead of the tracker: slots, a bounded reorder buffer, and cross-sensor duplicate merging.

Pure (numpy and scipy only). The service groups the detections of every sensor of a site into **slots** of one
output period (``period_ns``): slot ``k`` holds frames with ``k * period_ns + phase_ns <= stamp_ns < (k + 1) *
period_ns + phase_ns``. A slot is released (fused, tracked, published) as soon as every expected sensor has delivered
a frame in that slot or a later one, or at the latest ``window_ns`` after a frame of a later slot arrived (the
bounded reorder window: stragglers get that long; nothing ever waits for a dead sensor). A frame older than the end
of the last released slot is **late**: counted and dropped, since the tracker cannot go back in time.

**Slot phase.** Each sensor sweeps with its own phase (its scan start modulo the period): phase-locked sensors share
one, unsynchronised sensors or groups spread over the period. With the boundaries at the multiples of the period
(``phase="epoch"``) a boundary can fall between the scans of one instant (sensors at 99 and 15 ms of a 100 ms
period: each slot then holds one sensor's scan and the other's of 84 ms later, and waits for the later one; a
sensor that skips a scan leaves the other's frame waiting a whole period), or right on phase-locked sensors, whose
stamp jitter then splits one instant over two slots. With ``phase="sensors"`` (the default) the boundary follows the
expected sensors' phases: it sits in the middle of the largest gap between them on the circle of the period, so a
slot holds the scans of one instant and is complete once the last of them is in. It moves only when the current
boundary spreads the phases more than :data:`REPHASE_MARGIN` of a period beyond the best one or lies within
:data:`REPHASE_EDGE` of a period of a sensor's phase, and at most once every :data:`REPHASE_MIN_SLOTS` released
slots; buffered frames are re-slotted when it moves, and what was released stays released (the late cut-off is a
time, not a slot number).

Boxes of the same person seen by two overlapping sensors are merged by BEV centre distance (at most one box per
sensor in each fused detection, so two people close together seen by one sensor stay two), so the tracker sees one
detection per person and keeps one identity across the overlap.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.optimize import linear_sum_assignment

from shared.detections import Detections

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class SensorFrame:
    """One sensor's detections, as received.

    Attributes:
        sensor: sensor id.
        seq: the source frame's sequence number.
        stamp_ns: scan time of the source frame.
        received_ns: host time the tracker received it.
        detections: the frame's boxes (site frame), scores, optional features and optional ``offsets_ns`` (time
            each box was seen minus ``stamp_ns``; None: all at ``stamp_ns``).
    """

    sensor: str
    seq: int
    stamp_ns: int
    received_ns: int
    detections: Detections


@dataclass
class Fused:
    """The merged detections of one slot.

    Attributes:
        stamp_ns: time of the fused step (the newest frame's stamp).
        detections: float64 boxes (K, 7) and scores (K,); features (K, D) L2-normalised, or None when any frame
            of the slot lacks them; ``sensors``, per fused detection the sensors that saw it; ``times_ns`` (K,), the
            time each was seen (a merged one: the score-weighted mean of its boxes' times, which is where a walker
            at constant velocity is at the score-weighted centre).
        frames: the frames that went in.
        merged: number of boxes absorbed into another sensor's box.
    """

    stamp_ns: int
    detections: Detections
    frames: list[SensorFrame] = field(default_factory=list)
    merged: int = 0

    @property
    def sensors(self) -> list[list[str]]:
        """Per fused detection, the sensors that saw it."""
        return [list(s) for s in self.detections.sensors or ()]

    @property
    def boxes(self) -> npt.NDArray[np.floating[Any]]:
        """(K, 7) float64 merged boxes (``detections.boxes``)."""
        return self.detections.boxes

    @property
    def scores(self) -> npt.NDArray[np.floating[Any]]:
        """(K,) float64 scores (``detections.scores``)."""
        return self.detections.scores

    @property
    def features(self) -> npt.NDArray[np.floating[Any]] | None:
        """(K, D) unit features or None (``detections.features``)."""
        return self.detections.features

    @property
    def times_ns(self) -> npt.NDArray[np.int64]:
        """(K,) int64 time each fused detection was seen (``detections.times_ns``)."""
        assert self.detections.times_ns is not None
        return self.detections.times_ns


def fuse(
    frames: list[SensorFrame],
    merge_distance_m: float,
    velocity_at: Callable[[FloatArray], FloatArray] | None = None,
) -> Fused:
    """Merge the frames of one slot into one set of detections.

    Frames are taken in sensor-id order. For each sensor's boxes, a minimum-cost assignment (BEV centre distance)
    against the fused set so far pairs each box with at most one fused detection not yet holding a box of that
    sensor, within ``merge_distance_m``; paired boxes merge (score-weighted centre and time, size and yaw of the more
    confident box, the larger score), the rest are appended.

    With ``velocity_at`` (points (K, 2) -> velocities (K, 2), m/s; e.g. :meth:`Tracker.velocity_near`), the distance
    test compares boxes moved to the slot's stamp by that velocity, so two sensors that saw one walker at different
    moments of their sweeps (box times) still pair up; the merged box itself keeps the score-weighted centre and time.

    Raises:
        ValueError: when ``merge_distance_m`` is negative.
    """
    if merge_distance_m < 0:
        raise ValueError(f"merge_distance_m must be >= 0, got {merge_distance_m}")
    frames = sorted(frames, key=lambda f: (f.sensor, f.stamp_ns))
    stamp = max((f.stamp_ns for f in frames), default=0)
    dims = {f.detections.feature_dim for f in frames}
    use_features = bool(frames) and None not in dims and len(dims) == 1
    dim = int(dims.pop() or 0) if use_features else 0
    # The velocity is asked for once per slot: it is pointwise (the nearest track of each point).
    points = [np.asarray(f.detections.boxes, dtype=np.float64) for f in frames]
    counts = [b.shape[0] for b in points]
    total = sum(counts)
    vel: list[FloatArray | None] = [None] * len(frames)
    if velocity_at is not None and total:
        v_all = np.asarray(velocity_at(np.concatenate([b[:, :2] for b in points])), dtype=np.float64).reshape(-1, 2)
        vel = [part for part in np.split(v_all, np.cumsum(counts)[:-1])]
    # The fused set so far is the first n rows of buffers sized for every box of the slot. The values merged by
    # the same score-weighted mean share one table: box centre (x, y, z), position moved to the slot stamp (for the
    # distance test only) and time seen.
    boxes = np.empty((total, 7))
    mean = np.empty((total, 6))
    scores = np.empty(total)
    feats = np.empty((total, dim))
    sensor_index = {name: i for i, name in enumerate(sorted({f.sensor for f in frames}))}
    seen_by = np.zeros((total, len(sensor_index)), dtype=bool)  # fused detection x sensor
    sensors: list[list[str]] = []
    n = 0
    merged = 0
    for f, b, v in zip(frames, points, vel, strict=True):
        det = f.detections
        si = sensor_index[f.sensor]
        s = np.asarray(det.scores, dtype=np.float64)
        fe = np.asarray(det.features, dtype=np.float64) if use_features and det.features is not None else None
        fe = fe if fe is not None else np.zeros((b.shape[0], dim))
        tb = np.full(b.shape[0], float(f.stamp_ns))
        if det.offsets_ns is not None:
            tb += np.asarray(det.offsets_ns, dtype=np.float64)
        taken = np.zeros(b.shape[0], dtype=bool)
        inc = np.empty((b.shape[0], 6))
        inc[:, :3] = b[:, :3]
        inc[:, 3:5] = b[:, :2]
        inc[:, 5] = tb
        if v is not None and b.shape[0]:
            inc[:, 3:5] -= v * ((tb - stamp) * 1e-9)[:, None]
        if n and b.shape[0] and merge_distance_m > 0:
            d = np.hypot(mean[:n, None, 3] - inc[None, :, 3], mean[:n, None, 4] - inc[None, :, 4])
            d[seen_by[:n, si], :] = np.inf
            big = 1e6
            cost = np.where(d <= merge_distance_m, d, big)
            rows, cols = linear_sum_assignment(cost)
            ok = cost[rows, cols] < big
            r, c = rows[ok], cols[ok]
            if r.size:
                # Every fused detection takes at most one box of this sensor and every box goes to at most one
                # detection, so the pairs merge independently, all at once (each formula as for one pair; the
                # comparisons written as Python's max() of two floats).
                s_r, s_c = scores[r], s[c]
                w0 = np.where(s_r < 1e-6, 1e-6, s_r)[:, None]
                w1 = np.where(s_c < 1e-6, 1e-6, s_c)[:, None]
                better = s_c > s_r
                boxes[r[better], 3:] = b[c[better], 3:]
                mean[r] = (mean[r] * w0 + inc[c] * w1) / (w0 + w1)
                scores[r] = np.where(better, s_c, s_r)
                if use_features:
                    mix = feats[r] * w0 + fe[c] * w1
                    # The norm as np.linalg.norm of one vector computes it (sqrt of its dot product).
                    norm = np.array([math.sqrt(row.dot(row)) for row in mix]).reshape(-1, 1)
                    feats[r] = mix / np.where(norm < 1e-12, 1e-12, norm)
                # Frames come in sensor order and a detection holding this sensor is never paired with it, so
                # appending keeps each list sorted and free of repeats.
                for i in r.tolist():
                    sensors[i] = [*sensors[i], f.sensor]
                seen_by[r, si] = True
                taken[c] = True
                merged += int(r.size)
        keep = ~taken
        m = int(keep.sum())
        boxes[n : n + m] = b[keep]
        mean[n : n + m] = inc[keep]
        scores[n : n + m] = s[keep]
        if use_features:
            fk = fe[keep]
            feats[n : n + m] = fk / np.maximum(np.linalg.norm(fk, axis=1, keepdims=True), 1e-12)
        seen_by[n : n + m, si] = True
        sensors.extend([[f.sensor] for _ in range(m)])
        n += m
    boxes, scores, feats = boxes[:n], scores[:n], feats[:n]
    boxes[:, :3] = mean[:n, :3]
    times = mean[:n, 5]
    fused = Detections(
        boxes,
        scores,
        feats if use_features else None,
        times_ns=np.rint(times).astype(np.int64),
        sensors=tuple(tuple(ss) for ss in sensors),
    )
    return Fused(stamp_ns=stamp, detections=fused, frames=frames, merged=merged)


REPHASE_MARGIN = 0.2
"""The slot boundary moves when the phases of the expected sensors spread over more than the best boundary's spread
plus this fraction of a period (hysteresis: stamp jitter never moves it back and forth)."""
REPHASE_EDGE = 0.1
"""The boundary also moves when an expected sensor's phase is closer to it than this fraction of a period (its stamp
jitter would split its frames over two slots) and the best boundary is further from every phase."""
REPHASE_MIN_SLOTS = 20
"""Slots released between two moves of the boundary at least (a sensor at another rate than the slots must not
move it at every frame)."""


@dataclass
class _Slot:
    frames: dict[str, SensorFrame] = field(default_factory=dict)
    first_arrival_ns: int = 0


def best_phase_ns(phases_ns: list[int], period_ns: int) -> tuple[int, int]:
    """The slot boundary (in ``[0, period_ns)``) in the middle of the largest gap between ``phases_ns`` on the circle
    of the period, and the spread of the phases within one slot with it (``period_ns`` minus that gap); (0, 0)
    without phases."""
    ps = sorted(p % period_ns for p in phases_ns)
    if not ps:
        return 0, 0
    gaps = [(ps[(i + 1) % len(ps)] - ps[i]) % period_ns for i in range(len(ps))]
    if len(ps) == 1 or max(gaps) == 0:
        gaps = [period_ns, *gaps[1:]]  # every phase equal: the whole circle is the gap
    i = max(range(len(ps)), key=gaps.__getitem__)
    return (ps[i] + gaps[i] // 2) % period_ns, period_ns - gaps[i]


def phase_spread_ns(phases_ns: list[int], boundary_ns: int, period_ns: int) -> tuple[int, int]:
    """How far apart ``phases_ns`` are within one slot whose boundary is at ``boundary_ns``, and how close the
    nearest of them is to the boundary, ns."""
    rel = [(p - boundary_ns) % period_ns for p in phases_ns]
    if not rel:
        return 0, period_ns
    return max(rel) - min(rel), min(min(rel), period_ns - max(rel))


class SlotBuffer:
    """Bounded reorder buffer that groups frames into output slots (see the module docstring).

    Args:
        period_ns: slot length (the output period), ns.
        window_ns: how long stragglers of a slot are waited for once a later slot has begun to arrive, ns.
        max_slots: cap on buffered slots (the oldest is released early when exceeded).
        phase: ``sensors``: the slot boundary follows the expected sensors' phases; ``epoch``: it stays at the
            multiples of the period.

    Raises:
        ValueError: a period, window or cap out of range, or an unknown phase mode.
    """

    def __init__(self, period_ns: int, window_ns: int, max_slots: int = 64, phase: str = "sensors") -> None:
        if period_ns <= 0:
            raise ValueError(f"period_ns must be > 0, got {period_ns}")
        if window_ns < 0:
            raise ValueError(f"window_ns must be >= 0, got {window_ns}")
        if max_slots < 1:
            raise ValueError(f"max_slots must be >= 1, got {max_slots}")
        if phase not in ("sensors", "epoch"):
            raise ValueError(f"phase must be 'sensors' or 'epoch', got {phase!r}")
        self.period_ns = period_ns
        self.window_ns = window_ns
        self.max_slots = max_slots
        self.follow_phase = phase == "sensors"
        self.phase_ns = 0
        """Where the slot boundaries sit after the multiples of the period, ns."""
        self.rephased = 0
        """Times the boundary moved."""
        self.released_until_ns: int | None = None
        """Frames stamped before this time are late: the end of the last released slot, ns."""
        self.late = 0
        self.superseded = 0
        self._slots: dict[int, _Slot] = {}
        self._latest_stamp_of: dict[str, int] = {}
        self._released_count = 0
        self._rephase_after = 0

    @property
    def released_slot(self) -> int | None:
        """The slot (at the current phase) holding the last released instant; None before any release."""
        return None if self.released_until_ns is None else self.slot_of(self.released_until_ns - 1)

    def slot_of(self, stamp_ns: int) -> int:
        """The slot index of a stamp."""
        return (stamp_ns - self.phase_ns) // self.period_ns

    def slot_end_ns(self, slot: int) -> int:
        """The first instant after ``slot``, ns."""
        return (slot + 1) * self.period_ns + self.phase_ns

    def __len__(self) -> int:
        return len(self._slots)

    def push(self, frame: SensorFrame) -> bool:
        """Buffer a frame; False (and counted in ``late``) when it is older than the end of the last released slot.

        A second frame of the same sensor in one slot replaces the first (counted in ``superseded``).
        """
        if self.released_until_ns is not None and frame.stamp_ns < self.released_until_ns:
            self.late += 1
            return False
        self._insert(frame)
        latest = self._latest_stamp_of.get(frame.sensor)
        if latest is None or frame.stamp_ns > latest:
            self._latest_stamp_of[frame.sensor] = frame.stamp_ns
        return True

    def _insert(self, frame: SensorFrame) -> None:
        k = self.slot_of(frame.stamp_ns)
        slot = self._slots.get(k)
        if slot is None:
            slot = self._slots[k] = _Slot(first_arrival_ns=frame.received_ns)
        if frame.sensor in slot.frames:
            self.superseded += 1
        slot.frames[frame.sensor] = frame

    def _follow_phase(self, expected: set[str]) -> None:
        """Move the boundary into the largest gap of the expected sensors' phases when it is far from the best one;
        the buffered frames are re-slotted in arrival order, so each slot's first arrival is its first frame's and,
        as in :meth:`push`, a sensor's later frame replaces an earlier one that now shares its slot."""
        if not self.follow_phase or self._released_count < self._rephase_after:
            return
        phases = [self._latest_stamp_of[s] % self.period_ns for s in expected if s in self._latest_stamp_of]
        if not phases:
            return
        best, best_spread = best_phase_ns(phases, self.period_ns)
        spread, clearance = phase_spread_ns(phases, self.phase_ns, self.period_ns)
        edge = REPHASE_EDGE * self.period_ns
        wide = spread > best_spread + REPHASE_MARGIN * self.period_ns
        on_edge = clearance < edge < (self.period_ns - best_spread) / 2
        if not (wide or on_edge):
            return
        self.phase_ns = best
        self.rephased += 1
        self._rephase_after = self._released_count + REPHASE_MIN_SLOTS
        frames = sorted((f for slot in self._slots.values() for f in slot.frames.values()), key=lambda f: f.received_ns)
        self._slots = {}
        for f in frames:
            self._insert(f)

    def pop_ready(self, now_ns: int, expected: set[str]) -> list[list[SensorFrame]]:
        """Release every slot that is complete or whose reorder window has expired, oldest first."""
        self._follow_phase(expected)
        out: list[list[SensorFrame]] = []
        while self._slots:
            k = min(self._slots)
            slot = self._slots[k]
            later = [s for kk, s in self._slots.items() if kk > k]
            start = self.slot_end_ns(k) - self.period_ns
            complete = bool(expected) and all(self._latest_stamp_of.get(s, start - 1) >= start for s in expected)
            window_over = bool(later) and now_ns - min(s.first_arrival_ns for s in later) >= self.window_ns
            # With no later slot yet: give up on missing sensors one period plus the window after the first frame.
            timed_out = now_ns - slot.first_arrival_ns >= self.period_ns + self.window_ns
            overflow = len(self._slots) > self.max_slots
            if not (complete or window_over or timed_out or overflow):
                break
            del self._slots[k]
            self._release(self.slot_end_ns(k))
            out.append(list(slot.frames.values()))
        return out

    def _release(self, end_ns: int) -> None:
        if self.released_until_ns is None or end_ns > self.released_until_ns:
            self.released_until_ns = end_ns
        self._released_count += 1

    def next_deadline_ns(self) -> int | None:
        """The earliest time at which :meth:`pop_ready` may release a slot without new input."""
        if not self._slots:
            return None
        k = min(self._slots)
        slot = self._slots[k]
        deadlines = [slot.first_arrival_ns + self.period_ns + self.window_ns]
        later = [s.first_arrival_ns for kk, s in self._slots.items() if kk > k]
        if later:
            deadlines.append(min(later) + self.window_ns)
        return min(deadlines)

    def mark_released(self, slot: int) -> None:
        """Declare every slot up to ``slot`` done (an idle step or a restored checkpoint); their frames are late."""
        self._release(self.slot_end_ns(slot))
        for k in [k for k in self._slots if k <= slot]:
            self.late += len(self._slots.pop(k).frames)
