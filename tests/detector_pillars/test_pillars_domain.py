"""Domain randomisation of the pillar detector's training data (services/detector/pillars/data.py)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from services.detector.pillars.data import (
    BEAM_PATTERNS_DEG,
    AugmentConfig,
    SimSource,
    add_clutter,
    augment,
    default_sources,
    load_or_render,
    synthetic_frame,
    thin_to_beams,
)

NO_AUG = AugmentConfig(rotate=False, flip_probability=0.0, scale_range=(1.0, 1.0), dropout_range=(0.0, 0.0))


def _at_elevations(elev_deg: list[float], sensor_z_m: float = 2.0, dist_m: float = 5.0) -> np.ndarray:
    e = np.radians(np.asarray(elev_deg))
    return np.column_stack(
        [np.full(len(e), dist_m), np.zeros(len(e)), sensor_z_m + dist_m * np.tan(e), np.full(len(e), 40.0)]
    ).astype(np.float32)


def test_thinning_keeps_only_points_on_the_target_beams() -> None:
    pts = _at_elevations([-24.33, -10.0, 1.9, 5.0, -40.0, -16.0, -16.5])
    keep = thin_to_beams(pts, np.zeros(2), 2.0, BEAM_PATTERNS_DEG["hdl64"])
    # HDL-64E: -24.33 and 1.9 lie on or near beams; +5 deg and -40 deg are outside its field of view.
    kept = np.degrees(np.arctan2(keep[:, 2] - 2.0, keep[:, 0]))
    np.testing.assert_allclose(np.sort(kept), [-24.33, -16.5, -16.0, -10.0, 1.9], atol=1e-3)
    xt = thin_to_beams(pts, np.zeros(2), 2.0, BEAM_PATTERNS_DEG["xt32"])
    xt_elev = np.degrees(np.arctan2(xt[:, 2] - 2.0, xt[:, 0]))
    np.testing.assert_allclose(xt_elev, [-10.0, 1.9, 5.0, -16.0], atol=1e-3)  # 1 deg apart: -16.5 falls between
    assert thin_to_beams(pts[:0], np.zeros(2), 2.0, BEAM_PATTERNS_DEG["qt64"]).shape == (0, 4)


def test_unknown_beam_patterns_are_refused() -> None:
    with pytest.raises(ValidationError, match="unknown beam patterns"):
        AugmentConfig(beam_patterns=("vlp16",))


def test_clutter_stands_on_free_floor_away_from_people_and_is_not_labelled() -> None:
    rng = np.random.default_rng(4)
    frame = synthetic_frame(rng, n_people=3)
    pts = add_clutter(frame.points, frame.boxes, frame.sensor_xy, rng, 12)
    added = pts[len(frame.points) :]
    assert len(added) > 0 and np.all(added[:, 2] >= -0.5)
    assert np.all((added[:, 3] >= 5.0) & (added[:, 3] <= 120.0))
    # No floor returns at all: nowhere to stand, nothing added.
    walls_only = frame.points[frame.points[:, 2] > 0.2]
    assert len(add_clutter(walls_only, frame.boxes, frame.sensor_xy, rng, 12)) == len(walls_only)
    cfg = NO_AUG.model_copy(update={"clutter_max": 8})
    out = augment(frame, np.random.default_rng(1), cfg)
    np.testing.assert_array_equal(out.boxes, frame.boxes)  # distractors are negatives: no new labels
    assert len(out.points) >= len(frame.points)


def test_intensity_shift_and_beam_pattern_in_augment() -> None:
    rng = np.random.default_rng(2)
    frame = synthetic_frame(rng, n_people=2)
    cfg = NO_AUG.model_copy(update={"intensity_scale_range": (2.0, 2.0), "intensity_shift_range": (-5.0, -5.0)})
    out = augment(frame, rng, cfg)
    np.testing.assert_allclose(out.points[:, 3], np.clip(frame.points[:, 3] * 2.0 - 5.0, 0, 255))
    thin = NO_AUG.model_copy(update={"beam_patterns": ("xt32",), "beam_pattern_probability": 1.0})
    # Without a known sensor height the thinning is skipped; with one it removes points.
    assert len(augment(frame, rng, thin).points) == len(frame.points)
    high = type(frame)(**{**frame.__dict__, "sensor_z_m": 2.5})
    assert len(augment(high, rng, thin).points) < 0.5 * len(frame.points)


def test_cache_names_of_earlier_sources_are_kept() -> None:
    # Pinned from before the domain-randomisation options existed: old caches stay valid.
    assert SimSource(scene="office", seed=1).key == "office_s1_p12_982c13d2fb"
    src = SimSource(scene="lobby", seed=203, n_people=40, n_frames=20, sensor_index=2)
    assert src.key == "lobby_s203_p40_099d67c193"
    assert SimSource(scene="office", seed=1, height_range_m=(1.5, 4.0)).key != SimSource(scene="office", seed=1).key


def test_randomised_sources_render_at_their_heights_and_cache_them(tmp_path: Path) -> None:
    srcs = default_sources([0, 1], 2, scenes=("office",), domain_randomise=True)
    assert {s.fitted_noise for s in srcs} == {True, False}
    assert all(s.height_range_m == (1.5, 4.0) and s.tilt_range_deg == (0.0, 30.0) for s in srcs)
    plain = default_sources([0], 2, scenes=("office",))
    assert plain[0].height_range_m is None and not plain[0].fitted_noise
    frames = load_or_render(srcs[0], tmp_path)
    assert len(frames) == 2 and all(1.5 <= f.sensor_z_m <= 4.0 for f in frames)
    again = load_or_render(srcs[0], tmp_path)  # from the cache
    assert [f.sensor_z_m for f in again] == [f.sensor_z_m for f in frames]
    assert math.isfinite(again[0].sensor_z_m)
