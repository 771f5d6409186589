"""Multi-sensor fusion ahead of the tracker: slots, a bounded reorder buffer, and cross-sensor duplicate merging.

Pure (numpy and scipy only). The service groups the detections of every sensor of a site into **slots** of one
output period (``period_ns``, aligned to the epoch): slot ``k`` holds frames with ``k * period_ns <= stamp_ns <
(k + 1) * period_ns``. A slot is released (fused, tracked, published) as soon as every expected sensor has delivered a
frame in that slot or a later one, or at the latest ``window_ns`` after a frame of a later slot arrived (the
bounded reorder window: stragglers get that long; nothing ever waits for a dead sensor). A frame for a slot that
was already released is **late**: counted and dropped, since the tracker cannot go back in time.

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


@dataclass
class _Slot:
    frames: dict[str, SensorFrame] = field(default_factory=dict)
    first_arrival_ns: int = 0


class SlotBuffer:
    """Bounded reorder buffer that groups frames into output slots (see the module docstring).

    Args:
        period_ns: slot length (the output period), ns.
        window_ns: how long stragglers of a slot are waited for once a later slot has begun to arrive, ns.
        max_slots: cap on buffered slots (the oldest is released early when exceeded).
    """

    def __init__(self, period_ns: int, window_ns: int, max_slots: int = 64) -> None:
        if period_ns <= 0:
            raise ValueError(f"period_ns must be > 0, got {period_ns}")
        if window_ns < 0:
            raise ValueError(f"window_ns must be >= 0, got {window_ns}")
        if max_slots < 1:
            raise ValueError(f"max_slots must be >= 1, got {max_slots}")
        self.period_ns = period_ns
        self.window_ns = window_ns
        self.max_slots = max_slots
        self._slots: dict[int, _Slot] = {}
        self.released_slot: int | None = None
        self.late = 0
        self.superseded = 0
        self._latest_slot_of: dict[str, int] = {}

    def slot_of(self, stamp_ns: int) -> int:
        """The slot index of a stamp."""
        return stamp_ns // self.period_ns

    def __len__(self) -> int:
        return len(self._slots)

    def push(self, frame: SensorFrame) -> bool:
        """Buffer a frame; False (and counted in ``late``) when its slot was already released.

        A second frame of the same sensor in one slot replaces the first (counted in ``superseded``).
        """
        k = self.slot_of(frame.stamp_ns)
        if self.released_slot is not None and k <= self.released_slot:
            self.late += 1
            return False
        slot = self._slots.get(k)
        if slot is None:
            slot = self._slots[k] = _Slot(first_arrival_ns=frame.received_ns)
        if frame.sensor in slot.frames:
            self.superseded += 1
        slot.frames[frame.sensor] = frame
        self._latest_slot_of[frame.sensor] = max(k, self._latest_slot_of.get(frame.sensor, k))
        return True

    def pop_ready(self, now_ns: int, expected: set[str]) -> list[list[SensorFrame]]:
        """Release every slot that is complete or whose reorder window has expired, oldest first."""
        out: list[list[SensorFrame]] = []
        while self._slots:
            k = min(self._slots)
            slot = self._slots[k]
            later = [s for kk, s in self._slots.items() if kk > k]
            complete = bool(expected) and all(self._latest_slot_of.get(s, -1) >= k for s in expected)
            window_over = bool(later) and now_ns - min(s.first_arrival_ns for s in later) >= self.window_ns
            # With no later slot yet: give up on missing sensors one period plus the window after the first frame.
            timed_out = now_ns - slot.first_arrival_ns >= self.period_ns + self.window_ns
            overflow = len(self._slots) > self.max_slots
            if not (complete or window_over or timed_out or overflow):
                break
            del self._slots[k]
            self.released_slot = k
            out.append(list(slot.frames.values()))
        return out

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
        if self.released_slot is None or slot > self.released_slot:
            self.released_slot = slot
        for k in [k for k in self._slots if k <= slot]:
            self.late += len(self._slots.pop(k).frames)
