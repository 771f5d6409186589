"""One replay time base shared by every replayed sensor of an ingest process.

A recording of several sensors must come out with the recording's relative timing: the frames of one scan
instant of two sensors carry stamps that differ exactly as their recorded stamps do. A :class:`ReplayClock`
gives that in two parts:

* **Pacing** (:meth:`ReplayClock.due_monotonic_ns`): every replayed file is released against one start time
  and one recorded origin (the earliest first record of the files registered with :meth:`add_recording`), so
  the sensors play side by side. ``speed`` 1 = recorded rate, k = k times faster, 0 = no pacing. A looped pass
  starts one recording span plus ``reanchor_gap_s`` after the previous pass started (or at once if the replay
  is already late): the gap a new pass's stamps keep after the previous pass is real time too, so the stamps
  never run ahead of the host clock, loop after loop.
* **Stamp offset** (:meth:`ReplayClock.offset_ns`): replayed sensor stamps are shifted by one constant per
  *epoch* (pass of a looped replay, recorded-time discontinuity within a pass). The first frame stamped in an
  epoch, by whichever sensor, fixes that epoch's offset (its first packet's host time minus its recorded
  sensor time); every other frame of the epoch, of every sensor, uses the same offset. Pacing that falls
  behind (CPU load, a slow consumer, flow control) never moves it. A new epoch's offset is raised if needed so
  that its stamps start after every stamp already handed out, so stamps never go backwards across a loop.

Pure Python (threading + time); safe to share between the threads of the sensors.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

Epoch = tuple[int, int]
"""(replay pass, recorded-time discontinuities seen within the pass)."""


class ReplayClock:
    """The shared replay time base (see the module docstring).

    Args:
        speed: replay speed factor (1 = recorded rate, k = k times faster, 0 = as fast as possible).
        reanchor_gap_s: a new epoch's first stamp comes at least this long after the latest stamp handed out, s.
        monotonic_ns: the monotonic clock used for pacing (tests may pass a fake).

    Raises:
        ValueError: a negative speed or gap.
    """

    def __init__(
        self,
        speed: float = 1.0,
        reanchor_gap_s: float = 0.1,
        monotonic_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        if speed < 0 or reanchor_gap_s < 0:
            raise ValueError(f"speed ({speed}) and reanchor_gap_s ({reanchor_gap_s}) must be >= 0")
        self.speed = float(speed)
        self._gap_ns = int(reanchor_gap_s * 1e9)
        self._mono = monotonic_ns
        self._lock = threading.Lock()
        self._origin_ns: int | None = None
        self._pass_start_ns: dict[int, int] = {}
        self._offsets: dict[Epoch, int] = {}
        self._max_stamp_ns: int | None = None
        self._max_recorded_ns: int | None = None
        self.anchors = 0
        """Epochs anchored so far (one per pass of a looped replay, plus recorded-time discontinuities)."""

    # ------------------------------------------------------------------ pacing
    def add_recording(self, first_recorded_ns: int) -> None:
        """Register a file's first record time before the replay starts (the pacing origin is the earliest)."""
        with self._lock:
            if self._origin_ns is None or first_recorded_ns < self._origin_ns:
                self._origin_ns = int(first_recorded_ns)

    def due_monotonic_ns(self, pass_index: int, recorded_ns: int) -> int | None:
        """Monotonic time at which a record of pass ``pass_index`` is due; None without pacing (speed 0).

        The first call of a pass starts that pass for every sensor; without a registered recording the first
        record seen becomes the origin.
        """
        due = self.due_many(pass_index, [recorded_ns])
        return None if due is None else due[0]

    def due_many(self, pass_index: int, recorded_ns: list[int]) -> list[int] | None:
        """:meth:`due_monotonic_ns` of several records of one pass at once (one lock for all); None at speed 0."""
        if self.speed <= 0 or not recorded_ns:
            return None if self.speed <= 0 else []
        with self._lock:
            if self._origin_ns is None:
                self._origin_ns = int(recorded_ns[0])
            origin = self._origin_ns
            start = self._pass_start_ns.get(pass_index)
            if start is None:
                start = self._mono()
                before = self._pass_start_ns.get(pass_index - 1)
                if before is not None and self._max_recorded_ns is not None:
                    span_ns = self._max_recorded_ns - origin + self._gap_ns
                    start = max(start, before + int(span_ns / self.speed))
                self._pass_start_ns[pass_index] = start
            latest = max(recorded_ns)
            if self._max_recorded_ns is None or latest > self._max_recorded_ns:
                self._max_recorded_ns = int(latest)
        speed = self.speed
        if speed == 1.0:  # integer arithmetic, as exact as the float one (recorded spans are far below 2**53 ns)
            shift = start - origin
            return [ts + shift if ts > origin else start for ts in recorded_ns]
        return [start + int(max(0, ts - origin) / speed) for ts in recorded_ns]

    # ------------------------------------------------------------------ stamps
    def offset_ns(self, epoch: Epoch, first_recv_ns: int, first_sensor_ns: int) -> int:
        """The stamp offset of ``epoch``, anchored now (host ``first_recv_ns`` minus sensor ``first_sensor_ns``)
        if this is the epoch's first frame; stamp = sensor time + offset."""
        with self._lock:
            offset = self._offsets.get(epoch)
            if offset is None:
                offset = int(first_recv_ns) - int(first_sensor_ns)
                if self._max_stamp_ns is not None:
                    offset = max(offset, self._max_stamp_ns + self._gap_ns - int(first_sensor_ns))
                self._offsets[epoch] = offset
                self.anchors += 1
            return offset

    def note_stamp(self, stamp_ns: int) -> None:
        """Record a stamp handed out (keeps later epochs after it)."""
        with self._lock:
            if self._max_stamp_ns is None or stamp_ns > self._max_stamp_ns:
                self._max_stamp_ns = int(stamp_ns)

    def offsets(self) -> dict[Epoch, int]:
        """A copy of the anchored offsets by epoch, ns."""
        with self._lock:
            return dict(self._offsets)
