"""Per-box time offsets from the points' time offsets, over every point or over the points a backend kept."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

import services.detector.sensor as sensor_module
from services.detector.box_time import N_AZIMUTH_BINS, box_time_offsets_ns, subset_box_time_offsets_ns
from services.detector.sensor import SensorDetector
from shared.config import PcapSource, PoseConfig, SensorConfig
from shared.detections import Detections
from shared.geometry import Pose

PERIOD_NS = 100_000_000


def sweep(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Points all around a sensor, timed by a clockwise sweep starting at azimuth 0 over one period."""
    rng = np.random.default_rng(seed)
    az = rng.uniform(-np.pi, np.pi, n)
    r = rng.uniform(1.0, 20.0, n)
    pts = np.c_[r * np.cos(az), r * np.sin(az), rng.uniform(-1.0, 1.0, n)]
    return pts, (((-az) % (2 * np.pi)) / (2 * np.pi) * PERIOD_NS).astype(np.uint32)


def expected_ns(local_xy: np.ndarray) -> np.ndarray:
    az = np.arctan2(local_xy[:, 1], local_xy[:, 0])
    return ((-az) % (2 * np.pi)) / (2 * np.pi) * PERIOD_NS


def test_box_takes_the_time_of_its_azimuth_in_the_sensor_frame() -> None:
    pts, t = sweep(50_000)
    pose = Pose(position_m=(5.0, 2.0, 2.7), rotation_deg=(0.0, 10.0, 90.0))
    local = np.array([[3.0, 0.5, -2.0], [0.2, -4.0, -2.0], [-2.0, -2.0, -2.0], [6.0, 6.0, -2.0]])
    site = local @ pose.rotation.T + pose.translation_m
    boxes = np.c_[site, np.tile([0.5, 0.6, 1.7, 0.0], (4, 1))]
    got = box_time_offsets_ns(pts, t, boxes, pose)
    assert got.dtype == np.uint32 and got.shape == (4,)
    # Within one 0.5-degree bin of the sweep (0.14 ms), but the azimuth is the tilted sensor's.
    assert np.allclose(got, expected_ns(local[:, :2]), atol=0.3e6)


def test_empty_bins_take_the_nearest_filled_one_and_edge_cases() -> None:
    pts, t = sweep(20_000)
    keep = np.abs(np.arctan2(pts[:, 1], pts[:, 0])) > 0.3  # nothing within 17 degrees of straight ahead
    pose = Pose()
    box = np.array([[5.0, 0.1, 0.0, 0.5, 0.6, 1.7, 0.0]])
    got = box_time_offsets_ns(pts[keep], t[keep], box, pose)
    # The nearest filled bins are just past +-0.3 rad: times of about 0.05 or 0.95 periods.
    assert min(abs(int(got[0]) - 0.048 * PERIOD_NS), abs(int(got[0]) - 0.952 * PERIOD_NS)) < 0.01 * PERIOD_NS
    assert box_time_offsets_ns(np.zeros((0, 4)), np.zeros(0), box, pose).tolist() == [0]
    assert box_time_offsets_ns(pts, t, np.zeros((0, 7)), pose).shape == (0,)
    with pytest.raises(ValueError, match="disagree"):
        box_time_offsets_ns(pts, t[:-1], box, pose)
    with pytest.raises(ValueError, match="boxes"):
        box_time_offsets_ns(pts, t, np.zeros(7), pose)
    with pytest.raises(ValueError, match="n_bins"):
        box_time_offsets_ns(pts, t, box, pose, n_bins=0)


def _bins(xy: np.ndarray) -> np.ndarray:
    """The 0.5-degree azimuth bin of sensor-frame points (as the box times bin them)."""
    width = 2.0 * np.pi / N_AZIMUTH_BINS
    az = np.arctan2(xy[:, 1].astype(np.float64), xy[:, 0].astype(np.float64))
    return np.minimum(((az + np.pi) / width).astype(np.int64), N_AZIMUTH_BINS - 1)


def _people_boxes(pose: Pose, local_xy: np.ndarray) -> np.ndarray:
    local = np.c_[local_xy, np.full(len(local_xy), -1.8)]
    site = local @ pose.rotation.T + pose.translation_m
    return np.c_[site, np.tile([0.5, 0.6, 1.7, 0.0], (len(local), 1))].astype(np.float32)


POSE = Pose(position_m=(5.0, 2.0, 2.7), rotation_deg=(0.0, 10.0, 90.0))  # the sensor's of _sensor_detector
PEOPLE_LOCAL = np.array([[3.0, 0.5], [0.2, -4.0], [-2.0, -2.0], [6.0, 6.0], [-5.0, 0.01]])


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_a_subset_holding_the_points_of_the_box_bins_gives_the_all_points_answer(dtype: type) -> None:
    pts, t = sweep(60_000, seed=3)
    pts = pts.astype(dtype)
    boxes = _people_boxes(POSE, PEOPLE_LOCAL)
    centre_local = (boxes[:, :3].astype(np.float64) - POSE.translation_m) @ POSE.rotation
    in_box_bins = np.isin(_bins(pts), _bins(centre_local))
    others = np.random.default_rng(1).random(len(pts)) < 0.01  # the rest of a foreground: elsewhere, any bin
    subset = np.flatnonzero(in_box_bins | others)
    assert len(subset) < 0.05 * len(pts)
    got = subset_box_time_offsets_ns(pts, t, subset, boxes, POSE)
    assert got is not None
    np.testing.assert_array_equal(got, box_time_offsets_ns(pts, t, boxes, POSE))


