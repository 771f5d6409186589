"""Scene scoring on hand-made ground truth: perfect tracks, an ID swap, a missed person, counting errors."""

from __future__ import annotations

import numpy as np
import pytest

from services.demo.scene_eval import RunRecord, counting_metrics, evaluate_run, tracking_metrics
from services.simulator.groundtruth import Crossing, GroundTruth, GroundTruthFrame

PERIOD_NS = 100_000_000
T0_NS = 1_767_258_000_000_000_000


def _gt(n_frames: int = 20, hidden: set[tuple[int, int]] | None = None) -> GroundTruth:
    """Two people walking apart along x, 2 m apart in y; ``hidden`` = (frame, id) with no returns."""
    frames = []
    for k in range(n_frames):
        ids = np.array([1, 2], dtype=np.int64)
        boxes = np.array([[0.1 * k, 0.0, 0.9, 0.3, 0.5, 1.8, 0.0], [0.1 * k, 2.0, 0.85, 0.3, 0.5, 1.7, 0.0]])
        hits = np.array([0 if (k, i) in (hidden or set()) else 50 for i in (1, 2)], dtype=np.int64)
        frames.append(
            GroundTruthFrame(
                frame=k,
                stamp_ns=T0_NS + k * PERIOD_NS,
                ids=ids,
                boxes=boxes,
                zones=[["room"], ["room"]],
                hits={"s1": hits},
                standing=np.zeros(2, bool),
                occupancy={"room": 2},
            )
        )
    meta = {
        "site": "office",
        "first_stamp_ns": T0_NS,
        "period_ns": PERIOD_NS,
        "lines": ["door"],
        "zones": ["room"],
        "sensors": ["s1"],
    }
    crossings = [
        Crossing(5, T0_NS + 5 * PERIOD_NS, "door", 1, "in"),
        Crossing(9, T0_NS + 9 * PERIOD_NS, "door", 2, "out"),
    ]
    return GroundTruth(meta=meta, frames=frames, crossings=crossings, people=[])


def _run_from_gt(gt: GroundTruth, noise_m: float = 0.0, swap_at: int | None = None) -> RunRecord:
    run = RunRecord()
    rng = np.random.default_rng(0)
    for fr in gt.frames:
        ids = np.array([10, 20], dtype=np.int64)
        if swap_at is not None and fr.frame >= swap_at:
            ids = ids[::-1].copy()
        boxes = fr.boxes.copy()
        boxes[:, :2] += rng.normal(0.0, noise_m, size=(2, 2)) if noise_m else 0.0
        run.tracks[fr.frame] = (ids, boxes, np.full(2, 0.9))
        run.occupancy.setdefault("room", {})[fr.frame] = 2
    return run


def test_perfect_tracks_score_full_marks() -> None:
    gt = _gt()
    fig = evaluate_run(gt, _run_from_gt(gt))
    assert fig["mota"] == pytest.approx(100.0) and fig["ids"] == 0
    assert fig["recall"] == pytest.approx(100.0) and fig["precision"] == pytest.approx(100.0)
    assert fig["hota"] == pytest.approx(100.0)
    assert fig["iou"]["mota"] == pytest.approx(100.0)
    assert fig["zone_occupancy_mae"] == {"room": 0.0}


def test_an_id_swap_counts_two_switches() -> None:
    gt = _gt()
    fig = tracking_metrics(gt, _run_from_gt(gt, swap_at=10), "distance")
    assert fig["ids"] == 2
    assert fig["mota"] == pytest.approx(100.0 * (1 - 2 / 40))


def test_distance_matching_tolerates_noise_that_iou_does_not() -> None:
    gt = _gt()
    run = _run_from_gt(gt, noise_m=0.2)
    assert tracking_metrics(gt, run, "distance")["recall"] > 95.0
    assert tracking_metrics(gt, run, "iou")["recall"] < 60.0


def test_missed_and_hidden_people() -> None:
    gt = _gt(hidden={(k, 2) for k in range(10, 20)})
    run = _run_from_gt(gt)
    for k in range(10, 20):  # the tracker lost person 2 while hidden: not a miss, since no sensor saw them
        ids, boxes, scores = run.tracks[k]
        run.tracks[k] = (ids[:1], boxes[:1], scores[:1])
    fig = tracking_metrics(gt, run, "distance")
    assert fig["fn"] == 0 and fig["num_gt"] == 30
    del run.tracks[3]  # a frame with no output at all: both people missed
    assert tracking_metrics(gt, run, "distance")["fn"] == 2


def test_count_error_per_line_and_direction() -> None:
    gt = _gt()
    run = RunRecord(crossings=[("door", "in"), ("door", "in"), ("door", "out")])
    fig = counting_metrics(gt, run)
    assert fig["lines"]["door"] == {"true_in": 1, "counted_in": 2, "true_out": 1, "counted_out": 1}
    assert fig["count_error_pct"] == pytest.approx(50.0)
    assert counting_metrics(gt, RunRecord(crossings=[("door", "out"), ("door", "in")]))["count_error_pct"] == 0.0
