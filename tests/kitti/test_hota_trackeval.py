"""HOTA kept equal to TrackEval's: its HOTA class is fed the same per-frame 3D-IoU matrices as ours.

``hota_inputs`` builds, per sequence, the ids and similarity matrices after the KITTI ignore rules; our
``hota_counts`` and TrackEval's ``HOTA.eval_sequence`` / ``combine_sequences`` must then agree on HOTA, DetA,
AssA and LocA to 1e-9, per sequence and combined: on synthetic sequences with switches, misses, false positives,
ignored ground truth and partial overlaps, and on the kit's val split (skipped without the kit).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from services.tracker.core import TrackerConfig
from services.tracker.kitti.run import list_sequences, load_sequence, read_results, sequence_data, track_sequence
from shared.kitti.track_eval import FrameData, SequenceData, evaluate, hota_inputs, hota_metrics
from shared.mot.hota import HotaCounts, hota_counts
from tests.kitti.test_track_eval import box

trackeval = pytest.importorskip("trackeval", reason="TrackEval is a dev dependency (pip install -e '.[dev]')")

FIELDS = {"hota": "HOTA", "deta": "DetA", "assa": "AssA", "loca": "LocA"}
TOL = 1e-9


def trackeval_figures(seqs: list[SequenceData]) -> tuple[dict[str, dict[str, float]], dict[str, float]]:
    """TrackEval's per-sequence and combined figures (means over alphas) on our inputs."""
    metric = trackeval.metrics.HOTA()
    per: dict[str, dict[str, Any]] = {}
    for seq, h in zip(seqs, hota_inputs(seqs), strict=True):
        per[seq.name] = metric.eval_sequence(h.as_trackeval())
    combined = metric.combine_sequences(per)

    def means(res: dict[str, Any]) -> dict[str, float]:
        return {ours: float(np.mean(res[theirs])) for ours, theirs in FIELDS.items()}

    return {k: means(v) for k, v in per.items()}, means(combined)


def assert_equal_to_trackeval(seqs: list[SequenceData], through_evaluate: bool = True) -> None:
    te_per, te_all = trackeval_figures(seqs)
    for seq, h in zip(seqs, hota_inputs(seqs), strict=True):
        ours = hota_counts(h).figures()
        for key in FIELDS:
            assert ours[key] == pytest.approx(te_per[seq.name][key], abs=TOL), (seq.name, key)
    ours_all = hota_metrics(seqs)
    for key in FIELDS:
        assert ours_all[key] == pytest.approx(te_all[key], abs=TOL), key
    if not through_evaluate:
        return
    # The same figures reach the evaluation output (percent), total and per sequence.
    m = evaluate(seqs, per_sequence=True)
    for key in FIELDS:
        assert m[key] == pytest.approx(100 * te_all[key], abs=100 * TOL), key
        for seq in seqs:
            assert m["sequences"][seq.name][key] == pytest.approx(100 * te_per[seq.name][key], abs=100 * TOL)


