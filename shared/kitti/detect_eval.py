"""Detection metrics on labelled frames: recall, precision, false positives per frame and AP (pure numpy).

Matching per frame, for one ground-truth class at a time: detections in descending score order each take the best
unmatched ground-truth box that satisfies the criterion (BEV centre distance, or 3D IoU). Optionally a detection
that matches no box of the class but does match a box of a related person class (for pedestrians: cyclists and
sitting persons, and the other way round) is ignored, neither true nor false (the detector finds people and has no
class). Everything else is a false positive. AP is the area under the
precision-recall curve with the precision envelope (all-point interpolation). Only boxes inside the camera field of
view count (the ground truth exists only there).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from shared.boxes import corners_3d, iou3d_matrix

F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Criterion:
    """A match criterion: ``kind`` "centre" (BEV distance <= threshold m) or "iou3d" (3D IoU >= threshold)."""

    kind: str
    threshold: float

    @property
    def label(self) -> str:
        """A short name for reports."""
        return f"centre {self.threshold:g} m" if self.kind == "centre" else f"3D IoU {self.threshold:g}"


CENTRE_05 = Criterion("centre", 0.5)
IOU3D_025 = Criterion("iou3d", 0.25)


def _affinity(det: F64, gt: F64, criterion: Criterion) -> tuple[F64, npt.NDArray[np.bool_]]:
    """Pairwise ``(quality, ok)``: higher quality is a better match; ok = satisfies the criterion."""
    if len(det) == 0 or len(gt) == 0:
        z = np.zeros((len(det), len(gt)))
        return z, z.astype(bool)
    if criterion.kind == "centre":
        d = np.hypot(det[:, None, 0] - gt[None, :, 0], det[:, None, 1] - gt[None, :, 1])
        return -d, d <= criterion.threshold
    if criterion.kind == "iou3d":
        iou = iou3d_matrix(det, gt)
        return iou, iou >= criterion.threshold
    raise ValueError(f"unknown criterion kind {criterion.kind!r}; valid: centre, iou3d")


def match_frame(
    det_boxes: F64, det_scores: F64, gt_boxes: F64, related_boxes: F64, criterion: Criterion
) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.bool_]]:
    """Greedy matching of one frame: per detection ``(true_positive, ignored)`` flags."""
    m = len(det_boxes)
    tp = np.zeros(m, dtype=bool)
    ignored = np.zeros(m, dtype=bool)
    if m == 0:
        return tp, ignored
    quality, ok = _affinity(det_boxes, gt_boxes, criterion)
    _, ok_related = _affinity(det_boxes, related_boxes, criterion)
    taken = np.zeros(len(gt_boxes), dtype=bool)
    for i in np.argsort(-det_scores, kind="stable"):
        cand = ok[i] & ~taken
        if cand.any():
            j = int(np.argmax(np.where(cand, quality[i], -np.inf)))
            taken[j] = True
            tp[i] = True
        elif ok_related[i].any():
            ignored[i] = True
    return tp, ignored


@dataclass
class Accumulator:
    """Per-detection outcomes over many frames, for one class and criterion."""

    scores: list[float] = field(default_factory=list)
    true_positive: list[bool] = field(default_factory=list)
    n_gt: int = 0
    n_frames: int = 0

    def add(self, scores: F64, tp: npt.NDArray[np.bool_], ignored: npt.NDArray[np.bool_], n_gt: int) -> None:
        """Add one frame's outcomes."""
        keep = ~ignored
        self.scores.extend(float(s) for s in scores[keep])
        self.true_positive.extend(bool(t) for t in tp[keep])
        self.n_gt += n_gt
        self.n_frames += 1


@dataclass(frozen=True)
class OperatingPoint:
    """Figures at one score threshold (fractions; fp per frame)."""

    threshold: float
    recall: float
    precision: float
    fp_per_frame: float
    f1: float
    tp: int
    fp: int


@dataclass(frozen=True)
class ClassResult:
    """Results of one class and criterion."""

    criterion: str
    n_gt: int
    n_frames: int
    ap: float
    best_f1: OperatingPoint
    points: list[OperatingPoint]
    max_recall_at_3_fp: float
    at_3_fp: OperatingPoint | None = None
    outcomes: Accumulator | None = None  # the per-detection outcomes (for calibration); not in as_dict

    def as_dict(self) -> dict[str, object]:
        """A JSON-ready form."""
        return {
            "criterion": self.criterion,
            "n_gt": self.n_gt,
            "n_frames": self.n_frames,
            "ap": self.ap,
            "best_f1": self.best_f1.__dict__,
            "max_recall_at_3_fp_per_frame": self.max_recall_at_3_fp,
            "at_3_fp_per_frame": None if self.at_3_fp is None else self.at_3_fp.__dict__,
            "thresholds": [p.__dict__ for p in self.points],
        }


def _operating_point(scores: F64, tp: npt.NDArray[np.bool_], n_gt: int, n_frames: int, t: float) -> OperatingPoint:
    sel = scores >= t
    n_tp = int(tp[sel].sum())
    n_fp = int(sel.sum()) - n_tp
    recall = n_tp / n_gt if n_gt else 0.0
    precision = n_tp / (n_tp + n_fp) if (n_tp + n_fp) else 0.0
    f1 = 2 * recall * precision / (recall + precision) if (recall + precision) else 0.0
    return OperatingPoint(t, recall, precision, n_fp / max(n_frames, 1), f1, n_tp, n_fp)


