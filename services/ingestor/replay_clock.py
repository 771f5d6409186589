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

A clock is private to its process. Ingest processes that replay the sensors of one site side by side share one
**time base** (:class:`TimeBase`: a start time on the host's real-time clock, the recorded origin of the whole
site and the recorded span): pass ``k`` then starts at ``start + k * (span + gap) / speed`` in every process, so the
processes play the same recorded instant at the same moment and wrap together, and the stamps of one recorded
instant agree across them (each epoch's offset is anchored on a datagram's due time, which the time base fixes).
A process that starts (or restarts) after the time base's start joins the pass under way: the records due more
than :data:`JOIN_TOLERANCE_NS` before it started are skipped (:meth:`ReplayClock.joined_ns`), not sent late.

Pure Python (threading + time); safe to share between the threads of the sensors.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

Epoch = tuple[int, int]
"""(replay pass, recorded-time discontinuities seen within the pass)."""

JOIN_TOLERANCE_NS = 100_000_000
"""A process whose first record is due at most this long before it starts plays the pass from there (the records
come out late, in a burst); one further behind skips what fell due before it started."""


@dataclass(frozen=True)
class TimeBase:
    """A replay time base shared by ingest processes (see the module docstring).

    Attributes:
        start_unix_ns: host real time at which pass 0 plays the record at ``origin_ns``, ns since the epoch.
        origin_ns: recorded time of the site's earliest first record (over every process's files), ns.
        span_ns: recorded time from ``origin_ns`` to the latest record of the files (a pass's length at speed 1
            before the re-anchor gap), ns; processes whose files end together loop together.
        loop: the recordings are replayed in a loop (a process starting late joins the current pass); without,
            there is one pass, and a process starting after it has ended plays nothing.
    """

    start_unix_ns: int
    origin_ns: int
    span_ns: int
    loop: bool = True


class ReplayClock:
    """The shared replay time base (see the module docstring).

    Args:
        speed: replay speed factor (1 = recorded rate, k = k times faster, 0 = as fast as possible).
        reanchor_gap_s: a new epoch's first stamp comes at least this long after the latest stamp handed out, s.
        monotonic_ns: the monotonic clock used for pacing (tests may pass a fake).
        base: a time base shared with other processes (ignored at speed 0); None: this clock's own, started by
            the first record asked for.
        wall_ns: the real-time clock ``base`` is given on (tests may pass a fake).

    Raises:
        ValueError: a negative speed or gap, or a base with a negative span.
    """

    def __init__(
        self,
        speed: float = 1.0,
        reanchor_gap_s: float = 0.1,
        monotonic_ns: Callable[[], int] = time.monotonic_ns,
        base: TimeBase | None = None,
        wall_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        if speed < 0 or reanchor_gap_s < 0:
            raise ValueError(f"speed ({speed}) and reanchor_gap_s ({reanchor_gap_s}) must be >= 0")
        if base is not None and base.span_ns < 0:
            raise ValueError(f"the time base's span must be >= 0, got {base.span_ns} ns")
        self.speed = float(speed)
        self._gap_ns = int(reanchor_gap_s * 1e9)
        self._mono = monotonic_ns
        self._wall = wall_ns
        self._lock = threading.Lock()
        self._origin_ns: int | None = None
        self.base = base if speed > 0 else None
        """The shared time base, if any."""
        self._base_mono_ns = 0
        self._period_ns = 1
        self._grid_shift: int | None = None  # grid pass of this clock's pass 0, fixed by the first record asked for
        self._join: tuple[int, int] | None = None  # (pass, monotonic start of this process) when joined mid-pass
        self.joined_late = False
        """This process started after its first pass had begun and skips what fell due before (see the module
        docstring)."""
        if self.base is not None:
            self._origin_ns = self.base.origin_ns
            self._base_mono_ns = self.base.start_unix_ns - self.wall_minus_monotonic_ns()
            self._period_ns = max(1, int((self.base.span_ns + self._gap_ns) / self.speed))
        self._pass_start_ns: dict[int, int] = {}
        self._offsets: dict[Epoch, int] = {}
        self._max_stamp_ns: int | None = None
        self._max_recorded_ns: int | None = None
        self.anchors = 0
        """Epochs anchored so far (one per pass of a looped replay, plus recorded-time discontinuities)."""

    # ------------------------------------------------------------------ pacing
    def add_recording(self, first_recorded_ns: int) -> None:
        """Register a file's first record time before the replay starts (the pacing origin is the earliest; a
        shared time base keeps its own origin)."""
        with self._lock:
            if self.base is None and (self._origin_ns is None or first_recorded_ns < self._origin_ns):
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
            if start is None and self.base is not None:
                start = self._pass_start_on_base(pass_index)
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

    def monotonic_ns(self) -> int:
        """This clock's monotonic time now, ns (what its due times are on)."""
        return self._mono()

    def wall_ns(self) -> int:
        """The host's real time now on this clock's real-time clock, ns since the epoch (tests may pass a fake)."""
        return self._wall()

    def wall_minus_monotonic_ns(self) -> int:
        """The host's real time minus this clock's monotonic time now, ns (turns a due time into a host time)."""
        return self._wall() - self._mono()

    def _pass_start_on_base(self, pass_index: int) -> int:
        """Monotonic start of ``pass_index`` on the shared base (under the lock); the first call places this
        process's passes on the base's grid: the pass under way now, or pass 0 if the base has not started."""
        assert self.base is not None
        if self._grid_shift is None:
            now = self._mono()
            behind = now - self._base_mono_ns
            grid = behind // self._period_ns if behind > 0 and self.base.loop else 0
            self._grid_shift = int(grid) - pass_index
            if behind - grid * self._period_ns > JOIN_TOLERANCE_NS:
                self._join = (pass_index, now)
                self.joined_late = True
        start = self._base_mono_ns + (pass_index + self._grid_shift) * self._period_ns
        self._pass_start_ns[pass_index] = start
        return start

    def joined_ns(self, pass_index: int) -> int | None:
        """Monotonic time before which the records of ``pass_index`` are skipped: the moment this process joined
        the shared time base mid-pass, for the pass it joined; None for every other pass and without a base."""
        with self._lock:
            if self._join is not None and self._join[0] == pass_index:
                return self._join[1]
            return None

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
