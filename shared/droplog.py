"""Rate-limited warnings for dropped inputs: every drop is logged, without one log line per drop.

A service that drops inputs counts them in a Prometheus counter by reason; :class:`DropLog` adds the log side.
The first drop of a reason is logged at once, with its reason and count. Drops that follow within ``interval_s``
are only added up; the first drop after the interval logs everything added up since the last line, by reason, in
one warning, and so does :meth:`DropLog.tick` (called from a periodic task) once the interval has passed. So a
burst of drops costs one line per interval, a lone drop is never hidden, and the counts in the log add up to the
counter's. :meth:`DropLog.flush` logs what is still pending (at shutdown).

The clock is a parameter (``time.monotonic`` by default) so the behaviour can be tested without waiting.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

#: Seconds between two summary lines of one :class:`DropLog`.
DEFAULT_INTERVAL_S = 10.0


class DropLog:
    """Logs drops by reason: the first of each reason at once, the rest summed up once per ``interval_s``.

    Args:
        logger: where the warnings go.
        what: what is dropped, plural ("inputs", "frames"), for the message.
        interval_s: least time between two summary lines, seconds (> 0).
        clock_s: monotonic clock, seconds.
    """

    def __init__(
        self,
        logger: logging.Logger,
        what: str,
        interval_s: float = DEFAULT_INTERVAL_S,
        clock_s: Callable[[], float] = time.monotonic,
    ) -> None:
        if not interval_s > 0:
            raise ValueError(f"interval_s must be > 0, got {interval_s}")
        self._log = logger
        self._what = what
        self._interval_s = interval_s
        self._clock_s = clock_s
        self._lock = threading.Lock()
        self._pending: dict[str, int] = {}
        self._seen: set[str] = set()
        self._last_line_s: float | None = None

    def note(self, reason: str, n: int = 1, detail: str = "") -> None:
        """Record ``n`` drops for ``reason`` (``detail``: what the first drop of a reason says about itself)."""
        if n <= 0:
            return
        now = self._clock_s()
        with self._lock:
            if reason not in self._seen:
                self._seen.add(reason)
                first = True
            else:
                first = False
                self._pending[reason] = self._pending.get(reason, 0) + n
            due = self._last_line_s is None or now - self._last_line_s >= self._interval_s
            pending = self._take_pending() if due else {}
            if first or pending:
                self._last_line_s = now
        if first:
            self._log.warning(
                "%s dropped: %d, reason %s%s (further drops summed up every %.0f s)",
                self._what,
                n,
                reason,
                f" ({detail})" if detail else "",
                self._interval_s,
                extra={"drop_reason": reason, "dropped": n},
            )
        if pending:
            self._warn_summary(pending)

    def tick(self) -> None:
        """Log the drops pending for at least ``interval_s`` (call it from a periodic task, such as health)."""
        now = self._clock_s()
        with self._lock:
            due = self._last_line_s is None or now - self._last_line_s >= self._interval_s
            pending = self._take_pending() if due else {}
            if pending:
                self._last_line_s = now
        if pending:
            self._warn_summary(pending)

    def flush(self) -> None:
        """Log the drops still pending, if any (for example at shutdown)."""
        with self._lock:
            pending = self._take_pending()
        if pending:
            self._warn_summary(pending)

    def pending(self) -> dict[str, int]:
        """Drops recorded but not logged yet, by reason."""
        with self._lock:
            return dict(self._pending)

    def _take_pending(self) -> dict[str, int]:
        pending, self._pending = self._pending, {}
        return pending

    def _warn_summary(self, pending: dict[str, int]) -> None:
        total = sum(pending.values())
        by_reason = ", ".join(f"{r} {k}" for r, k in sorted(pending.items()))
        self._log.warning(
            "%s dropped since the last report: %d (%s)", self._what, total, by_reason, extra={"dropped": total}
        )
