"""The detection metrics, the KITTI reader, and the accuracy regression on the kit's KITTI sequence."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from shared.kitti.detect_eval import CENTRE_05, IOU3D_025, Accumulator, match_frame, summarise
from shared.kitti.sequence import KittiSequence, camera_box_to_lidar, read_calibration

REPO = Path(__file__).resolve().parents[2]


def _box(x: float, y: float) -> list[float]:
    return [x, y, 0.0, 0.9, 0.7, 1.7, 0.0]


def test_greedy_matching_takes_the_best_scored_detection_once() -> None:
    gt = np.array([_box(0, 0), _box(5, 0)])
    det = np.array([_box(0.1, 0), _box(0.2, 0), _box(9, 9), _box(5, 0.3)])
    scores = np.array([0.5, 0.9, 0.8, 0.7])
    tp, ign = match_frame(det, scores, gt, np.zeros((0, 7)), CENTRE_05)
    assert tp.tolist() == [False, True, False, True] and not ign.any()
    tp, ign = match_frame(det, scores, gt, np.array([_box(9, 9)]), CENTRE_05)
    assert ign.tolist() == [False, False, True, False]
    tp, _ = match_frame(det, scores, gt, np.zeros((0, 7)), IOU3D_025)
    assert tp.tolist() == [False, True, False, True]


def test_ap_recall_and_fp_per_frame() -> None:
    acc = Accumulator()
    # Frame 1: two GT, one found at 0.9, a false positive at 0.8; frame 2: one GT found at 0.6.
    acc.add(np.array([0.9, 0.8]), np.array([True, False]), np.zeros(2, bool), 2)
    acc.add(np.array([0.6]), np.array([True]), np.zeros(1, bool), 1)
    res = summarise(acc, CENTRE_05, (0.5, 0.85))
    assert res.points[0].recall == pytest.approx(2 / 3) and res.points[0].fp_per_frame == pytest.approx(0.5)
    assert res.points[1].recall == pytest.approx(1 / 3) and res.points[1].precision == 1.0
    # PR: (1/3, 1), (1/3, 1/2), (2/3, 2/3): envelope area = 1/3 * 1 + 1/3 * 2/3.
    assert res.ap == pytest.approx(1 / 3 + 2 / 9)
    perfect = Accumulator()
    perfect.add(np.array([0.9, 0.8]), np.array([True, True]), np.zeros(2, bool), 2)
    assert summarise(perfect, CENTRE_05, ()).ap == pytest.approx(1.0)


def test_platt_fit_recovers_a_known_calibration() -> None:
    from shared.kitti.detect_eval import fit_platt, reliability

    rng = np.random.default_rng(0)
    raw = rng.uniform(0.01, 0.99, 20_000)
    logit = np.log(raw / (1 - raw))
    truth = rng.random(raw.size) < 1.0 / (1.0 + np.exp(-(0.5 * logit - 1.0)))
    a, b = fit_platt(raw, truth)
    assert a == pytest.approx(0.5, abs=0.05) and b == pytest.approx(-1.0, abs=0.08)
    calibrated = 1.0 / (1.0 + np.exp(-(a * logit + b)))
    for mean_score, share_true, _n in reliability(calibrated, truth):
        assert abs(mean_score - share_true) < 0.05
    assert fit_platt([0.2, 0.9], [True, True]) == (1.0, 0.0)  # one class only: identity


def test_camera_box_round_trip_to_lidar(tmp_path: Path) -> None:
    calib = tmp_path / "calib.txt"
    calib.write_text(
        "P2: 700 0 600 45 0 700 170 0.2 0 0 1 0.003\n"
        "R0_rect: 1 0 0 0 1 0 0 0 1\n"
        "Tr_velo_to_cam: 0 -1 0 0 0 0 -1 -0.08 1 0 0 -0.27\n"
    )
    c = read_calibration(calib)
    # A 1.7 m person 10 m ahead of the camera, bottom at camera y = 1.65 (below the camera).
    box = camera_box_to_lidar([1.7, 0.7, 0.9, 0.0, 1.65, 10.0, 0.0], c)[0]
    assert box[0] == pytest.approx(10.27) and box[1] == pytest.approx(0.0)
    assert box[2] == pytest.approx(-(1.65 - 0.85) - 0.08)  # centre: half the height above the bottom
    assert box[6] == pytest.approx(-np.pi / 2)
    with pytest.raises(ValueError, match="calibration"):
        bad = tmp_path / "bad.txt"
        bad.write_text("P2: 1 2 3\n")
        read_calibration(bad)


@pytest.mark.kitti
@pytest.mark.slow
def test_kitti_sequence_pedestrian_recall_at_three_fp_per_frame(kit: Path, tmp_path: Path) -> None:
    """The accuracy target: pedestrian recall >= 0.7 at <= 3 false positives per frame (centre distance 0.5 m)."""
    data = kit / "data" / "kitti_seq0000"
    out = tmp_path / "det.json"
    proc = subprocess.run(
        [sys.executable, "-m", "services.detector", "eval", "detector", "--data", str(data), "--json", str(out)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(out.read_text())
    for key in ("recall", "precision", "fp_per_frame", "ap", "threshold"):
        assert 0.0 <= doc[key] <= max(1.0, doc[key] if key == "fp_per_frame" else 1.0)
        assert key + "_cyclist" in doc
    ped = doc["details"]["pedestrian_centre"]
    assert ped["n_gt"] == 22 and ped["n_frames"] == 154
    assert ped["max_recall_at_3_fp_per_frame"] >= 0.7
    assert "pedestrian by centre 0.5 m" in proc.stdout


@pytest.mark.kitti
def test_reference_detections_reproduce_the_kit_figures(kit: Path) -> None:
    """PointRCNN's file scored by our evaluator: 19 of 22 pedestrians at 2.16 FP/frame with score > 0."""
    from services.detector.eval_cli import evaluate_sequence, file_callable

    data = kit / "data" / "kitti_seq0000"
    seq = KittiSequence.open(data)
    results, _ = evaluate_sequence(seq, file_callable(seq, data / "pointrcnn_pedestrian_0000.txt"))
    acc = results["pedestrian"]["centre"]
    # A raw score of 0 maps to probability 0.5.
    at_zero = next(p for p in acc.points if p.threshold == 0.5)
    assert at_zero.tp == 19
    assert at_zero.fp_per_frame == pytest.approx(2.16, abs=0.01)