def summarise(acc: Accumulator, criterion: Criterion, thresholds: Iterable[float]) -> ClassResult:
    """AP, the best-F1 operating point and the figures at the given thresholds."""
    scores = np.asarray(acc.scores, dtype=np.float64)
    tp = np.asarray(acc.true_positive, dtype=bool)
    order = np.argsort(-scores, kind="stable")
    s_sorted, tp_sorted = scores[order], tp[order]
    ctp = np.cumsum(tp_sorted)
    cfp = np.cumsum(~tp_sorted)
    recall = ctp / acc.n_gt if acc.n_gt else np.zeros_like(ctp, dtype=np.float64)
    precision = ctp / np.maximum(ctp + cfp, 1)
    if len(recall):
        envelope = np.maximum.accumulate(precision[::-1])[::-1]
        r_prev = np.concatenate([[0.0], recall[:-1]])
        ap = float(np.sum((recall - r_prev) * envelope))
    else:
        ap = 0.0
    best = OperatingPoint(1.0, 0.0, 0.0, 0.0, 0.0, 0, 0)
    max_recall_3fp = 0.0
    at_3fp: OperatingPoint | None = None
    for t in np.unique(s_sorted):
        p = _operating_point(scores, tp, acc.n_gt, acc.n_frames, float(t))
        if p.f1 > best.f1:
            best = p
        if p.fp_per_frame <= 3.0 and (at_3fp is None or p.recall > at_3fp.recall):
            max_recall_3fp = p.recall
            at_3fp = p
    points = [_operating_point(scores, tp, acc.n_gt, acc.n_frames, float(t)) for t in thresholds]
    return ClassResult(criterion.label, acc.n_gt, acc.n_frames, ap, best, points, max_recall_3fp, at_3fp, acc)


def fit_platt(scores: npt.ArrayLike, positive: npt.ArrayLike, iterations: int = 50) -> tuple[float, float]:
    """Platt scaling: ``(a, b)`` such that ``sigmoid(a * logit(score) + b)`` is calibrated on these outcomes.

    Newton's method on the logistic log-likelihood with a small ridge term (stable when the classes barely overlap).
    Composes with a score that already carries a calibration ``(a0, b0)`` as ``(a * a0, a * b0 + b)``.
    """
    s = np.clip(np.asarray(scores, dtype=np.float64), 1e-6, 1.0 - 1e-6)
    y = np.asarray(positive, dtype=np.float64)
    if len(s) == 0 or y.min() == y.max():
        return 1.0, 0.0
    x = np.log(s / (1.0 - s))
    prior = np.array([1.0, 0.0])
    ridge = 1.0  # a unit Gaussian prior on (a - 1, b): finite when the classes do not overlap at all

    def loss(w: F64) -> float:
        z = w[0] * x + w[1]
        nll = np.sum(np.logaddexp(0.0, z) - y * z)
        return float(nll + 0.5 * ridge * np.sum((w - prior) ** 2))

    w = prior.copy()
    current = loss(w)
    for _ in range(iterations):
        z = np.clip(w[0] * x + w[1], -30.0, 30.0)
        p = 1.0 / (1.0 + np.exp(-z))
        g = np.array([np.sum((p - y) * x), np.sum(p - y)]) + ridge * (w - prior)
        h_diag = p * (1.0 - p)
        hess = np.array(
            [[np.sum(h_diag * x * x) + ridge, np.sum(h_diag * x)], [np.sum(h_diag * x), np.sum(h_diag) + ridge]]
        )
        step = np.linalg.solve(hess, g)
        t = 1.0
        while t > 1e-6:  # damped Newton: halve the step until the loss decreases
            trial = w - t * step
            trial_loss = loss(trial)
            if trial_loss <= current:
                break
            t *= 0.5
        else:
            break
        w, delta = trial, current - trial_loss
        current = trial_loss
        if delta < 1e-10:
            break
    return float(w[0]), float(w[1])


def reliability(scores: npt.ArrayLike, positive: npt.ArrayLike, bins: int = 5) -> list[tuple[float, float, int]]:
    """Per score bin ``(mean score, share positive, count)``: a calibrated score has the two close."""
    s = np.asarray(scores, dtype=np.float64)
    y = np.asarray(positive, dtype=bool)
    edges = np.linspace(0.0, 1.0, bins + 1)
    idx = np.clip(np.digitize(s, edges) - 1, 0, bins - 1)
    out = []
    for b in range(bins):
        m = idx == b
        if m.any():
            out.append((float(s[m].mean()), float(y[m].mean()), int(m.sum())))
    return out


def in_camera_fov(
    boxes: F64, to_rect: Callable[[F64], F64], project: Callable[[F64], F64], image_wh: tuple[int, int]
) -> npt.NDArray[np.bool_]:
    """Boxes (LiDAR frame) whose projected corners overlap the image and whose centre is in front of the camera."""
    if len(boxes) == 0:
        return np.zeros(0, dtype=bool)
    corners = corners_3d(boxes).reshape(-1, 3)
    rect = to_rect(corners)
    centre_depth = to_rect(boxes[:, :3])[:, 2]
    uv = project(rect).reshape(len(boxes), 8, 2)
    depth = rect[:, 2].reshape(len(boxes), 8)
    front = np.asarray(depth > 0.1)
    u_lo = np.where(front, uv[..., 0], np.inf).min(axis=1)
    u_hi = np.where(front, uv[..., 0], -np.inf).max(axis=1)
    w, _h = image_wh
    out: npt.NDArray[np.bool_] = (centre_depth > 0.1) & (u_hi >= 0.0) & (u_lo < w)
    return out
