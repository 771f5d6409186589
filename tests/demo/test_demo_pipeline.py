"""The demo as a user runs it: a short generated scene through every service over a real router, scored."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path


def test_demo_runs_the_whole_pipeline_and_meets_accuracy_floors(tmp_path: Path) -> None:
    env = dict(os.environ, SPBTRACK_CACHE_DIR=str(tmp_path / "cache"))
    out_json = tmp_path / "figures.json"
    argv = [
        sys.executable,
        "-m",
        "services",
        "demo",
        "--people",
        "5",
        "--duration",
        "8",
        "--seed",
        "4",
        "--no-dashboard",
        "--lockstep",  # each frame waits for the previous one's detections: none lost on a loaded machine
        "--run-dir",
        str(tmp_path / "run"),
        "--json",
        str(out_json),
    ]
    proc = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "people in view" in proc.stdout
    banner = next(line for line in proc.stdout.splitlines() if line.startswith("starting router"))
    assert "dashboard" not in banner and not any(ln.startswith("dashboard:") for ln in proc.stdout.splitlines())
    assert "accuracy against the ground truth" in proc.stdout
    assert "every service was shut down" in proc.stdout
    fig = json.loads(out_json.read_text())
    # Lock-step: every frame is scored, however busy the machine (real-time replay lost frames under load).
    assert fig["frames_evaluated"] >= fig["frames_total"] - 2
    # Floors with a wide margin: they catch a broken stage, not tuning.
    assert fig["recall"] >= 50.0 and fig["precision"] >= 60.0
    assert fig["mota"] >= 30.0
    assert fig["ids"] <= 10
    # The scene is cached for the next run.
    assert any((tmp_path / "cache" / "scenes").iterdir())


def test_eval_scene_lockstep_scores_every_frame(tmp_path: Path) -> None:
    scene = tmp_path / "scene"
    gen = subprocess.run(
        [
            sys.executable,
            "-m",
            "services",
            "simulate",
            "--scene",
            "office",
            "--people",
            "4",
            "--duration",
            "5",
            "--seed",
            "8",
            "--out",
            str(scene),
            "--quiet",
        ],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert gen.returncode == 0, gen.stderr[-2000:]
    out_json = tmp_path / "eval.json"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "services",
            "eval",
            "scene",
            str(scene),
            "--quiet",
            "--json",
            str(out_json),
            "--run-dir",
            str(tmp_path / "run"),
        ],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    fig = json.loads(out_json.read_text())
    assert fig["frames_evaluated"] >= fig["frames_total"] - 2, "lock-step replay must not lose frames"
    for key in ("hota", "mota", "recall", "precision", "ids", "count_error_pct"):
        assert key in fig
    # Five seconds is all background-learning time for the static sensors, so precision is not judged here.
    assert fig["recall"] >= 60.0 and fig["ids"] <= 5
