"""Time sanity at a service's input seam: a message's stamp against the host clock that received it.

A stamp far from the receive time (a sensor clock that jumped, PTP lost, a replay tool stamping the wrong day, a
forged frame) must never move a site's clock: the tracker would publish at that time and drop every later real
input as late, and counting would take it for a new day. Every service therefore checks each input with a
:class:`StampGuard` before the stamp can touch any state:

* ``-ahead_s <= received - stamp <= behind_s``: a stamp at most ``ahead_s`` ahead of the host clock and at most
  ``behind_s`` old when it arrives. Outside that window the message is refused with reason ``clock``; the caller
  counts the drop, and the guard logs it once per source per ``log_period_s`` (a flood of bad stamps is one log
  line a minute, with the count).
* A source whose offset (receive time minus stamp) moves by more than ``jump_s`` between two accepted messages has
  *jumped*; a source that was refused or jumped within ``degraded_hold_s`` is reported by :meth:`degraded` so the
  service can show it degraded in its health.

The guard is pure (no transport, no metrics) and thread-safe: the receive path calls :meth:`check`, the health
thread calls :meth:`degraded`.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

log = logging.getLogger(__name__)

_NS = 1_000_000_000


@dataclass(frozen=True)
class StampWindow:
    """Accepted stamps relative to the host receive time.

    Attributes:
        ahead_s: how far a stamp may be ahead of the receive time, seconds (clock skew plus transport jitter).
        behind_s: how old a stamp may be at receipt, seconds (queueing, slow stages, a replay's no-skip mode).
        jump_s: a change of a source's offset larger than this between two accepted messages is a clock jump.
        degraded_hold_s: a source stays degraded this long after its last refusal or jump, seconds.
        log_period_s: at most one log line per source and period, seconds.
    """

    ahead_s: float = 2.0
    behind_s: float = 30.0
    jump_s: float = 1.0
    degraded_hold_s: float = 60.0
    log_period_s: float = 60.0

    def __post_init__(self) -> None:
        for name in ("ahead_s", "behind_s", "jump_s", "degraded_hold_s", "log_period_s"):
            value = getattr(self, name)
            if not (value >= 0.0 and value < float("inf")):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")


@dataclass
class _Source:
    offset_ns: int | None = None
    refused: int = 0
    jumps: int = 0
    last_bad_ns: int | None = None
    last_reason: str = ""
    last_log_ns: int | None = None
    unlogged: int = 0


class StampGuard:
    """Checks message stamps against receive times, per source (a sensor, a site's tracker, ...).

    Args:
        window: the accepted window and the jump threshold.
        what: what the stamps belong to, for log lines ("DetectionFrame", "TrackFrame").
    """

    def __init__(self, window: StampWindow | None = None, what: str = "message") -> None:
        self.window = window or StampWindow()
        self.what = what
        self._sources: dict[str, _Source] = {}
        self._lock = threading.Lock()

    def check(self, source: str, stamp_ns: int, received_ns: int) -> bool:
        """True when ``stamp_ns`` is within the window around ``received_ns``; else False (drop it as ``clock``).

        An accepted stamp whose offset moved by more than ``jump_s`` since the source's previous accepted stamp
        counts as a jump (the message is still accepted: its stamp is sane, the source's clock changed).
        """
        w = self.window
        offset = received_ns - stamp_ns
        with self._lock:
            src = self._sources.setdefault(source, _Source())
            if offset < -w.ahead_s * _NS or offset > w.behind_s * _NS:
                src.refused += 1
                src.last_bad_ns = received_ns
                direction = "ahead of" if offset < 0 else "behind"
                src.last_reason = f"stamp {abs(offset) / _NS:.3f} s {direction} the host clock"
                self._log(src, source, received_ns)
                return False
            if src.offset_ns is not None and abs(offset - src.offset_ns) > w.jump_s * _NS:
                src.jumps += 1
                src.last_bad_ns = received_ns
                src.last_reason = f"clock jumped by {(src.offset_ns - offset) / _NS:+.3f} s"
                self._log(src, source, received_ns)
            src.offset_ns = offset
            return True

    def _log(self, src: _Source, source: str, now_ns: int) -> None:
        src.unlogged += 1
        if src.last_log_ns is not None and now_ns - src.last_log_ns < self.window.log_period_s * _NS:
            return
        log.warning(
            "%s of %s: %s (%d such since the last report; refused stamps are dropped as 'clock')",
            self.what,
            source,
            src.last_reason,
            src.unlogged,
            extra={"source": source, "reason": "clock"},
        )
        src.last_log_ns = now_ns
        src.unlogged = 0

    def degraded(self, now_ns: int) -> dict[str, str]:
        """Sources refused or jumped within ``degraded_hold_s`` of ``now_ns``, with the latest reason."""
        hold_ns = self.window.degraded_hold_s * _NS
        with self._lock:
            return {
                name: src.last_reason
                for name, src in self._sources.items()
                if src.last_bad_ns is not None and now_ns - src.last_bad_ns <= hold_ns
            }

    def refused(self, source: str | None = None) -> int:
        """Messages refused so far (of one source, or of all)."""
        with self._lock:
            if source is not None:
                return self._sources[source].refused if source in self._sources else 0
            return sum(s.refused for s in self._sources.values())

    def jumps(self, source: str) -> int:
        """Clock jumps seen on ``source`` so far."""
        with self._lock:
            return self._sources[source].jumps if source in self._sources else 0


def clamp_to_host(stamp_ns: int | None, now_ns: int, ahead_s: float = 2.0) -> int | None:
    """A stored stamp (a checkpoint's, a state file's) or None when it lies more than ``ahead_s`` ahead of now.

    State restored from disk must not bring back a clock from the future: the caller restores everything else and
    starts its clock afresh from the next sane input.
    """
    if stamp_ns is None or stamp_ns > now_ns + ahead_s * _NS:
        return None
    return stamp_ns
