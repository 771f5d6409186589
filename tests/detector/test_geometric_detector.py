"""The geometric detector on ray-cast synthetic rooms: boxes, splitting, walls, tilt, exclusion, descriptors."""

from __future__ import annotations

import numpy as np
import pytest
from detector_scene import Person, Room

from services.detector.base import Detections, Detector
from services.detector.geometric import GeometricConfig, GeometricDetector
from services.detector.presets import with_preset
from services.detector.registry import create_detector
from shared.geometry import Pose

# The test room scans at 0.8 x 1.6 degrees: tell the score so (expected point counts).
ROOM_OPTIONS = {"score": {"horizontal_resolution_deg": 0.8, "vertical_resolution_deg": 1.6}}


def _detector(**extra: object) -> GeometricDetector:
    opts = with_preset("qt128", {**ROOM_OPTIONS, **extra})
    return GeometricDetector(GeometricConfig.model_validate(opts))


def _near(det: Detections, x: float, y: float, radius_m: float = 0.3) -> np.ndarray:
    return np.flatnonzero(np.hypot(det.boxes[:, 0] - x, det.boxes[:, 1] - y) <= radius_m)


def test_registry_creates_geometric_and_lists_names_on_error() -> None:
    det = create_detector("geometric")
    assert isinstance(det, Detector)
    assert det.name == "geometric"
    with pytest.raises(ValueError, match=r"valid: geometric, geometric\+pointnet, pillars"):
        create_detector("nope")


def test_bad_points_are_rejected_or_dropped() -> None:
    det = _detector()
    with pytest.raises(ValueError, match="shape"):
        det.detect(np.zeros((10, 3), np.float32), Pose(), 0)
    room = Room()
    pts = room.scan([Person(2.0, 1.0)])
    pts[:5, 0] = np.nan
    out = det.detect(pts, Pose(position_m=room.sensor_m), 0)
    assert out.extras["points_dropped_nonfinite"] == 5
    assert len(_near(out, 2.0, 1.0)) == 1


def test_person_box_is_centred_gravity_aligned_and_person_sized() -> None:
    room = Room()
    det = _detector()
    out = det.detect(room.scan([Person(2.0, 1.0, height_m=1.8)]), Pose(position_m=room.sensor_m), 0)
    assert out.boxes.dtype == np.float32 and out.scores.dtype == np.float32
    assert out.features is not None and out.features.shape[0] == len(out)
    np.testing.assert_allclose(np.linalg.norm(out.features, axis=1), 1.0, atol=1e-5)
    (i,) = _near(out, 2.0, 1.0)
    _x, _y, z, length, width, h, yaw = out.boxes[i]
    assert abs(h - 1.8) < 0.1 and abs(z - h / 2) < 0.05  # z is the box centre, floor at 0
    assert 0.4 <= width <= length <= 1.0
    assert -np.pi < yaw <= np.pi
    assert out.scores[i] > 0.7
    # No hard cut: the cabinet and wall fragments come back too, with low scores.
    others = np.delete(out.scores, i)
    assert len(others) > 0 and others.max() < 0.3
    assert ((out.scores >= 0) & (out.scores <= 1)).all()


def test_people_walking_side_by_side_are_split() -> None:
    """Two people 0.5 m apart (centre to centre) at 20 random places: both found alone in most of them."""
    room = Room()
    pose = Pose(position_m=room.sensor_m)
    det = _detector()
    found = 0
    for i in range(20):
        rng = np.random.default_rng(i)
        x, y = float(rng.uniform(1.0, 3.5)), float(rng.uniform(-2.0, 2.0))
        out = det.detect(room.scan([Person(x, y), Person(x, y + 0.5)]), pose, i)
        ok = 0
        for yy in (y, y + 0.5):
            hits = _near(out, x, yy, 0.25)
            ok += len(hits) == 1 and bool(out.scores[hits[0]] > 0.3)
        found += ok == 2
    assert found >= 15, f"only {found} of 20 pairs split"


