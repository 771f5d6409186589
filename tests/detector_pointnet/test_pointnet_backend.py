"""The ``geometric+pointnet`` backend: it loads, keeps the geometric boxes, scores them from their points, rejects
bad weights with a clear error and is deterministic; its input features do not depend on where the box is."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

import torch

from services.detector.base import Detector
from services.detector.geometric import GeometricDetector
from services.detector.pointnet.backend import PointNetDetector, shipped_weights_path
from services.detector.pointnet.features import InputSpec, neighbourhoods, resample
from services.detector.pointnet.model import WEIGHTS_FORMAT, ClusterPointNet, Fusion, save_weights
from services.detector.presets import backend_options, with_preset
from services.detector.registry import create_detector
from services.detector.shape import ScoreConfig
from shared.geometry import Pose
from shared.sim.street import render_street

torch.set_num_threads(1)

MAX_MODEL_BYTES = 1_000_000


@pytest.fixture(scope="module")
def street_frame() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A generated street (a seed used neither in training, validation nor the benchmark), reflectivity in [0, 1]."""
    frame = render_street(31337, 1)[0]
    pts = frame.points.copy()
    pts[:, 3] /= 255.0
    return pts, frame.boxes, frame.hits


@pytest.fixture(scope="module")
def detector() -> PointNetDetector:
    return PointNetDetector(backend_options("geometric+pointnet", "kitti", {"threads": 1}))


def test_the_shipped_weights_are_small_and_load_without_code() -> None:
    path = shipped_weights_path()
    assert path.is_file(), f"the shipped weights are missing at {path}"
    assert path.stat().st_size <= MAX_MODEL_BYTES
    doc = torch.load(path, weights_only=True)
    assert doc["format"] == WEIGHTS_FORMAT and "state_dict" in doc and "fusion" in doc


def test_the_registry_builds_the_backend_and_refuses_unknown_options() -> None:
    det = create_detector("geometric+pointnet", threads=1)
    assert isinstance(det, Detector) and det.name == "geometric+pointnet" and det.version.startswith("1.")
    det.close()
    det.close()
    with pytest.raises(ValueError):
        create_detector("geometric+pointnet", no_such_option=1)
    with pytest.raises(ValueError):
        create_detector("geometric+pointnet", geometric={"no_such_option": 1})


def test_the_kitti_preset_reaches_the_geometric_stage() -> None:
    opts = backend_options("geometric+pointnet", "kitti", {})
    assert opts["geometric"]["score"]["horizontal_resolution_deg"] == 0.17
    assert opts["geometric"]["static_sensor"] is False


def test_bad_weights_are_refused_with_a_clear_error(tmp_path: Path) -> None:
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="cannot read"):
        PointNetDetector({"weights": str(junk)})
    other = tmp_path / "other.pt"
    torch.save({"format": "spbtrack-pillars", "state_dict": {}}, other)
    with pytest.raises(ValueError, match="not a cluster classifier"):
        PointNetDetector({"weights": str(other)})
    doc = torch.load(shipped_weights_path(), weights_only=True)
    doc["state_dict"] = {k: v[..., :1] if v.dim() else v for k, v in doc["state_dict"].items()}
    broken = tmp_path / "broken.pt"
    torch.save(doc, broken)
    with pytest.raises(ValueError, match="does not describe a usable"):
        PointNetDetector({"weights": str(broken)})
    with pytest.raises(ValueError, match="cannot read"):
        PointNetDetector({"weights": str(tmp_path / "missing.pt")})


