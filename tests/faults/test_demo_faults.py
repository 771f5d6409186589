"""The demo with one of its services SIGKILLed mid-run: reported on the console with the service's exit and log
tail, and a non-zero exit — never a silent "demo finished"."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tests.faults.harness import REPO_ROOT, Proc, wait_until


def _children(pid: int) -> dict[int, str]:
    """Processes whose parent is ``pid``: pid -> command line."""
    out = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            if ppid == pid:
                out[int(entry.name)] = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, ValueError, IndexError):
            continue
    return out


@pytest.fixture(scope="module")
def scene_cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A cache with the scene the demo runs (generated once for every case)."""
    cache = tmp_path_factory.mktemp("demo-cache")
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT), SPBTRACK_CACHE_DIR=str(cache))
    code = "from services.demo.cli import cached_scene; cached_scene('office', 4, 40.0, 3)"
    subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=600, capture_output=True)
    return cache


@pytest.mark.parametrize("service", ["tracker", "detect", "count", "ingest"])
def test_demo_reports_a_service_killed_mid_run(
    service: str, scene_cache: Path, tmp_path: Path, procs: list[Proc]
) -> None:
    demo = Proc(
        "demo",
        [
            "demo",
            "--people",
            "4",
            "--duration",
            "40",
            "--seed",
            "3",
            "--no-dashboard",
            "--run-dir",
            str(tmp_path / "run"),
        ],
        tmp_path,
        env={"SPBTRACK_CACHE_DIR": str(scene_cache)},
    )
    procs.append(demo.start())
    # Mid-run: the status lines are flowing, so every service is up and the replay has started.
    wait_until(lambda: demo.log_text().count("people in view") >= 3, 180, "the demo's status lines")
    word = {"tracker": " track ", "detect": " detect ", "count": " count ", "ingest": " ingest "}[service]
    victims = [pid for pid, cmd in _children(demo.pid).items() if word in cmd]
    assert len(victims) == 1, _children(demo.pid)
    os.kill(victims[0], signal.SIGKILL)
    assert demo.proc is not None
    rc = demo.proc.wait(timeout=60)
    console = demo.log_text()
    assert rc != 0, console[-3000:]
    assert "demo finished" not in console
    name = {"tracker": "tracker", "detect": "detector-0", "count": "counting", "ingest": "ingestor"}[service]
    assert f"{name} exited with code -9" in console, console[-3000:]
    assert f"{name}.log" in console  # the log tail is named
