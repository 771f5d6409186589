"""Unusable recordings: ``spbtrack ingest`` and ``spbtrack decode`` name the file and exit non-zero at once;
``decode`` reports a truncated capture and its drops."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from services.cli import main
from services.ingestor.sources import RecordingError, check_recording
from shared.config import KittiSource, PcapSource

REPO = Path(__file__).resolve().parents[2]
QT128 = REPO / "tests" / "fixtures" / "hesai" / "qt128" / "qt128_dual_2scans.pcap"


def _random_file(path: Path) -> Path:
    path.write_bytes(os.urandom(4096))
    return path


def _truncated(path: Path) -> Path:
    data = QT128.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3 + 7])  # cut inside a record
    return path


def _ingest(tmp_path: Path, source: dict[str, object], model: str = "qt128") -> subprocess.CompletedProcess[str]:
    site = tmp_path / "site.yaml"
    site.write_text(yaml.safe_dump({"site": "lab", "sensors": [{"id": "a", "model": model, "source": source}]}))
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    # no router on this port: the recording must be refused before any connection attempt
    argv = [sys.executable, "-m", "services", "ingest", "--site", str(site), "--connect", "tcp/127.0.0.1:9"]
    return subprocess.run(argv, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("kind", ["missing", "random", "empty_dir", "bad_kitti"])
def test_ingest_refuses_an_unusable_recording_with_the_file_named(tmp_path: Path, kind: str) -> None:
    if kind == "missing":
        path, source, model = tmp_path / "missing.pcap", {"kind": "pcap", "path": "missing.pcap"}, "qt128"
    elif kind == "random":
        path = _random_file(tmp_path / "noise.pcap")
        source, model = {"kind": "pcap", "path": str(path)}, "qt128"
    elif kind == "empty_dir":
        path = tmp_path / "frames"
        path.mkdir()
        source, model = {"kind": "kitti", "path": str(path)}, "kitti"
    else:
        path = tmp_path / "frames"
        path.mkdir()
        (path / "000000.bin").write_bytes(b"\0" * 7)
        source, model = {"kind": "kitti", "path": str(path)}, "kitti"
    t0 = time.monotonic()
    done = _ingest(tmp_path, source, model)
    assert done.returncode != 0, done.stderr
    assert path.name in done.stderr, done.stderr
    assert time.monotonic() - t0 < 60  # within seconds (generous for a loaded machine)


def test_check_recording_accepts_a_good_capture_and_names_a_bad_one(tmp_path: Path) -> None:
    check_recording(PcapSource(path=QT128))
    with pytest.raises(RecordingError, match=r"noise\.pcap"):
        check_recording(PcapSource(path=_random_file(tmp_path / "noise.pcap")))
    with pytest.raises(RecordingError, match="no UDP datagrams"):
        check_recording(PcapSource(path=QT128, udp_port=1))
    with pytest.raises(RecordingError, match="nowhere"):
        check_recording(KittiSource(path=tmp_path / "nowhere"))
    assert issubclass(RecordingError, ValueError)


def test_decode_names_a_random_bytes_file_and_fails(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _random_file(tmp_path / "noise.pcap")
    assert main(["decode", str(path), "--out", str(tmp_path / "x.npz")]) != 0
    err = capsys.readouterr().err
    assert "noise.pcap" in err and "not a pcap file" in err
    assert main(["decode", str(tmp_path / "gone.pcap"), "--out", str(tmp_path / "x.npz")]) != 0
    assert "gone.pcap" in capsys.readouterr().err


def test_decode_reports_truncation_and_drops(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _truncated(tmp_path / "cut.pcap")
    assert main(["decode", str(path), "--out", str(tmp_path / "x.npz")]) == 0  # what is there is decoded
    captured = capsys.readouterr()
    assert "drops: none" not in captured.out
    assert "truncated=1" in captured.out
    assert "cut.pcap" in captured.err and "truncated" in captured.err
