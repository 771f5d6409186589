"""The ``pillars`` backend: the shipped model finds a person in a simulated QT128 frame; options and model files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

import torch

from services.detector.base import Detector
from services.detector.pillars.backend import PillarsDetector, shipped_weights_path
from services.detector.pillars.data import FrameSample, SimSource, render_source
from services.detector.registry import create_detector
from shared.geometry import Pose

torch.set_num_threads(1)

MAX_MODEL_BYTES = 10_000_000


@pytest.fixture(scope="module")
def detector() -> PillarsDetector:
    return PillarsDetector({"threads": 1, "warmup_frames": 1})


@pytest.fixture(scope="module")
def sim_frame() -> FrameSample:
    """A ray-cast QT128 frame of the office with a few people (seed not used in training)."""
    frames = render_source(SimSource(scene="office", seed=31337, n_people=4, n_frames=1, warmup_s=12.0))
    return frames[0]


def _sensor_frame(frame: FrameSample) -> tuple[np.ndarray, Pose]:
    sx, sy = float(frame.sensor_xy[0]), float(frame.sensor_xy[1])
    pts = frame.points.copy()
    pts[:, 0] -= sx
    pts[:, 1] -= sy
    return pts, Pose((sx, sy, 0.0))


def test_the_shipped_model_is_small_and_loads_without_code() -> None:
    path = shipped_weights_path()
    assert path.is_file(), f"the shipped weights are missing at {path}"
    assert path.stat().st_size <= MAX_MODEL_BYTES
    doc = torch.load(path, weights_only=True)
    assert doc["format"] == "spbtrack-pillars" and "state_dict" in doc


def test_the_registry_builds_the_backend() -> None:
    det = create_detector("pillars", threads=1, warmup_frames=0)
    assert isinstance(det, Detector) and det.name == "pillars" and det.version.startswith("1.")
    det.close()
    det.close()
    with pytest.raises(ValueError):
        create_detector("pillars", no_such_option=1)


def test_the_shipped_model_detects_people_in_a_simulated_frame(
    detector: PillarsDetector, sim_frame: FrameSample
) -> None:
    visible = sim_frame.boxes[sim_frame.hits >= 40]
    assert len(visible) >= 1, "the test frame should show at least one person clearly"
    pts, pose = _sensor_frame(sim_frame)
    det = detector.detect(pts, pose, 0)
    assert det.boxes.shape[1] == 7 and det.scores.shape == (len(det),)
    assert det.features is not None and det.features.shape[0] == len(det)
    assert np.allclose(np.linalg.norm(det.features, axis=1), 1.0, atol=1e-4)
    assert det.extras["inference_ms"] > 0
    confident = det.boxes[det.scores >= 0.5]
    for box in visible:
        d = np.hypot(confident[:, 0] - box[0], confident[:, 1] - box[1]) if len(confident) else np.array([np.inf])
        assert d.min() <= 0.5, f"person at {box[:2]} not found (boxes {confident[:, :2]})"
    # Boxes are person-sized, standing on the floor.
    near = det.boxes[det.scores >= 0.5]
    assert np.all((near[:, 5] > 1.0) & (near[:, 5] < 2.3))
    assert np.all(np.abs(near[:, 2] - near[:, 5] / 2) < 0.3)
    # Few confident boxes away from any person.
    all_boxes = sim_frame.boxes
    far = [b for b in confident if np.min(np.hypot(all_boxes[:, 0] - b[0], all_boxes[:, 1] - b[1])) > 1.0]
    assert len(far) <= 2


def test_detection_follows_the_sensor_pose(detector: PillarsDetector, sim_frame: FrameSample) -> None:
    """The same scene given in a rotated, raised sensor frame yields the same site-frame boxes."""
    pts, pose = _sensor_frame(sim_frame)
    turned = Pose((pose.position_m[0], pose.position_m[1], 2.0), (0.0, 0.0, 90.0))
    local = turned.inverse_apply(pts[:, :3] + np.array(pose.position_m, dtype=np.float32))
    moved = np.column_stack([local, pts[:, 3]]).astype(np.float32)
    a = detector.detect(pts, pose, 0)
    b = detector.detect(moved, turned, 0)
    sa, sb = a.boxes[a.scores >= 0.5], b.boxes[b.scores >= 0.5]
    assert len(sa) >= 1 and abs(len(sa) - len(sb)) <= 1
    for box in sa:
        assert np.min(np.hypot(sb[:, 0] - box[0], sb[:, 1] - box[1])) < 0.3


def test_bad_input_is_refused_and_empty_frames_give_no_boxes(detector: PillarsDetector) -> None:
    with pytest.raises(ValueError):
        detector.detect(np.zeros((10, 3), np.float32), Pose(), 0)
    det = detector.detect(np.zeros((0, 4), np.float32), Pose(), 0)
    assert len(det) == 0 or float(det.scores.max()) < 0.3
    nan = np.full((5, 4), np.nan, np.float32)
    assert detector.detect(nan, Pose(), 0).extras["points_dropped_nonfinite"] == 5


def test_user_weights_and_torchscript_by_option(tmp_path: Path, sim_frame: FrameSample) -> None:
    with pytest.raises(ValueError):
        PillarsDetector({"weights": str(tmp_path / "missing.pt")})
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"junk")
    with pytest.raises(ValueError):
        PillarsDetector({"weights": str(bad)})

    class Fixed(torch.nn.Module):
        def forward(self, points: torch.Tensor, sensor_xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            box = torch.stack([sensor_xy[0], sensor_xy[1], torch.tensor(0.9), torch.tensor(0.5),
                               torch.tensor(0.4), torch.tensor(1.8), torch.tensor(0.0)])  # fmt: skip
            return box[None], torch.tensor([float(points.shape[0] > 0)])

    script = tmp_path / "user.ts"
    torch.jit.script(Fixed()).save(str(script))
    det = PillarsDetector({"torchscript": str(script), "warmup_frames": 0})
    pts, pose = _sensor_frame(sim_frame)
    out = det.detect(pts, pose, 0)
    assert out.boxes.shape == (1, 7) and np.allclose(out.boxes[0, :2], sim_frame.sensor_xy, atol=1e-4)
    assert out.scores[0] == 1.0 and out.features is None


def test_backend_options_apply_the_geometric_presets_to_the_geometric_backend_only() -> None:
    from services.detector.presets import backend_options

    geo = backend_options("geometric", "qt128", {"score": {"platt": [1.0, 0.0]}})
    assert geo["static_sensor"] is True and geo["features"]["intensity_max"] == 255.0
    assert geo["score"]["platt"] == [1.0, 0.0] and "horizontal_resolution_deg" in geo["score"]
    assert backend_options("geometric", "kitti")["static_sensor"] is False
    assert backend_options("pillars", "kitti", {"device": "cpu"}) == {"device": "cpu"}
