"""Floor-plane pose helper: recovers a known height, roll and pitch; the printed block round-trips."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from services.cli import main as spbtrack
from shared.calibration.floor import CalibrationError, fit_floor, pose_block, pose_from_floor
from shared.config import PoseConfig
from shared.geometry import Pose


def room_in_sensor_frame(height_m: float, roll_deg: float, pitch_deg: float, seed: int = 0) -> np.ndarray:
    """Floor, two walls and a few people of a room, seen by a sensor with the given pose (yaw 30 deg)."""
    rng = np.random.default_rng(seed)
    floor = np.column_stack([rng.uniform(-8, 8, 6000), rng.uniform(-6, 6, 6000), rng.normal(0, 0.01, 6000)])
    wall_x = np.column_stack([np.full(5000, 8.0), rng.uniform(-6, 6, 5000), rng.uniform(0, 3, 5000)])
    wall_y = np.column_stack([rng.uniform(-8, 8, 5000), np.full(5000, 6.0), rng.uniform(0, 3, 5000)])
    people = np.column_stack([rng.uniform(-2, 2, 800), rng.uniform(-2, 2, 800), rng.uniform(0, 1.8, 800)])
    site_pts = np.concatenate([floor, wall_x, wall_y, people])
    pose = Pose((1.0, 2.0, height_m), (roll_deg, pitch_deg, 30.0))
    return np.asarray(pose.inverse_apply(site_pts), dtype=np.float64)


@pytest.mark.parametrize(
    ("height", "roll", "pitch", "mount"),
    [
        (2.8, 0.0, 20.0, "upright"),
        (3.5, -4.0, 7.5, "upright"),
        (2.2, 10.0, -15.0, "any"),
        (3.0, 175.0, 5.0, "inverted"),
    ],
)
def test_recovers_height_roll_pitch(height: float, roll: float, pitch: float, mount: str) -> None:
    pts = room_in_sensor_frame(height, roll, pitch)
    fit = fit_floor(pts, mount=mount)
    est = pose_from_floor(fit)
    assert est.height_m == pytest.approx(height, abs=0.02)
    assert est.roll_deg == pytest.approx(roll, abs=0.3)
    assert est.pitch_deg == pytest.approx(pitch, abs=0.3)
    # Applying the estimated pose (with the true yaw) puts the floor at z = 0.
    pose = PoseConfig(position_m=(0.0, 0.0, est.height_m), rotation_deg=(est.roll_deg, est.pitch_deg, 30.0))
    site = pose.to_pose().apply(pts)
    floor_z = site[np.abs(site[:, 2]) < 0.1, 2]
    assert abs(float(np.median(floor_z))) < 0.01


def test_pose_block_is_valid_site_yaml() -> None:
    est = pose_from_floor(fit_floor(room_in_sensor_frame(2.8, 1.0, 20.0)))
    block = yaml.safe_load(pose_block(est, 4.0, 9.0, -90.0))
    cfg = PoseConfig.model_validate(block["pose"])
    assert cfg.position_m[:2] == (4.0, 9.0) and cfg.rotation_deg[2] == -90.0
    assert math.isclose(cfg.position_m[2], 2.8, abs_tol=0.02)


def test_no_floor_is_a_clear_error() -> None:
    rng = np.random.default_rng(0)
    wall = np.column_stack([np.full(3000, 3.0), rng.uniform(-3, 3, 3000), rng.uniform(-2, 2, 3000)])
    with pytest.raises(CalibrationError, match="no floor"):
        fit_floor(wall)
    with pytest.raises(ValueError, match="max_tilt_deg"):
        fit_floor(wall, max_tilt_deg=95.0)


def test_cli_on_a_points_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "room.npy"
    np.save(path, room_in_sensor_frame(3.0, 2.0, 12.0).astype(np.float32))
    assert spbtrack(["calibrate", str(path), "--x-m", "1", "--y-m", "2", "--yaw-deg", "30"]) == 0
    out = capsys.readouterr().out
    block = yaml.safe_load("\n".join(line for line in out.splitlines() if not line.startswith("#")))
    assert block["pose"]["position_m"][2] == pytest.approx(3.0, abs=0.02)
    assert block["pose"]["rotation_deg"] == pytest.approx([2.0, 12.0, 30.0], abs=0.3)
    assert spbtrack(["calibrate", str(tmp_path / "missing.npy")]) == 1


def test_real_qt128_capture(kit: Path) -> None:
    """The real QT128 capture of a room: a level plane (the room's horizontal surfaces) is found and fitted to cm.

    Which of its horizontal planes is the floor is not known for this capture, so only the fit is checked.
    """
    from services.ingestor.calibrate_tool import load_points

    pts = load_points(kit / "data" / "hesai" / "qt128" / "qt128_dual_2scans.pcap", frames=2)
    fit = fit_floor(pts, mount="any", min_height_m=0.3)
    assert abs(fit.normal[2]) > math.cos(math.radians(2.0))
    assert fit.rms_m < 0.03 and fit.inliers > 10_000
