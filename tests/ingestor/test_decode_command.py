"""``spbtrack decode``: the command writes the frames the profiles promise, and fails clearly on bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.cli import main
from services.ingestor.decode_tool import read_pcd_xyz
from services.ingestor.profiles import profile_configs

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "hesai"
QT128 = FIX / "qt128" / "qt128_dual_2scans.pcap"


def test_npz_output_holds_one_array_per_frame(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "scan.npz"
    assert main(["decode", str(QT128), "--out", str(out), "--profile", "nebula"]) == 0
    assert "3 frames (1 complete)" in capsys.readouterr().out
    with np.load(out) as z:
        assert sorted(z.files) == ["frame_0000", "frame_0001", "frame_0002"]
        scan = z["frame_0001"]
    ref = read_pcd_xyz(FIX / "qt128" / "reference_nebula_scan.pcd")
    assert scan.dtype == np.float32 and scan.shape == (73_560, 4)
    assert np.abs(scan[:, :3] - ref).max() < 1e-5


def test_pcd_output_one_file_per_frame(tmp_path: Path) -> None:
    out = tmp_path / "f.pcd"
    args = ["decode", str(QT128), "--out", str(out), "--profile", "sdk", "--no-firetime", "--complete-only"]
    assert main(args) == 0
    files = sorted(tmp_path.glob("f_*.pcd"))
    assert [f.name for f in files] == ["f_0000.pcd"]
    pts = read_pcd_xyz(files[0])
    ref = np.load(FIX / "qt128" / "reference_sdk_frame1_nofiretime.npz")
    xyz = np.stack([ref["x"], ref["y"], ref["z"]], axis=1)
    assert np.abs(pts - xyz[np.any(xyz != 0, axis=1)]).max() < 1e-5


def test_options_override_the_profile(tmp_path: Path) -> None:
    out = tmp_path / "o.npz"
    assert main(["decode", str(QT128), "--out", str(out), "--profile", "nebula", "--max-range", "2.0"]) == 0
    with np.load(out) as z:
        scan = z["frame_0001"]
    assert 0 < scan.shape[0] < 73_560
    assert np.linalg.norm(scan[:, :3], axis=1).max() <= 2.0 + 1e-6


def test_bad_inputs_fail_with_a_message(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["decode", str(QT128), "--out", str(tmp_path / "x.txt")]) == 1
    assert ".npz or .pcd" in capsys.readouterr().err
    junk = tmp_path / "junk.pcap"
    junk.write_bytes(b"not a capture, but long enough for a header")
    assert main(["decode", str(junk), "--out", str(tmp_path / "x.npz")]) == 1
    assert "not a pcap" in capsys.readouterr().err
    assert main(["decode", str(tmp_path / "missing.pcap"), "--out", str(tmp_path / "x.npz")]) == 1


def test_profile_presets_and_unknown_names() -> None:
    dec, asm = profile_configs("sdk", "qt128")
    assert (dec.point_order, dec.axes, dec.dual_return_filter, asm.cut) == ("block", "hesai", False, "packet")
    dec, asm = profile_configs("nebula", "xt32", min_range_m=0.05)
    assert (dec.model, dec.firetime_correction, dec.min_range_m, asm.cut) == ("xt32", False, 0.05, "channel")
    with pytest.raises(ValueError, match="valid"):
        profile_configs("velodyne")
    with pytest.raises(ValueError, match="unknown option"):
        profile_configs("nebula", speed=3)
