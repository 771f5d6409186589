"""The simulator's realism report (services/simulator/realism.py) and ``spbtrack simulate --compare-real``."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from services.simulator.realism import (
    RoomFit,
    compare_real,
    fit_noise,
    fit_planes,
    fit_room,
    robust_sigma,
    scan_stats,
    simulated_scan,
)
from shared.sim.render import QT128_FITTED_NOISE, NoiseOptions

REPO_ROOT = Path(__file__).resolve().parents[2]
KIT = Path(os.environ.get("SPBTRACK_KIT_DIR", str(REPO_ROOT.parent / "shared")))
REAL = KIT / "data" / "hesai" / "qt128" / "qt128_dual_2scans.pcap"
CLEAN = NoiseOptions(
    range_sigma_m=0.0, dropout_probability=0.0, dark_dropout_probability=0.0, grazing_dropout_probability=0.0
)
ROOM = RoomFit(
    size_m=(7.0, 5.0, 3.0),
    sensor_position_m=(2.5, 2.0, 1.2),
    sensor_rotation_deg=(0.0, 4.0, 20.0),
    floor_reflectivity=25,
    wall_reflectivity=55,
    ceiling_reflectivity=70,
)


def test_robust_sigma_and_plane_fit_recover_known_noise() -> None:
    rng = np.random.default_rng(3)
    assert robust_sigma(rng.normal(0.0, 0.02, 20000)) == pytest.approx(0.02, rel=0.05)
    floor = np.c_[rng.uniform(-4, 4, (6000, 2)), rng.normal(-1.0, 0.01, 6000)]
    wall = np.c_[rng.normal(3.0, 0.01, 4000), rng.uniform(-4, 4, 4000), rng.uniform(-1, 2, 4000)]
    planes = fit_planes(np.concatenate([floor, wall]), min_points=1000)
    assert len(planes) >= 2
    big, second = planes[0], planes[1]
    assert abs(big.normal[2]) > 0.999 and abs(abs(big.offset) - 1.0) < 0.01 and len(big.inliers) > 5500
    assert abs(second.normal[0]) > 0.999 and abs(abs(second.offset) - 3.0) < 0.01


def test_a_generated_room_is_decoded_slot_by_slot_and_refitted() -> None:
    scan = simulated_scan(ROOM, CLEAN)
    assert len(scan.channel) == 900 * 96  # every fired slot of a 10 Hz rotation, once
    stats = scan_stats(scan)
    assert stats.missing_fraction < 0.001  # a closed box returns every beam
    assert stats.dual_separated_fraction == 0.0  # no person outline: both echoes agree
    assert max(s for s in stats.plane_sigma_m if np.isfinite(s)) < 0.003  # the 4 mm range unit only
    fit = fit_room(scan)
    assert fit.sensor_position_m[2] == pytest.approx(1.2, abs=0.03)
    assert fit.size_m[2] == pytest.approx(3.0, abs=0.05)
    assert sorted(fit.size_m[:2]) == pytest.approx([5.0, 7.0], abs=0.3)
    assert abs(fit.sensor_rotation_deg[0]) + abs(fit.sensor_rotation_deg[1]) == pytest.approx(4.0, abs=0.5)
    assert fit.floor_reflectivity == pytest.approx(25, abs=2)


def test_range_noise_and_dropout_are_measured_as_rendered() -> None:
    noisy = scan_stats(simulated_scan(ROOM, CLEAN.model_copy(update={"range_sigma_m": 0.02})))
    sig = [s for s in noisy.plane_sigma_m if np.isfinite(s)]
    assert np.median(sig) == pytest.approx(0.02, rel=0.1)  # along the beam, whatever the incidence
    lossy = scan_stats(simulated_scan(ROOM, CLEAN.model_copy(update={"dropout_probability": 0.05})))
    assert lossy.missing_fraction == pytest.approx(0.05, abs=0.005)
    fitted = fit_noise(lossy, scan_stats(simulated_scan(ROOM, CLEAN)), NoiseOptions())
    assert fitted.dropout_probability == pytest.approx(0.05, abs=0.005)


@pytest.mark.skipif(not REAL.is_file(), reason="the kit's real QT128 capture is not here")
def test_the_fitted_noise_is_what_the_real_capture_gives() -> None:
    rep = compare_real(REAL)
    assert 0.0 < rep.real.missing_fraction < 0.1
    assert rep.real.dual_separated_fraction > 0.01  # real furniture edges give two echoes
    after = rep.noise_after
    assert after.range_sigma_m == pytest.approx(QT128_FITTED_NOISE.range_sigma_m, abs=1e-4)
    assert after.dropout_probability == pytest.approx(QT128_FITTED_NOISE.dropout_probability, abs=1e-4)
    assert after.intensity_sigma == pytest.approx(QT128_FITTED_NOISE.intensity_sigma, abs=0.01)
    # The fit moves the generated room's missing returns to the real ones.
    assert abs(rep.after.missing_fraction - rep.real.missing_fraction) < abs(
        rep.before.missing_fraction - rep.real.missing_fraction
    )


def _simulate(tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    argv = [sys.executable, "-m", "services", "simulate", *args]
    return subprocess.run(argv, env=env, capture_output=True, text=True, timeout=300, cwd=tmp_path)


def test_compare_real_refuses_what_is_not_a_dual_qt128_capture(tmp_path: Path) -> None:
    proc = _simulate(tmp_path, "--compare-real", str(tmp_path / "missing.pcap"))
    assert proc.returncode == 2 and "missing.pcap" in proc.stderr
    noise = tmp_path / "noise.pcap"
    noise.write_bytes(os.urandom(4096))
    proc = _simulate(tmp_path, "--compare-real", str(noise))
    assert proc.returncode == 2 and "noise.pcap" in proc.stderr
    proc = _simulate(tmp_path)
    assert proc.returncode == 2 and "--out is required" in proc.stderr


@pytest.mark.skipif(not REAL.is_file(), reason="the kit's real QT128 capture is not here")
def test_compare_real_prints_the_report_and_writes_json(tmp_path: Path) -> None:
    proc = _simulate(tmp_path, "--compare-real", str(REAL), "--json", str(tmp_path / "r.json"))
    assert proc.returncode == 0, proc.stderr[-2000:]
    for what in ("missing returns", "per-channel return fraction", "range noise on planes", "reflectivity", "dual"):
        assert what in proc.stdout
    doc = json.loads((tmp_path / "r.json").read_text())
    assert set(doc) >= {"room", "real", "before", "after", "noise_before", "noise_after"}
    assert len(doc["real"]["channel_return_fraction"]["per_channel"]) == 128
