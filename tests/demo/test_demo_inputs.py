"""``spbtrack demo`` on a recording that cannot be replayed: a clear message naming the file, a non-zero exit, soon."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[2]


def _demo(tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT), SPBTRACK_CACHE_DIR=str(tmp_path / "cache"))
    argv = [sys.executable, "-m", "services", "demo", "--no-dashboard", "--run-dir", str(tmp_path / "run"), *args]
    # Generous: the point is that it does not run the whole pipeline and then say "finished".
    return subprocess.run(argv, env=env, capture_output=True, text=True, timeout=120, cwd=tmp_path)


def _random_bytes(path: Path) -> Path:
    path.write_bytes(os.urandom(64 * 1024))
    return path


@pytest.mark.parametrize(
    "case",
    ["missing-pcap", "random-pcap", "empty-pcap", "missing-kitti", "empty-kitti", "bad-kitti-bin", "pcap-as-folder"],
)
def test_demo_on_a_bad_recording_fails_loudly(tmp_path: Path, case: str) -> None:
    if case == "missing-pcap":
        target = tmp_path / "missing.pcap"
        proc = _demo(tmp_path, "--pcap", str(target))
    elif case == "random-pcap":
        target = _random_bytes(tmp_path / "noise.pcap")
        proc = _demo(tmp_path, "--pcap", str(target))
    elif case == "empty-pcap":
        target = tmp_path / "empty.pcap"
        target.write_bytes(b"")
        proc = _demo(tmp_path, "--pcap", str(target))
    elif case == "pcap-as-folder":
        target = tmp_path / "folder.pcap"
        target.mkdir()
        proc = _demo(tmp_path, "--pcap", str(target))
    elif case == "missing-kitti":
        target = tmp_path / "no-such-kitti"
        proc = _demo(tmp_path, "--kitti-dir", str(target))
    elif case == "empty-kitti":
        target = tmp_path / "kitti"
        target.mkdir()
        proc = _demo(tmp_path, "--kitti-dir", str(target))
    else:
        target = tmp_path / "kitti"
        target.mkdir()
        (target / "000000.bin").write_bytes(b"\x00" * 10)
        proc = _demo(tmp_path, "--kitti-dir", str(target))
    console = proc.stdout + proc.stderr
    assert proc.returncode != 0, console[-2000:]
    assert target.name in proc.stderr, console[-2000:]
    assert "demo finished" not in console
    assert "starting router" not in console, "the input was not checked before the services were started"
