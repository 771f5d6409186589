"""The decoder reproduces the reference drivers' output on real captures (fixtures in tests/fixtures/hesai)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.ingestor.decode_tool import decode_capture, read_pcd_xyz

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "hesai"
QT128_PCAP = FIX / "qt128" / "qt128_dual_2scans.pcap"


def test_qt128_nebula_profile_reproduces_reference_scan() -> None:
    frames, ingestor = decode_capture(QT128_PCAP, "nebula")
    ref = read_pcd_xyz(FIX / "qt128" / "reference_nebula_scan.pcd")
    assert ref.shape == (73_560, 3)
    # frame 0 is the partial first turn, frame 1 the full scan nebula publishes during the 2nd message
    assert [f.complete for f in frames] == [False, True, False]
    scan = frames[1].points
    assert scan.shape == (73_560, 4)
    assert np.abs(scan[:, :3] - ref).max() < 1e-5
    assert ingestor.counters.drops == {}
    assert ingestor.counters.lost_packets == 0
    assert ingestor.counters.packets == 1800


def test_qt128_sdk_profile_reproduces_sdk_frame_without_firetime() -> None:
    frames, _ = decode_capture(QT128_PCAP, "sdk", firetime_correction=False)
    ref = np.load(FIX / "qt128" / "reference_sdk_frame1_nofiretime.npz")
    xyz = np.stack([ref["x"], ref["y"], ref["z"]], axis=1)
    nonzero = np.any(xyz != 0, axis=1)
    frame = frames[1]
    assert frame.complete
    assert frame.n_packets == 900  # packets 873..1772, as the SDK cut them
    assert frame.points.shape[0] == int(nonzero.sum()) == 168_562
    assert np.abs(frame.points[:, :3] - xyz[nonzero]).max() < 1e-5
    np.testing.assert_array_equal(frame.ring, ref["ring"][nonzero])
    np.testing.assert_array_equal(frame.points[:, 3], ref["intensity"][nonzero].astype(np.float32))


def test_qt128_sdk_zero_slots_give_every_slot() -> None:
    frames, _ = decode_capture(QT128_PCAP, "sdk", firetime_correction=False, emit_zero_slots=True)
    ref = np.load(FIX / "qt128" / "reference_sdk_frame1_nofiretime.npz")
    xyz = np.stack([ref["x"], ref["y"], ref["z"]], axis=1)
    assert frames[1].points.shape[0] == 230_400
    assert np.abs(frames[1].points[:, :3] - xyz).max() < 1e-5


def test_firetime_moves_points_by_the_expected_azimuth() -> None:
    off, _ = decode_capture(QT128_PCAP, "sdk", firetime_correction=False)
    on, _ = decode_capture(QT128_PCAP, "sdk", firetime_correction=True)
    a, b = off[1].points, on[1].points
    assert a.shape == b.shape
    az_a = np.degrees(np.arctan2(a[:, 0], a[:, 1]))
    az_b = np.degrees(np.arctan2(b[:, 0], b[:, 1]))
    shift = (az_b - az_a + 180.0) % 360.0 - 180.0
    far = np.hypot(a[:, 0], a[:, 1]) > 1.0
    # 0.6 .. 100.52 us of firing delay at ~600 rpm: +0.002 .. +0.362 deg, never negative
    assert shift[far].min() > 0.001
    assert shift[far].max() < 0.37
    np.testing.assert_allclose(np.linalg.norm(a[:, :3], axis=1), np.linalg.norm(b[:, :3], axis=1), atol=1e-5)


def test_default_profile_uses_the_contract_sensor_frame() -> None:
    native, _ = decode_capture(QT128_PCAP, "nebula")
    sensor, _ = decode_capture(QT128_PCAP, "default", firetime_correction=False, min_range_m=0.3)
    a, b = native[1].points, sensor[1].points
    assert a.shape == b.shape
    # x forward = Hesai +y (azimuth 0), y left = -(Hesai x)
    np.testing.assert_allclose(b[:, 0], a[:, 1], atol=1e-6)
    np.testing.assert_allclose(b[:, 1], -a[:, 0], atol=1e-6)
    np.testing.assert_allclose(b[:, 2], a[:, 2], atol=1e-6)


@pytest.mark.parametrize(
    ("model", "min_range_m", "max_range_m"),
    [("xt32", 0.05, 120.0), ("qt64", 0.1, 60.0)],
)
def test_other_models_match_nebula_reference(model: str, min_range_m: float, max_range_m: float) -> None:
    """XT32 and QT64 with nebula's decoder-test settings (their min/max range) match its reference scans."""
    pcap = FIX / model / f"{model}.pcap"
    ref = read_pcd_xyz(FIX / model / "reference_nebula_scan.pcd")
    frames, ingestor = decode_capture(pcap, "nebula", min_range_m=min_range_m, max_range_m=max_range_m)
    assert ingestor.counters.drops == {}
    assert ingestor.counters.lost_packets == 0
    # the reference is the 4th scan of the recording (the first one starts mid-turn)
    scan = frames[3]
    assert scan.complete
    assert scan.points.shape[0] == ref.shape[0]
    assert np.abs(scan.points[:, :3] - ref).max() < 1e-5
