"""``--workers auto``: the detector pool's size from the measured CPU per sensor, within the available cores."""

from __future__ import annotations

import math

import pytest

from services.detector.pool import DETECT_CORES_PER_SENSOR, auto_workers, available_cores


def test_auto_workers_follow_the_per_sensor_cost_and_stop_at_the_cores() -> None:
    per = DETECT_CORES_PER_SENSOR["geometric"]
    assert auto_workers(1, "geometric", cores=8) == 1
    assert auto_workers(20, "geometric", cores=8) == min(8, math.ceil(20 * per))
    assert auto_workers(8, "geometric", cores=2) <= 2  # more workers than cores only take turns
    assert auto_workers(0, "geometric", cores=2) == 1  # a pool always has a worker
    assert auto_workers(4, "pillars", cores=16) > auto_workers(4, "geometric", cores=16)  # the costlier backend
    assert 1 <= auto_workers(64, "geometric") <= available_cores()


def test_auto_workers_refuses_a_negative_sensor_count() -> None:
    with pytest.raises(ValueError, match="sensors"):
        auto_workers(-1)
