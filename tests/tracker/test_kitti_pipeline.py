"""End to end on a tiny KITTI-format folder written here (no sequences.tsv): read, track, project, score."""

from __future__ import annotations

import json
from pathlib import Path

from services.cli import main as cli_main
from services.tracker.kitti.command import TABLE_KEYS
from services.tracker.kitti.run import run_kitti
from tests.kitti.test_track_eval import CALIB_TEXT


def write_folder(root: Path, n_frames: int = 30) -> None:
    for sub in ("calib", "labels", "detections_pointrcnn_pedestrian"):
        (root / sub).mkdir(parents=True)
    (root / "calib" / "0000.txt").write_text(CALIB_TEXT + "\n")
    labels, dets = [], []
    for f in range(n_frames):
        for pid, (x0, z) in enumerate(((-3.0, 12.0), (2.0, 15.0))):
            x = x0 + 0.12 * f  # walking right at 1.2 m/s
            h, w, ln, y, ry = 1.75, 0.6, 0.8, 1.65, 0.0
            labels.append(f"{f} {pid} Pedestrian 0 0 0 500 150 540 250 {h} {w} {ln} {x:.3f} {y} {z} {ry}")
            dets.append(f"{f},1,500,150,540,250,3.0,{h},{w},{ln},{x + 0.02:.3f},{y},{z - 0.02},{ry},0")
        labels.append(f"{f} -1 DontCare -1 -1 -10 0 0 20 20 -1000 -1000 -1000 -10 -1 -1 -1")
    # A clutter detection far to the side in a few frames: a false positive of low score.
    dets += [f"{f},1,0,0,10,10,-0.5,1.7,0.6,0.8,8.0,1.6,20.0,0.0,0" for f in range(0, 6)]
    (root / "labels" / "0000.txt").write_text("\n".join(labels) + "\n")
    (root / "detections_pointrcnn_pedestrian" / "0000.txt").write_text("\n".join(dets) + "\n")


def test_tiny_folder_tracks_perfectly(tmp_path: Path) -> None:
    write_folder(tmp_path)
    run = run_kitti(tmp_path, ["0000"], 10)
    m = run.metrics
    assert m["ids"] == 0
    assert m["mota"] > 95.0 and m["recall"] > 95.0
    assert m["motp"] > 80.0
    lines = run.results["0000"]
    ids = {int(ln.split()[1]) for ln in lines}
    assert len(ids) >= 2
    cols = lines[0].split()
    assert len(cols) == 18 and cols[2] == "Pedestrian"
    x1, y1, x2, y2 = map(float, cols[6:10])
    assert 0 <= x1 < x2 <= 1241 and 0 <= y1 < y2 <= 374
    assert y2 - y1 > 25  # a real projected 2D box, not -1s


def test_cli_writes_json_and_results(tmp_path: Path) -> None:
    data = tmp_path / "kitti"
    write_folder(data)
    out = tmp_path / "m.json"
    res = tmp_path / "res"
    code = cli_main(["eval", "kitti", "--data", str(data), "--hz", "5", "--json", str(out), "--results", str(res)])
    assert code == 0
    m = json.loads(out.read_text())
    assert set(TABLE_KEYS) <= set(m) and m["hz"] == 5
    assert (res / "0000.txt").read_text().strip()
    assert cli_main(["eval", "kitti", "--data", str(tmp_path / "missing")]) == 2