def test_the_subset_answer_is_none_when_a_box_bin_holds_none_of_its_points() -> None:
    pts, t = sweep(20_000, seed=4)
    boxes = _people_boxes(POSE, PEOPLE_LOCAL)
    centre_bins = _bins((boxes[:, :3].astype(np.float64) - POSE.translation_m) @ POSE.rotation)
    bins = _bins(pts)
    without_last = np.flatnonzero(np.isin(bins, centre_bins[:-1]))
    assert subset_box_time_offsets_ns(pts, t, without_last, boxes, POSE) is None
    assert subset_box_time_offsets_ns(pts, t, np.zeros(0, np.int64), boxes, POSE) is None
    # Points without a finite position are left out: a bin holding only such points is empty.
    bad = pts.copy()
    last = np.flatnonzero(bins == centre_bins[-1])
    bad[last, 0] = np.nan
    every = np.flatnonzero(np.isin(bins, centre_bins))
    assert subset_box_time_offsets_ns(bad, t, every, boxes, POSE) is None
    assert subset_box_time_offsets_ns(pts, t, every, np.zeros((0, 7)), POSE).shape == (0,)
    with pytest.raises(ValueError, match="within"):
        subset_box_time_offsets_ns(pts, t, np.array([0, len(pts)]), boxes, POSE)
    with pytest.raises(ValueError, match="within"):
        subset_box_time_offsets_ns(pts, t, np.array([-1]), boxes, POSE)
    with pytest.raises(ValueError, match="integer"):
        subset_box_time_offsets_ns(pts, t, np.array([0.5]), boxes, POSE)
    with pytest.raises(ValueError, match="disagree"):
        subset_box_time_offsets_ns(pts, t[:-1], every, boxes, POSE)


class _FixedBoxes:
    """A backend that finds the same boxes in every frame; it reports kept points when given some."""

    name = "fixed"
    version = "0"

    def __init__(self, boxes: np.ndarray, kept: npt.NDArray[np.int64] | None, reports: bool) -> None:
        self.boxes = boxes
        self.last_kept_index = kept
        if reports:
            self.reports_kept_points = True

    def detect(self, points: np.ndarray, pose: Pose, stamp_ns: int) -> Detections:
        return Detections(self.boxes, np.full(len(self.boxes), 0.9, np.float32))

    def close(self) -> None:
        pass


def _sensor_detector(monkeypatch: pytest.MonkeyPatch, tmp_path: Path, backend: _FixedBoxes) -> SensorDetector:
    def create(name: str, **options: Any) -> _FixedBoxes:
        return backend

    monkeypatch.setattr(sensor_module, "create_detector", create)
    sensor = SensorConfig(
        id="qt_a",
        model="qt128",
        source=PcapSource(path=tmp_path / "unused.pcap"),
        pose=PoseConfig(position_m=(5.0, 2.0, 2.7), rotation_deg=(0.0, 10.0, 90.0)),
    )
    return SensorDetector(sensor, "pillars")


def test_sensor_detector_takes_the_kept_points_when_they_fill_the_bins_and_falls_back_otherwise(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    pts, t = sweep(30_000, seed=5)
    boxes = _people_boxes(POSE, PEOPLE_LOCAL)
    centre_bins = _bins((boxes[:, :3].astype(np.float64) - POSE.translation_m) @ POSE.rotation)
    bins = _bins(pts)
    # Half the points of each box bin: the subset's means differ from the all-points ones.
    half = np.flatnonzero(np.isin(bins, centre_bins))[::2]
    every = box_time_offsets_ns(pts, t, boxes, POSE)
    over_half = subset_box_time_offsets_ns(pts, t, half, boxes, POSE)
    assert over_half is not None and not np.array_equal(over_half, every)
    # Within a bin the sweep's times are within 0.14 ms: the subset stays in the bin's span.
    assert np.abs(over_half.astype(np.int64) - every.astype(np.int64)).max() < 0.14e6

    sd = _sensor_detector(monkeypatch, tmp_path, _FixedBoxes(boxes, half, reports=True))
    np.testing.assert_array_equal(sd.detect(pts, 0, t).offsets_ns, over_half)
    # A box bin without kept points: every point is binned.
    missing = half[bins[half] != centre_bins[0]]
    sd = _sensor_detector(monkeypatch, tmp_path, _FixedBoxes(boxes, missing, reports=True))
    np.testing.assert_array_equal(sd.detect(pts, 0, t).offsets_ns, every)
    # The backend kept every point (None) or reports nothing: every point.
    sd = _sensor_detector(monkeypatch, tmp_path, _FixedBoxes(boxes, None, reports=True))
    np.testing.assert_array_equal(sd.detect(pts, 0, t).offsets_ns, every)
    sd = _sensor_detector(monkeypatch, tmp_path, _FixedBoxes(boxes, half, reports=False))
    np.testing.assert_array_equal(sd.detect(pts, 0, t).offsets_ns, every)
    assert sd.detect(pts, 0, None).offsets_ns is None
