"""When a running service is *degraded*: losses or lag past a threshold over a recent window.

Each service knows its own drop counters (totals by reason) and how many inputs it handled; a
:class:`DegradationMonitor` keeps timed snapshots of them and turns the last ``window_s`` into a health verdict:

* degraded when the inputs dropped in the window are more than ``max_drop_fraction`` of the inputs seen in it
  (handled + dropped) and at least ``min_drops`` (a single stray frame never flips a site's health);
* degraded when the reported lag (output behind real time) exceeds ``max_lag_s``;
* degraded for any extra reason the service adds (a sensor whose clock jumped, a sensor down).

The verdict is a :class:`~shared.messages.HealthStatus` and a reason naming the figures
("dropped 12 of 100 inputs in 10 s: late 9, queue 3"), for the Health message's ``status`` and ``detail``.
Pure and thread-safe (the health thread calls it).
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from shared.messages import HealthStatus


@dataclass(frozen=True)
class DegradationThresholds:
    """Thresholds of the degraded state.

    Attributes:
        window_s: the recent window the drop fraction is taken over, seconds.
        max_drop_fraction: drops above this fraction of the window's inputs are degraded, 0-1.
        min_drops: fewer drops than this in the window are never degraded, count.
        max_lag_s: output lag above this is degraded, seconds.
    """

    window_s: float = 10.0
    max_drop_fraction: float = 0.02
    min_drops: int = 3
    max_lag_s: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 < self.window_s < float("inf"):
            raise ValueError(f"window_s must be > 0 and finite, got {self.window_s!r}")
        if not 0.0 <= self.max_drop_fraction <= 1.0:
            raise ValueError(f"max_drop_fraction must be in [0, 1], got {self.max_drop_fraction!r}")
        if self.min_drops < 1:
            raise ValueError(f"min_drops must be >= 1, got {self.min_drops!r}")
        if not 0.0 < self.max_lag_s < float("inf"):
            raise ValueError(f"max_lag_s must be > 0 and finite, got {self.max_lag_s!r}")


class DegradationMonitor:
    """Health verdicts from cumulative drop counters, a handled-input counter and a lag figure.

    Args:
        thresholds: the thresholds; defaults when None.
    """

    def __init__(self, thresholds: DegradationThresholds | None = None) -> None:
        self.thresholds = thresholds or DegradationThresholds()
        self._history: deque[tuple[float, int, dict[str, int]]] = deque()
        self._lock = threading.Lock()

    def evaluate(
        self,
        now_s: float,
        drops: Mapping[str, int],
        handled: int,
        lag_s: float | None = None,
        extra_reasons: Iterable[str] = (),
    ) -> tuple[HealthStatus, str]:
        """The verdict at monotonic time ``now_s`` given the current totals; records them for later calls.

        Args:
            now_s: a monotonic time, seconds.
            drops: dropped inputs so far, by reason (cumulative totals).
            handled: inputs handled so far (cumulative).
            lag_s: how far the output is behind real time now, seconds; None when unknown.
            extra_reasons: other reasons the service is degraded (each a short phrase).

        Returns:
            ``(HealthStatus.DEGRADED, reason)`` or ``(HealthStatus.OK, "")``.
        """
        th = self.thresholds
        current = {k: int(v) for k, v in drops.items()}
        with self._lock:
            self._history.append((now_s, int(handled), current))
            while len(self._history) > 1 and self._history[1][0] <= now_s - th.window_s:
                self._history.popleft()
            t0, handled0, drops0 = self._history[0]
        reasons = [r for r in extra_reasons if r]
        delta = {k: v - drops0.get(k, 0) for k, v in current.items() if v - drops0.get(k, 0) > 0}
        dropped = sum(delta.values())
        seen = dropped + max(0, int(handled) - handled0)
        if dropped >= th.min_drops and seen > 0 and dropped > th.max_drop_fraction * seen:
            parts = ", ".join(f"{k} {v}" for k, v in sorted(delta.items(), key=lambda kv: -kv[1]))
            span = max(now_s - t0, 0.0)
            reasons.insert(0, f"dropped {dropped} of {seen} inputs in {span:.0f} s: {parts}")
        if lag_s is not None and lag_s > th.max_lag_s:
            reasons.append(f"output {lag_s:.1f} s behind real time")
        if reasons:
            return HealthStatus.DEGRADED, "; ".join(reasons)[:1024]
        return HealthStatus.OK, ""
