"""``spbtrack calibrate --align`` end to end: simulated QT128 pcaps on disk, the real command in its own process, and
the whole offline pipeline (ingest, detect, fuse, track) run with the poses it printed.

The scene is the simulator's office with people walking (so the static-background filter matters), recorded by two
sensors; the rough site config has the east sensor 9 deg and 0.9 m off, 15 cm too high and 1.5 deg tilted.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from services.demo.offline import run_offline
from services.simulator.generate import SimulationOptions, generate
from services.simulator.groundtruth import load_ground_truth
from shared.calibration.align import pose_errors
from shared.config import load_site
from shared.geometry import Pose

# Each test records simulated pcaps and runs the command in its own process (tens of seconds).
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
ROUGH_EAST: dict[str, Any] = {"position_m": [17.4, 7.7, 2.85], "rotation_deg": [1.0, 8.5, -171.0]}


def _spbtrack(*argv: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-m", "services", *argv], cwd=cwd, env=env, capture_output=True, text=True, timeout=600
    )


def _with_pose(site_yaml: Path, out: Path, sensor: str, pose: dict[str, Any]) -> Path:
    raw = yaml.safe_load(site_yaml.read_text(encoding="utf-8"))
    for s in raw["sensors"]:
        if s["id"] == sensor:
            s["pose"] = pose
    out.write_text(yaml.safe_dump(raw, sort_keys=False), encoding="utf-8")
    return out


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("align_office")
    generate(SimulationOptions(scene="office", people=5, duration_s=8.0, seed=3), out, progress=None, workers=1)
    return out


@pytest.fixture(scope="module")
def aligned(scene: Path) -> tuple[subprocess.CompletedProcess[str], Path, Path]:
    """The real command on the pcaps with the rough config; returns its run, the rough and the aligned config."""
    rough = _with_pose(scene / "site.yaml", scene / "rough.yaml", "qt_east", ROUGH_EAST)
    out = scene / "aligned.yaml"
    proc = _spbtrack("calibrate", "--align", "--config", str(rough), str(scene), "--out", str(out), cwd=scene)
    return proc, rough, out


def test_cli_recovers_the_poses_from_recorded_pcaps(
    scene: Path, aligned: tuple[subprocess.CompletedProcess[str], Path, Path]
) -> None:
    proc, rough, out = aligned
    assert proc.returncode == 0, proc.stderr
    truth = {s.id: s.pose.to_pose() for s in load_site(scene / "site.yaml").sensors}
    start = {s.id: s.pose.to_pose() for s in load_site(rough).sensors}
    assert pose_errors(start["qt_east"], truth["qt_east"])["yaw_deg"] > 8.5
    # stdout is YAML (comments and one pose block per sensor, ready to paste).
    printed = yaml.safe_load(proc.stdout)
    assert set(printed) == {"qt_west", "qt_east"}
    assert "residual rms" in proc.stdout and "mutual" in proc.stdout
    for sid, block in printed.items():
        est = Pose(tuple(block["pose"]["position_m"]), tuple(block["pose"]["rotation_deg"]))
        err = pose_errors(est, truth[sid])
        assert err["yaw_deg"] <= 0.5 and err["xy_m"] <= 0.05, (sid, err)
        assert err["height_m"] <= 0.03 and err["roll_deg"] <= 0.3 and err["pitch_deg"] <= 0.3, (sid, err)
    # --out is a valid site config with those poses, everything else kept.
    site = load_site(out)
    assert [s.id for s in site.sensors] == ["qt_west", "qt_east"] and site.lines and site.zones
    for s in site.sensors:
        assert pose_errors(s.pose.to_pose(), truth[s.id])["xy_m"] <= 0.05


def test_cli_fails_clearly_when_the_sensors_do_not_overlap(scene: Path) -> None:
    """A rough pose 40 deg and 5 m off, with no yaw search: no common walls found, exit 1 and a message."""
    far = {"position_m": [13.0, 4.0, 2.7], "rotation_deg": [0.0, 10.0, 140.0]}
    rough = _with_pose(scene / "site.yaml", scene / "far.yaml", "qt_east", far)
    pcaps = [f"qt_west={scene / 'pcap' / 'qt_west.pcap'}", f"qt_east={scene / 'pcap' / 'qt_east.pcap'}"]
    proc = _spbtrack("calibrate", "--align", "--config", str(rough), *pcaps, "--yaw-search-deg", "0", cwd=scene)
    assert proc.returncode == 1
    assert "qt_east" in proc.stderr and "overlap too small" in proc.stderr
    assert "1 of 2 sensors not aligned" in proc.stderr


def test_cli_usage_errors(scene: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Bad arguments: exit 2 and a message (run in-process: no recording is decoded)."""
    from services.cli import main as spbtrack

    site = str(scene / "site.yaml")
    assert spbtrack(["calibrate", "--align", str(tmp_path)]) == 2
    assert "--config" in capsys.readouterr().err
    assert spbtrack(["calibrate", "--align", "--config", site, "nobody=x.pcap"]) == 2
    assert "no sensor 'nobody'" in capsys.readouterr().err
    assert spbtrack(["calibrate", "--align", "--config", site, f"qt_west={tmp_path / 'missing.pcap'}"]) == 2
    assert "not found" in capsys.readouterr().err
    assert spbtrack(["calibrate", "--align", "--config", site, f"qt_west={scene / 'pcap' / 'qt_west.pcap'}"]) == 2
    assert "two or more sensors" in capsys.readouterr().err
    assert spbtrack(["calibrate", str(scene / "pcap" / "qt_west.pcap"), str(scene / "pcap" / "qt_east.pcap")]) == 2
    assert "several only with --align" in capsys.readouterr().err
    junk = tmp_path / "qt_east.pcap"
    junk.write_bytes(b"not a capture at all")
    assert spbtrack(["calibrate", "--align", "--config", site, str(scene / "pcap" / "qt_west.pcap"), str(junk)]) == 1
    err = capsys.readouterr().err
    assert "alignment failed" in err and str(junk) in err and "pcap global header" in err


def test_a_walker_keeps_one_identity_with_the_aligned_poses(
    scene: Path, aligned: tuple[subprocess.CompletedProcess[str], Path, Path], tmp_path: Path
) -> None:
    """The offline pipeline with the printed poses tracks everyone with one identity; with the rough poses the
    east sensor's boxes land beside the west sensor's, and tracks split and switch."""
    proc, rough, out = aligned
    assert proc.returncode == 0, proc.stderr
    gt = load_ground_truth(scene)
    # The premise: someone walks at least 3 m through the overlap, seen by both sensors all along.
    walked = {}
    for fr in gt.frames:
        both = (fr.hits["qt_west"] >= 10) & (fr.hits["qt_east"] >= 10)
        for pid, xy in zip(fr.ids[both], fr.boxes[both, :2], strict=True):
            walked.setdefault(int(pid), []).append(xy)
    assert max(float(np.linalg.norm(np.ptp(np.array(v), axis=0))) for v in walked.values()) > 3.0

    cache = tmp_path / "cache"
    good = run_offline(scene, site=load_site(out), cache_dir=cache).figures
    bad = run_offline(scene, site=load_site(rough), cache_dir=cache).figures
    assert good["ids"] == 0, good
    assert bad["ids"] >= 2, bad
    assert good["hota"] > bad["hota"] + 10.0 and good["precision"] > bad["precision"] + 10.0
