"""The offline scene evaluation: a short generated scene through the same cores in one process, scored."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.demo.offline import SensorDetections, run_offline, track_and_count
from shared.config import load_site
from tests.conftest import OfflineScene


@pytest.fixture
def scene(offline_scene: OfflineScene) -> Path:
    return offline_scene.scene


def test_offline_run_meets_floors_and_is_deterministic(offline_scene: OfflineScene) -> None:
    cache = offline_scene.cache
    first = offline_scene.result  # computed (detections cached) once per session
    fig = first.figures
    # Floors below the measured figures (MOTA 57.9, recall 94.7, precision 72.0, IDS 0, 1 of 1 crossing counted;
    # the whole 8 s fall in the background model's learning period, so furniture costs precision): they catch a
    # broken stage or a large regression, not tuning.
    assert fig["frames_evaluated"] >= fig["frames_total"] - 2
    assert fig["recall"] >= 85.0
    assert fig["precision"] >= 62.0
    assert fig["mota"] >= 45.0
    assert fig["ids"] <= 3
    assert fig["count_error_pct"] <= 50.0
    # One cached file per sensor; the second run reads them and scores exactly the same.
    assert len(list(cache.glob("*.npz"))) == len(load_site(offline_scene.scene / "site.yaml").sensors)
    second = run_offline(offline_scene.scene, cache_dir=cache)
    assert json.dumps(second.figures, sort_keys=True) == json.dumps(fig, sort_keys=True)


def test_cached_detections_round_trip(offline_scene: OfflineScene) -> None:
    res = offline_scene.result
    for sensor, det in res.detections.items():
        path = next(offline_scene.cache.glob(f"{sensor}-*.npz"))
        back = SensorDetections.load(path, sensor)
        assert back.stamps_ns == det.stamps_ns
        assert [len(b) for b in back.boxes] == [len(b) for b in det.boxes]
        assert all((a == b).all() for a, b in zip(back.scores, det.scores, strict=True))
        assert all((a == b).all() for a, b in zip(back.boxes, det.boxes, strict=True))


def test_tracking_without_detections_publishes_no_active_tracks(scene: Path) -> None:
    site = load_site(scene / "site.yaml")
    empty = {s.id: SensorDetections(s.id) for s in site.sensors}
    frames, events, _ = track_and_count(site, empty)
    assert frames == [] and events == []


def test_cli_offline_writes_the_figures(offline_scene: OfflineScene, tmp_path: Path) -> None:
    from services.cli import main

    out = tmp_path / "fig.json"
    scene, cache = str(offline_scene.scene), str(offline_scene.cache)
    code = main(["eval", "scene", scene, "--offline", "--cache-dir", cache, "--json", str(out)])
    assert code == 0
    fig = json.loads(out.read_text())
    assert {"mota", "hota", "ids", "recall", "precision", "count_error_pct"} <= set(fig)
    assert fig == json.loads(json.dumps(offline_scene.result.figures))  # the CLI runs the same pipeline
