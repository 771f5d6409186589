"""The degraded verdict: drop fraction over a window, lag, extra reasons."""

from __future__ import annotations

import pytest

from shared.degrade import DegradationMonitor, DegradationThresholds
from shared.messages import HealthStatus


def test_drops_over_the_fraction_in_the_window_are_degraded_and_clear_after_it() -> None:
    m = DegradationMonitor(DegradationThresholds(window_s=10.0, max_drop_fraction=0.02, min_drops=3))
    assert m.evaluate(0.0, {"late": 0}, 0) == (HealthStatus.OK, "")
    assert m.evaluate(5.0, {"late": 0}, 50)[0] == HealthStatus.OK
    status, reason = m.evaluate(10.0, {"late": 9, "queue": 3}, 100)
    assert status == HealthStatus.DEGRADED
    assert "dropped 12 of 112 inputs" in reason and "late 9" in reason and "queue 3" in reason
    # No new drops: once the window has moved past them, the verdict clears.
    for t in range(11, 25):
        status, _ = m.evaluate(float(t), {"late": 9, "queue": 3}, 100 + 10 * (t - 10))
    assert status == HealthStatus.OK


def test_a_few_stray_drops_or_a_small_fraction_stay_ok() -> None:
    m = DegradationMonitor(DegradationThresholds(max_drop_fraction=0.02, min_drops=3))
    m.evaluate(0.0, {}, 0)
    assert m.evaluate(1.0, {"late": 2}, 10)[0] == HealthStatus.OK  # under min_drops
    m2 = DegradationMonitor(DegradationThresholds(max_drop_fraction=0.02, min_drops=3))
    m2.evaluate(0.0, {}, 0)
    assert m2.evaluate(1.0, {"late": 3}, 1000)[0] == HealthStatus.OK  # 0.3 %


def test_lag_and_extra_reasons_degrade() -> None:
    m = DegradationMonitor(DegradationThresholds(max_lag_s=1.0))
    status, reason = m.evaluate(0.0, {}, 0, lag_s=3.0, extra_reasons=["sensor a: clock jumped by +5.000 s"])
    assert status == HealthStatus.DEGRADED
    assert "3.0 s behind" in reason and "clock jumped" in reason


def test_thresholds_are_validated() -> None:
    with pytest.raises(ValueError):
        DegradationThresholds(window_s=0.0)
    with pytest.raises(ValueError):
        DegradationThresholds(max_drop_fraction=1.5)
