"""CLEAR-MOT counts and rates at one score threshold, and the recall-sampled thresholds of sAMOTA / AMOTA.

A :class:`ClearResult` holds the counts of one evaluation pass (true and false positives, misses, identity
switches, fragmentations, mostly tracked / lost) and derives MOTA, MOTP, recall, precision, F1 and the scaled MOTA
of AB3DMOT (sMOTA_r = clip(1 - (FP + FN + IDS - (1 - r) numGT) / (r numGT), 0, 1)). :func:`recall_thresholds`
picks the score thresholds at which the averaged metrics are sampled. How boxes are matched and which ones are
ignored is the protocol's (see :mod:`shared.kitti.track_eval`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Recall sample points of sAMOTA / AMOTA (the 0 point is dropped, so averages divide by 40).
NUM_SAMPLE_POINTS = 41


@dataclass
class ClearResult:
    """CLEAR-MOT style counts and rates at one score threshold."""

    tp: int
    fp: int
    fn: int
    ids: int
    frag: int
    n_gt: int
    total_iou: float
    mt: float
    ml: float
    matched_scores: list[float]

    @property
    def recall(self) -> float:
        """TP / (TP + FN) as in the reference script (TP includes matches on ignored ground truth)."""
        return self.tp / (self.tp + self.fn) if (self.tp + self.fn) and (self.tp + self.fp) else 0.0

    @property
    def precision(self) -> float:
        """TP / (TP + FP)."""
        return self.tp / (self.tp + self.fp) if (self.tp + self.fn) and (self.tp + self.fp) else 0.0

    @property
    def f1(self) -> float:
        """Harmonic mean of recall and precision."""
        r, p = self.recall, self.precision
        return 2 * r * p / (r + p) if r + p else 0.0

    @property
    def mota(self) -> float:
        """1 - (FN + FP + IDS) / numGT."""
        return 1.0 - (self.fn + self.fp + self.ids) / self.n_gt if self.n_gt else float("-inf")

    @property
    def motp(self) -> float:
        """Mean 3D IoU of the matched pairs."""
        return self.total_iou / self.tp if self.tp else 0.0

    def smota(self, recall_r: float) -> float:
        """Scaled MOTA at recall ``recall_r``."""
        if not self.n_gt:
            return float("-inf")
        v = 1 - (self.fn + self.fp + self.ids - (1 - recall_r) * self.n_gt) / (recall_r * self.n_gt)
        return min(1.0, max(0.0, v))


def recall_thresholds(scores: list[float], num_gt: int) -> tuple[list[float], list[float]]:
    """Score thresholds at each 1/40 recall step (the 0 point dropped), as the reference script."""
    s = np.sort(np.asarray(scores, dtype=np.float64))[::-1]
    current = 0.0
    thresholds: list[float] = []
    recalls: list[float] = []
    n = len(s)
    for i, score in enumerate(s.tolist()):
        l_recall = (i + 1) / float(num_gt)
        r_recall = (i + 2) / float(num_gt) if i < n - 1 else l_recall
        if (r_recall - current) < (current - l_recall) and i < n - 1:
            continue
        thresholds.append(score)
        recalls.append(current)
        current += 1.0 / (NUM_SAMPLE_POINTS - 1.0)
    return thresholds[1:], recalls[1:]
