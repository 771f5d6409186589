"""The stamp guard: the window, clock jumps, degraded sources, rate-limited logging, restored stamps."""

from __future__ import annotations

import logging

import pytest

from shared.clock import StampGuard, StampWindow, clamp_to_host

S = 1_000_000_000
NOW = 1_800_000_000 * S


def test_stamps_inside_the_window_pass_and_outside_are_refused() -> None:
    g = StampGuard(StampWindow(ahead_s=2.0, behind_s=30.0))
    assert g.check("a", NOW - 1 * S, NOW)
    assert g.check("a", NOW + 2 * S, NOW)
    assert not g.check("a", NOW + 86_400 * S, NOW)  # a day ahead
    assert not g.check("a", NOW - 31 * S, NOW)  # too old
    assert g.refused("a") == 2 and g.refused() == 2 and g.refused("b") == 0


def test_a_refused_or_jumping_source_is_degraded_for_the_hold_then_clears() -> None:
    g = StampGuard(StampWindow(jump_s=1.0, degraded_hold_s=60.0))
    for i in range(5):
        assert g.check("a", NOW + i * S // 10 - S // 20, NOW + i * S // 10)
    assert g.degraded(NOW + S) == {}
    # The sensor clock jumps by 1.5 s, still inside the window: accepted, but a jump.
    assert g.check("a", NOW + 10 * S + 3 * S // 2, NOW + 10 * S)
    assert g.jumps("a") == 1
    assert "jumped" in g.degraded(NOW + 11 * S)["a"]
    assert g.degraded(NOW + 71 * S) == {}
    assert not g.check("b", NOW + 100 * S, NOW)
    assert "ahead of the host clock" in g.degraded(NOW)["b"]


def test_a_flood_of_bad_stamps_logs_once_per_period(caplog: pytest.LogCaptureFixture) -> None:
    g = StampGuard(StampWindow(log_period_s=60.0), what="DetectionFrame")
    with caplog.at_level(logging.WARNING, logger="shared.clock"):
        for i in range(1000):
            g.check("a", NOW + 86_400 * S, NOW + i * S // 100)  # 10 s of refusals
        g.check("a", NOW + 86_400 * S, NOW + 61 * S)
    lines = [r for r in caplog.records if "DetectionFrame of a" in r.getMessage()]
    assert len(lines) == 2
    assert "1000 such" in lines[1].getMessage()


def test_window_values_are_validated() -> None:
    with pytest.raises(ValueError, match="ahead_s"):
        StampWindow(ahead_s=float("nan"))
    with pytest.raises(ValueError, match="behind_s"):
        StampWindow(behind_s=-1.0)


def test_a_stored_stamp_from_the_future_is_not_restored() -> None:
    assert clamp_to_host(NOW + 86_400 * S, NOW) is None
    assert clamp_to_host(NOW - 5 * S, NOW) == NOW - 5 * S
    assert clamp_to_host(None, NOW) is None