def synthetic_sequence(name: str, seed: int, n_frames: int = 40) -> SequenceData:
    """People on a line with jittered tracker boxes, an identity swap, misses, clutter and ignored ground truth."""
    rng = np.random.default_rng(seed)
    frames: list[FrameData] = []
    for f in range(n_frames):
        gt_x = [0.0 + 0.05 * f, 3.0 - 0.03 * f, 8.0]
        gt_ids = [1, 2, 3]
        ignored = [False, False, f % 7 == 0]
        trk_ids: list[int] = []
        trk_x: list[float] = []
        for k, x in enumerate(gt_x):
            if rng.random() < 0.15:
                continue  # missed
            tid = 10 + k if not (k < 2 and f >= n_frames // 2) else 11 - k  # tracks 10 and 11 swap half-way
            trk_ids.append(tid)
            trk_x.append(x + rng.normal(0.0, 0.15))
        if rng.random() < 0.3:
            trk_ids.append(50 + f % 3)  # clutter
            trk_x.append(20.0 + rng.normal(0.0, 1.0))
        heights = [100.0] * len(trk_ids)
        if f % 9 == 0 and trk_ids:
            heights[-1] = 20.0  # a small box: ignored when unmatched
        frames.append(
            FrameData(
                gt_ids=np.array(gt_ids, dtype=np.int64),
                gt_ignored=np.array(ignored, dtype=bool),
                gt_boxes=np.array([box(x) for x in gt_x]).reshape(-1, 7),
                dc_boxes=np.zeros((0, 4)),
                trk_ids=np.array(trk_ids, dtype=np.int64),
                trk_boxes=np.array([box(x) for x in trk_x]).reshape(-1, 7),
                trk_box2d=np.array([[100.0, 100.0, 150.0, 100.0 + h] for h in heights]).reshape(-1, 4),
                trk_scores=rng.uniform(0.2, 1.0, len(trk_ids)),
            )
        )
    return SequenceData(name, frames)


@pytest.mark.slow
def test_hota_equals_trackeval_on_synthetic_sequences() -> None:
    seqs = [synthetic_sequence(f"{k:04d}", seed=k) for k in range(4)]
    # An empty-output sequence and a ground-truth-free one: TrackEval's early returns.
    empty = synthetic_sequence("0010", seed=10)
    for fr in empty.frames:
        fr.trk_ids, fr.trk_boxes = np.zeros(0, np.int64), np.zeros((0, 7))
        fr.trk_box2d, fr.trk_scores = np.zeros((0, 4)), np.zeros(0)
        fr.iou = np.zeros((0, 0))
    no_gt = synthetic_sequence("0011", seed=11)
    for fr in no_gt.frames:
        fr.gt_ids, fr.gt_ignored, fr.gt_boxes = np.zeros(0, np.int64), np.zeros(0, bool), np.zeros((0, 7))
        fr.iou = np.zeros((0, 0))
    seqs += [empty, no_gt]
    assert_equal_to_trackeval(seqs)
    # Not a degenerate fixture: association errors and partial localisation show.
    h = hota_metrics(seqs)
    assert 0.2 < h["assa"] < 0.95 and 0.3 < h["loca"] < 0.95 and 0.1 < h["deta"] < 0.9


def test_hota_counts_add_up_over_sequences() -> None:
    seqs = [synthetic_sequence(f"{k:04d}", seed=20 + k) for k in range(3)]
    total = HotaCounts.zeros()
    for h in hota_inputs(seqs):
        total = total + hota_counts(h)
    assert total.figures() == hota_metrics(seqs)


def kitti_data(kit: Path) -> Path:
    data = kit / "data" / "kitti"
    if not (data / "labels").is_dir():
        pytest.skip(f"KITTI data not present under {data}")
    return data


@pytest.mark.timeout(1800)  # the whole val split; a shared machine can be slow
@pytest.mark.kitti
@pytest.mark.slow
def test_hota_equals_trackeval_on_the_val_split(kit: Path) -> None:
    data = kitti_data(kit)
    seqs = [track_sequence(load_sequence(data, s, 10), TrackerConfig()).data for s in list_sequences(data)]
    assert_equal_to_trackeval(seqs, through_evaluate=False)  # the threshold sweeps are pinned elsewhere


@pytest.mark.timeout(1800)  # the whole val split; a shared machine can be slow
@pytest.mark.kitti
@pytest.mark.slow
def test_hota_equals_trackeval_on_ab3dmot_val_output(kit: Path) -> None:
    data = kitti_data(kit)
    peer = data / "peer_results" / "ab3dmot_pointrcnn_val_10hz"
    if not peer.is_dir():
        pytest.skip(f"no peer results under {peer}")
    seqs = [
        sequence_data(load_sequence(data, s, 10, with_detections=False), read_results(peer / f"{s}.txt"))
        for s in list_sequences(data)
    ]
    assert_equal_to_trackeval(seqs, through_evaluate=False)