def test_it_keeps_the_geometric_boxes_and_scores_people_above_the_rest(
    detector: PointNetDetector, street_frame: tuple[np.ndarray, np.ndarray, np.ndarray]
) -> None:
    pts, gt, hits = street_frame
    ours = detector.detect(pts, Pose(), 0)
    geo = GeometricDetector(with_preset("kitti")).detect(pts, Pose(), 0)
    np.testing.assert_array_equal(ours.boxes, geo.boxes)
    assert ours.features is not None and geo.features is not None
    np.testing.assert_array_equal(ours.features, geo.features)
    assert ours.scores.dtype == np.float32 and np.all((ours.scores >= 0) & (ours.scores <= 1))
    assert not np.array_equal(ours.scores, geo.scores)
    seen = gt[hits >= 30]
    assert len(seen) >= 2, "the test street should hold well-seen people"
    d = np.hypot(ours.boxes[:, None, 0] - seen[None, :, 0], ours.boxes[:, None, 1] - seen[None, :, 1])
    person = d.min(axis=1) <= 0.5
    assert person.any() and (~person).any()
    # The classifier ranks the boxes on people above the rest on the whole.
    assert float(np.median(ours.scores[person])) > float(np.median(ours.scores[~person]))


def test_it_is_deterministic(
    detector: PointNetDetector, street_frame: tuple[np.ndarray, np.ndarray, np.ndarray]
) -> None:
    pts, _, _ = street_frame
    a = detector.detect(pts, Pose(), 0)
    b = detector.detect(pts.copy(), Pose(), 100_000_000)
    np.testing.assert_array_equal(a.scores, b.scores)
    again = PointNetDetector(backend_options("geometric+pointnet", "kitti", {"threads": 1}))
    np.testing.assert_array_equal(again.detect(pts, Pose(), 0).scores, a.scores)


def test_an_empty_frame_gives_no_boxes(detector: PointNetDetector) -> None:
    det = detector.detect(np.zeros((0, 4), np.float32), Pose(), 0)
    assert det.boxes.shape == (0, 7) and det.scores.shape == (0,)
    with pytest.raises(ValueError):
        detector.detect(np.zeros((5, 2), np.float32), Pose(), 0)


def test_neighbourhood_features_do_not_depend_on_the_bearing_of_the_box() -> None:
    rng = np.random.default_rng(4)
    spec = InputSpec()
    pts = np.column_stack([rng.normal(6.0, 0.3, 400), rng.normal(1.0, 0.3, 400), rng.uniform(-1.6, 0.1, 400)])
    box = np.array([[6.0, 1.0, -0.85, 0.6, 0.5, 1.7, 0.3]], dtype=np.float32)
    a = neighbourhoods(pts.astype(np.float32), box, (0.0, 0.0, 0.0), ScoreConfig(), spec)
    ang = 2.1
    c, s = np.cos(ang), np.sin(ang)
    rot = pts.copy()
    rot[:, 0], rot[:, 1] = c * pts[:, 0] - s * pts[:, 1], s * pts[:, 0] + c * pts[:, 1]
    rbox = box.copy()
    rbox[0, 0], rbox[0, 1], rbox[0, 6] = c * box[0, 0] - s * box[0, 1], s * box[0, 0] + c * box[0, 1], box[0, 6] + ang
    b = neighbourhoods(rot.astype(np.float32), rbox, (0.0, 0.0, 0.0), ScoreConfig(), spec)
    assert a.count == b.count == 1 and len(a.points) == len(b.points) > 50
    np.testing.assert_allclose(np.sort(a.points, axis=0), np.sort(b.points, axis=0), atol=1e-4)
    np.testing.assert_allclose(a.globals, b.globals, atol=1e-5)
    fixed = resample(a, spec.n_points)
    assert fixed.shape == (1, spec.n_points, 4)
    np.testing.assert_array_equal(fixed, resample(a, spec.n_points))


def test_weights_round_trip(tmp_path: Path) -> None:
    torch.manual_seed(0)
    net = ClusterPointNet().eval()
    path = tmp_path / "w.pt"
    save_weights(path, net, InputSpec(), Fusion(network_weight=0.8, geometric_weight=0.3, bias=-0.1), {"k": 1})
    det = PointNetDetector({"weights": str(path), "threads": 1})
    assert det.fusion.geometric_weight == pytest.approx(0.3) and det.meta == {"k": 1}
    x, g = torch.randn(3, 128, 4), torch.randn(3, 7)
    with torch.inference_mode():
        torch.testing.assert_close(det.net(x, g), net(x, g))
