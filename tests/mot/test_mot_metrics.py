"""CLEAR-MOT rates and HOTA on hand-computed cases (the dataset protocols on top are tested in tests/kitti)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.mot.clear import NUM_SAMPLE_POINTS, ClearResult, recall_thresholds
from shared.mot.hota import ALPHAS, HotaCounts, HotaSequence, hota_counts


def _clear(**kw: float) -> ClearResult:
    base = {"tp": 8, "fp": 2, "fn": 2, "ids": 1, "frag": 0, "n_gt": 10, "total_iou": 6.0, "mt": 0.5, "ml": 0.0}
    base.update(kw)
    return ClearResult(matched_scores=[], **base)  # type: ignore[arg-type]


def test_clear_rates() -> None:
    r = _clear()
    assert r.mota == pytest.approx(1 - (2 + 2 + 1) / 10)
    assert r.motp == pytest.approx(6.0 / 8)
    assert (r.recall, r.precision, r.f1) == pytest.approx((0.8, 0.8, 0.8))
    # sMOTA at recall 0.8: 1 - (FP + FN + IDS - 0.2 numGT) / (0.8 numGT), clipped to [0, 1]
    assert r.smota(0.8) == pytest.approx(1 - (5 - 2) / 8)
    assert _clear(fp=50).smota(0.8) == 0.0
    assert _clear(n_gt=0).mota == float("-inf")
    assert _clear(tp=0, fp=0).recall == 0.0


def test_recall_thresholds_take_one_score_per_recall_step() -> None:
    n = NUM_SAMPLE_POINTS - 1
    scores = [k / n for k in range(1, n + 1)]  # one matched box per ground-truth box, distinct scores
    thresholds, recalls = recall_thresholds(scores, num_gt=n)
    assert len(thresholds) == n - 1  # the 0 point is dropped
    assert thresholds == sorted(thresholds, reverse=True)
    assert recalls == pytest.approx([k / n for k in range(1, n)])


def _seq(gt: list[list[int]], trk: list[list[int]], sim: list[list[list[float]]]) -> HotaSequence:
    return HotaSequence(
        gt_ids=[np.asarray(g, np.int64) for g in gt],
        tracker_ids=[np.asarray(t, np.int64) for t in trk],
        similarity_scores=[
            np.asarray(s, np.float64).reshape(len(g), len(t)) for g, t, s in zip(gt, trk, sim, strict=True)
        ],
        num_gt_ids=len({i for g in gt for i in g}),
        num_tracker_ids=len({i for t in trk for i in t}),
    )


def test_hota_of_perfect_tracking_is_one() -> None:
    figs = hota_counts(_seq([[0]] * 3, [[0]] * 3, [[[1.0]]] * 3)).figures()
    assert figs == pytest.approx({"hota": 1.0, "deta": 1.0, "assa": 1.0, "loca": 1.0})


def test_hota_of_an_identity_switch_halfway() -> None:
    """One person, found in every frame, under tracker id 0 then 1: DetA 1, AssA 1/2, HOTA sqrt(1/2)."""
    figs = hota_counts(_seq([[0]] * 4, [[0], [0], [1], [1]], [[[1.0]]] * 4)).figures()
    assert figs["deta"] == pytest.approx(1.0)
    assert figs["assa"] == pytest.approx(0.5)  # each match: 2 shared frames / (4 + 2 - 2)
    assert figs["hota"] == pytest.approx(math.sqrt(0.5))


def test_hota_localisation_threshold_and_misses() -> None:
    """A similarity of 0.5 is a match for the alphas up to 0.5 only; no tracker output at all is all misses."""
    c = hota_counts(_seq([[0]] * 2, [[0]] * 2, [[[0.5]]] * 2))
    assert c.tp.tolist() == [2.0 if a <= 0.5 + 1e-9 else 0.0 for a in ALPHAS]
    empty = hota_counts(_seq([[0], [0]], [[], []], [[], []]))
    assert empty.fn.tolist() == [2.0] * ALPHAS.size and empty.figures()["hota"] == 0.0
    total = HotaCounts.zeros() + c + empty
    assert total.fn.sum() == c.fn.sum() + empty.fn.sum()