def test_person_beside_a_wall_and_beside_a_cabinet_stay_people() -> None:
    room = Room()
    pose = Pose(position_m=room.sensor_m)
    det = _detector()
    # 0.1 m from the +y wall (the wall is tall structure).
    out = det.detect(room.scan([Person(1.0, room.half_y_m - 0.32)]), pose, 0)
    hits = _near(out, 1.0, room.half_y_m - 0.32)
    assert len(hits) == 1 and out.scores[hits[0]] > 0.5
    # 0.1 m from the low cabinet (x in [-4, -3]): cut from it by its head peak.
    out = det.detect(room.scan([Person(-2.68, 2.6)]), pose, 0)
    hits = _near(out, -2.68, 2.6)
    assert len(hits) == 1 and out.scores[hits[0]] > 0.4


def test_floor_follows_an_undescribed_sensor_tilt() -> None:
    room = Room()
    pts = room.scan([Person(2.5, -1.0)])
    # Tilt the cloud by 4 degrees that the pose does not describe: the floor fit must absorb it.
    tilt = np.deg2rad(4.0)
    rot = np.array([[np.cos(tilt), 0, np.sin(tilt)], [0, 1, 0], [-np.sin(tilt), 0, np.cos(tilt)]])
    pts[:, :3] = pts[:, :3] @ rot.T
    out = _detector().detect(pts, Pose(position_m=room.sensor_m), 0)
    px, py, _ = rot @ np.array([2.5, -1.0, 0.0])
    hits = _near(out, px, py, 0.35)
    assert len(hits) == 1
    assert abs(out.boxes[hits[0], 5] - 1.75) < 0.2
    assert out.scores[hits[0]] > 0.5


def test_floor_follows_a_ramp() -> None:
    """A 10 % ramp rising from x = 1 m: a person standing on it at 0.35 m is measured from the ramp, not z = 0."""
    room = Room(ramp_start_x_m=1.0, ramp_slope=0.1)
    base = 0.1 * (4.5 - 1.0)
    out = _detector().detect(room.scan([Person(4.5, -1.0, base_z_m=base)]), Pose(position_m=room.sensor_m), 0)
    hits = _near(out, 4.5, -1.0, 0.35)
    assert len(hits) == 1
    _x, _y, z, _l, _w, h, _yaw = out.boxes[hits[0]]
    assert abs(h - 1.75) < 0.1
    assert abs((z - h / 2) - base) < 0.1  # the box stands on the ramp (a global plane alone is 0.2 m off)
    assert out.scores[hits[0]] > 0.5


def test_exclusion_polygon_drops_its_points() -> None:
    room = Room()
    square = ((1.5, 0.5), (2.5, 0.5), (2.5, 1.5), (1.5, 1.5))
    det = _detector(exclusion_polygons=(square,))
    out = det.detect(room.scan([Person(2.0, 1.0), Person(-1.0, -2.0)]), Pose(position_m=room.sensor_m), 0)
    assert len(_near(out, 2.0, 1.0, 0.5)) == 0
    assert len(_near(out, -1.0, -2.0)) == 1


def test_descriptor_separates_people_of_different_build() -> None:
    room = Room()
    pose = Pose(position_m=room.sensor_m)
    det = _detector()
    feats = []
    for step in range(6):
        x = 1.5 + 0.1 * step
        out = det.detect(room.scan([Person(x, 1.5, 1.85, 0.24), Person(x, -1.5, 1.55, 0.17)]), pose, step)
        assert out.features is not None
        a, b = _near(out, x, 1.5, 0.4), _near(out, x, -1.5, 0.4)
        assert len(a) == 1 and len(b) == 1
        feats.append((out.features[a[0]], out.features[b[0]]))
    same = [float(f1[0] @ f2[0]) for f1 in feats for f2 in feats] + [
        float(f1[1] @ f2[1]) for f1 in feats for f2 in feats
    ]
    diff = [float(f1[0] @ f2[1]) for f1 in feats for f2 in feats]
    assert min(same) > max(diff)
