"""Generated streets (shared/sim/street.py) and the generic spinning beam schedule (shared/sim/beams.py)."""

from __future__ import annotations

import numpy as np
import pytest

from shared.sim.beams import HDL64E_AZIMUTH_STEP_DEG, HDL64E_ELEVATIONS_DEG, spinning_schedule
from shared.sim.street import StreetOptions, _clearance_ok, build_street, place_people, render_street


def test_spinning_schedule_fires_every_beam_at_every_step() -> None:
    s = spinning_schedule(HDL64E_ELEVATIONS_DEG, HDL64E_AZIMUTH_STEP_DEG, 10)
    assert s.n_rounds == round(360 / 0.17)
    assert s.directions.shape == (s.n_rounds * 64, 3)
    np.testing.assert_allclose(np.linalg.norm(s.directions, axis=1), 1.0)
    elev = np.degrees(np.arcsin(s.directions[:, 2]))
    assert elev.max() == pytest.approx(2.0) and elev.min() == pytest.approx(-24.33)
    assert np.all(np.diff(s.ray_time_ns) >= 0) and s.ray_time_ns[-1] < s.period_ns
    with pytest.raises(ValueError):
        spinning_schedule([], 0.2)
    with pytest.raises(ValueError):
        spinning_schedule([0.0], 0.0)


def test_a_street_is_a_function_of_its_seed_and_people_stand_clear_of_solids() -> None:
    a = build_street(np.random.default_rng(5))
    b = build_street(np.random.default_rng(5))
    assert a.scene.boxes == b.scene.boxes and a.scene.cylinders == b.scene.cylinders
    assert len(a.scene.boxes) > 20 and len(a.scene.cylinders) > 0
    poses, boxes = place_people(a, np.random.default_rng(1), (0.0, 0.0), StreetOptions(people=(15, 15)))
    assert len(poses) == len(boxes) > 5
    for p in poses:
        assert _clearance_ok(a.scene, p.xy, 0.3)
        assert 2.0 <= float(np.hypot(*p.xy)) <= 45.0


def test_rendered_frames_see_the_road_and_the_people_from_the_sensor_height() -> None:
    frames = render_street(7, 2)
    assert len(frames) == 2
    for f in frames:
        assert f.points.shape[1] == 4 and len(f.points) > 20_000
        road = np.abs(f.points[:, 0]) < 8.0
        # The road lies one sensor height below the sensor (within the tilt and the kerbs).
        assert np.median(f.points[road, 2]) == pytest.approx(-f.sensor_height_m, abs=0.15)
        assert len(f.boxes) == len(f.hits) and (f.hits > 0).any()
        assert np.all(np.hypot(f.points[:, 0], f.points[:, 1]) < 50.0)
    assert not np.array_equal(frames[0].boxes, frames[1].boxes)
