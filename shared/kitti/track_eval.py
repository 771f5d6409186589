"""KITTI 3D MOT evaluation (Pedestrian), reproducing the AB3DMOT reference script, plus HOTA.

Per frame, ground truth and tracker boxes are matched by the Hungarian method on ``1 - 3D IoU`` with a match
requiring 3D IoU >= ``min_iou`` (0.25). Ground truth with truncation > 0 or occlusion > 2 is ignored (a tracker
box matched to it counts neither as TP nor FP). Unmatched tracker boxes whose 2D box is at most 25 px high, or
whose 2D box lies in a DontCare region by more than 0.5 of its own area, are ignored. Only label type
"Pedestrian" is ground truth (the reference script looks for "person_sitting", which the tracking labels call
"Person", so sitting persons are neither ground truth nor ignored).

sAMOTA / AMOTA / AMOTP: every tracker box takes the average score of its track; thresholds are the sorted scores of
matched boxes taken each time recall reaches the next multiple of 1/40 (the 0 point dropped); at each threshold the
tracks below it are removed and everything is recomputed; sMOTA_r = clip(1 - (FP + FN + IDS - (1 - r) numGT) /
(r numGT), 0, 1); the averages always divide by 40. MOTA, MOTP, IDS, FRAG, recall, precision, F1, MT, ML are those
at the threshold with the best MOTA.

Two evaluators: "rule" averages each track's raw box scores once, as stated above; "published-script" reproduces
AB3DMOT's ``scripts/KITTI/evaluate.py`` bit for bit, including its re-averaging of written-back averages on every
threshold pass (:class:`PublishedScriptState`), so figures can be set beside published tables.

HOTA / DetA / AssA / LocA follow TrackEval's definition (alphas 0.05 .. 0.95, global alignment score weighting the
per-frame Hungarian matching) with 3D IoU as the similarity, on the unthresholded output after the same ignore
rules (tracker boxes ignored by the rules above, or matched to ignored ground truth, are removed).

This module is the protocol (which boxes count, matching, the threshold sweep); the metric arithmetic is
:mod:`shared.mot` (CLEAR-MOT counts and rates, HOTA), shared with every other evaluation.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.optimize import linear_sum_assignment

from shared.boxes import iou3d_matrix
from shared.mot.clear import NUM_SAMPLE_POINTS, ClearResult, recall_thresholds
from shared.mot.hota import HotaCounts, HotaSequence, hota_counts

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

MIN_HEIGHT_PX = 25.0
MAX_TRUNCATION = 0.0
MAX_OCCLUSION = 2
DONTCARE_OVERLAP = 0.5
_BIG = 1e9


@dataclass
class FrameData:
    """Ground truth, DontCare regions and tracker output of one frame (boxes in our z-up convention)."""

    gt_ids: IntArray
    gt_ignored: BoolArray
    gt_boxes: FloatArray  # (G, 7)
    dc_boxes: FloatArray  # (D, 4)
    trk_ids: IntArray
    trk_boxes: FloatArray  # (T, 7)
    trk_box2d: FloatArray  # (T, 4)
    trk_scores: FloatArray  # (T,) per-box scores (replaced by track averages in evaluation)
    iou: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))  # (G, T), filled lazily


@dataclass
class SequenceData:
    """All frames of one sequence."""

    name: str
    frames: list[FrameData]


def _dontcare_overlap(box2d: FloatArray, dc: FloatArray) -> FloatArray:
    """(T, D) intersection over the tracker box area."""
    if box2d.shape[0] == 0 or dc.shape[0] == 0:
        return np.zeros((box2d.shape[0], dc.shape[0]))
    x1 = np.maximum(box2d[:, None, 0], dc[None, :, 0])
    y1 = np.maximum(box2d[:, None, 1], dc[None, :, 1])
    x2 = np.minimum(box2d[:, None, 2], dc[None, :, 2])
    y2 = np.minimum(box2d[:, None, 3], dc[None, :, 3])
    w = x2 - x1
    h = y2 - y1
    inter = np.where((w > 0) & (h > 0), w * h, 0.0)
    area = (box2d[:, 2] - box2d[:, 0]) * (box2d[:, 3] - box2d[:, 1])
    return inter / np.maximum(area, 1e-12)[:, None]


def _prepare(seqs: list[SequenceData]) -> None:
    for seq in seqs:
        for fr in seq.frames:
            if fr.iou.shape != (fr.gt_ids.shape[0], fr.trk_ids.shape[0]):
                if fr.gt_ids.size and fr.trk_ids.size:
                    fr.iou = iou3d_matrix(fr.gt_boxes, fr.trk_boxes)
                else:
                    fr.iou = np.zeros((fr.gt_ids.shape[0], fr.trk_ids.shape[0]))


def _track_average_scores(seq: SequenceData) -> dict[int, float]:
    sums: dict[int, float] = defaultdict(float)
    counts: dict[int, int] = defaultdict(int)
    for fr in seq.frames:
        for tid, s in zip(fr.trk_ids.tolist(), fr.trk_scores.tolist(), strict=True):
            sums[tid] += s
            counts[tid] += 1
    return {k: sums[k] / counts[k] for k in sums}


def _rule_box_scores(seqs: list[SequenceData]) -> list[list[FloatArray]]:
    """Per sequence and frame, each tracker box's track average of its raw scores (the stated rule)."""
    out: list[list[FloatArray]] = []
    for seq in seqs:
        avg = _track_average_scores(seq)
        out.append([np.array([avg[t] for t in fr.trk_ids.tolist()], dtype=np.float64) for fr in seq.frames])
    return out


class PublishedScriptState:
    """What AB3DMOT's ``scripts/KITTI/evaluate.py`` carries from one threshold pass to the next.

    That script keeps its tracker boxes as mutable objects across passes. Each pass averages every track's
    current box scores with ``sum(list) / float(len(list))`` (left to right, in frame order) and writes the average
    back into all of the track's boxes, so from the second pass on it averages averages: ``sum([x] * n) / n`` is
    not ``x`` in floating point and drifts by a few ulps per pass, and a track whose average defined a threshold can
    fall just below it. A box matched in any earlier pass also stays marked as matched (``valid``), so later
    passes never ignore it by the 25 px or DontCare rules. This class holds both, per sequence and frame.
    """

    def __init__(self, seqs: list[SequenceData]) -> None:
        """Start from the scores as read (the raw per-box scores) and no box marked as matched."""
        self.scores: list[list[FloatArray]] = [[fr.trk_scores.astype(np.float64) for fr in s.frames] for s in seqs]
        self.valid: list[list[BoolArray]] = [[np.zeros(fr.trk_ids.shape[0], bool) for fr in s.frames] for s in seqs]
        self.passes = 0

    def next_pass(self, seqs: list[SequenceData]) -> list[list[FloatArray]]:
        """Average each track's current box scores as the script does, write them back, return them."""
        for k, seq in enumerate(seqs):
            lists: dict[int, list[float]] = {}
            for fr, sc in zip(seq.frames, self.scores[k], strict=True):
                for tid, v in zip(fr.trk_ids.tolist(), sc.tolist(), strict=True):
                    lists.setdefault(tid, []).append(v)
            avg: dict[int, float] = {}
            for tid, values in lists.items():
                acc = 0.0
                for v in values:  # sequential double additions, as CPython's sum() of floats before 3.12
                    acc += v
                avg[tid] = acc / float(len(values))
            self.scores[k] = [np.array([avg[t] for t in fr.trk_ids.tolist()], dtype=np.float64) for fr in seq.frames]
        self.passes += 1
        return self.scores


@dataclass
class _Match:
    rows: IntArray
    cols: IntArray
    ious: FloatArray
    ignored_trk: BoolArray  # (T,) unmatched tracker boxes ignored by the 25 px / DontCare rules


def _match_frame(fr: FrameData, keep: BoolArray, min_iou: float, valid: BoolArray | None = None) -> _Match:
    """Match the kept tracker boxes to ground truth; ``valid`` (all boxes of the frame) carries earlier matches."""
    iou = fr.iou[:, keep]
    g, t = iou.shape
    rows = np.zeros(0, dtype=np.int64)
    cols = np.zeros(0, dtype=np.int64)
    if g and t:
        cost = 1.0 - iou
        cost = np.where(cost <= 1.0 - min_iou, cost, _BIG)
        r, c = linear_sum_assignment(cost)
        ok = cost[r, c] < _BIG
        rows, cols = r[ok].astype(np.int64), c[ok].astype(np.int64)
    matched_trk = np.zeros(t, dtype=bool)
    matched_trk[cols] = True
    if valid is not None:
        kept_idx = np.flatnonzero(keep)
        valid[kept_idx[cols]] = True
        matched_trk = valid[kept_idx]
    box2d = fr.trk_box2d[keep]
    height = np.abs(box2d[:, 3] - box2d[:, 1])
    in_dc = np.any(_dontcare_overlap(box2d, fr.dc_boxes) > DONTCARE_OVERLAP, axis=1) if t else np.zeros(0, bool)
    ignored_trk = ~matched_trk & ((height <= MIN_HEIGHT_PX) | in_dc)
    return _Match(rows, cols, iou[rows, cols] if rows.size else np.zeros(0), ignored_trk)


def clear_metrics(
    seqs: list[SequenceData],
    threshold: float | None,
    min_iou: float = 0.25,
    script_state: PublishedScriptState | None = None,
) -> ClearResult:
    """All counts with tracks of average score below ``threshold`` removed (None: keep everything).

    Without ``script_state`` a track's score is the average of its raw box scores (the stated rule); with it, this
    is one threshold pass of the published script (see :class:`PublishedScriptState`), which updates the state.
    """
    _prepare(seqs)
    box_scores = _rule_box_scores(seqs) if script_state is None else script_state.next_pass(seqs)
    tp = fp = fn = 0
    n_gt = 0
    total_iou = 0.0
    ids = frag = 0
    mt = ml = 0
    n_traj = 0
    n_ignored_traj = 0
    scores: list[float] = []
    for k_seq, seq in enumerate(seqs):
        traj: dict[int, list[int]] = defaultdict(list)
        ign: dict[int, list[bool]] = defaultdict(list)
        for k_fr, fr in enumerate(seq.frames):
            trk_avg = box_scores[k_seq][k_fr]
            keep = np.ones(fr.trk_ids.shape[0], dtype=bool) if threshold is None else trk_avg >= threshold
            valid = None if script_state is None else script_state.valid[k_seq][k_fr]
            m = _match_frame(fr, keep, min_iou, valid)
            kept_ids = fr.trk_ids[keep]
            kept_avg = trk_avg[keep]
            g = fr.gt_ids.shape[0]
            assigned = np.full(g, -1, dtype=np.int64)
            assigned[m.rows] = kept_ids[m.cols]
            n_match = m.rows.size
            tp += n_match
            total_iou += float(m.ious.sum())
            scores.extend(kept_avg[m.cols].tolist())
            matched = assigned >= 0
            ignored_fn = int(np.count_nonzero(~matched & fr.gt_ignored))
            ignored_tp = int(np.count_nonzero(matched & fr.gt_ignored))
            n_gt += g - ignored_fn - ignored_tp
            fn += int(np.count_nonzero(~matched)) - ignored_fn
            fp += int(keep.sum()) - (n_match - ignored_tp) - int(m.ignored_trk.sum()) - ignored_tp
            for gid, tid, ig in zip(fr.gt_ids.tolist(), assigned.tolist(), fr.gt_ignored.tolist(), strict=True):
                traj[gid].append(tid)
                ign[gid].append(bool(ig))
        n_traj += len(traj)
        for gid, gl in traj.items():
            il = ign[gid]
            if all(il):
                n_ignored_traj += 1
                continue
            if all(x == -1 for x in gl):
                ml += 1
                continue
            last_id = gl[0]
            tracked = 1 if gl[0] >= 0 else 0
            f = 0
            for f in range(1, len(gl)):
                if il[f]:
                    last_id = -1
                    continue
                if last_id != gl[f] and last_id != -1 and gl[f] != -1 and gl[f - 1] != -1:
                    ids += 1
                if f < len(gl) - 1 and gl[f - 1] != gl[f] and last_id != -1 and gl[f] != -1 and gl[f + 1] != -1:
                    frag += 1
                if gl[f] != -1:
                    tracked += 1
                    last_id = gl[f]
            if len(gl) > 1 and gl[f - 1] != gl[f] and last_id != -1 and gl[f] != -1 and not il[f]:
                frag += 1
            ratio = tracked / float(len(gl) - sum(il))
            if ratio > 0.8:
                mt += 1
            elif ratio < 0.2:
                ml += 1
    denom = n_traj - n_ignored_traj
    return ClearResult(
        tp=tp,
        fp=fp,
        fn=fn,
        ids=ids,
        frag=frag,
        n_gt=n_gt,
        total_iou=total_iou,
        mt=mt / denom if denom else 0.0,
        ml=ml / denom if denom else 0.0,
        matched_scores=scores,
    )


def hota_inputs(seqs: list[SequenceData], min_iou: float = 0.25) -> list[HotaSequence]:
    """The HOTA input of each sequence, on the unthresholded output after the ignore rules.

    Ignored ground truth is removed, and so are the tracker boxes the reference rules ignore (25 px, DontCare) or
    that are matched to ignored ground truth; the similarity is the 3D IoU.
    """
    _prepare(seqs)
    out: list[HotaSequence] = []
    for seq in seqs:
        frames: list[tuple[IntArray, IntArray, FloatArray]] = []
        for fr in seq.frames:
            keep = np.ones(fr.trk_ids.shape[0], dtype=bool)
            m = _match_frame(fr, keep, min_iou)
            drop_trk = m.ignored_trk.copy()
            drop_trk[m.cols[fr.gt_ignored[m.rows]]] = True
            gsel = ~fr.gt_ignored
            tsel = ~drop_trk
            frames.append((fr.gt_ids[gsel], fr.trk_ids[tsel], fr.iou[np.ix_(gsel, tsel)]))
        gt_u = np.unique(np.concatenate([f[0] for f in frames])) if frames else np.zeros(0, np.int64)
        tr_u = np.unique(np.concatenate([f[1] for f in frames])) if frames else np.zeros(0, np.int64)
        out.append(
            HotaSequence(
                gt_ids=[np.searchsorted(gt_u, f[0]).astype(np.int64) for f in frames],
                tracker_ids=[np.searchsorted(tr_u, f[1]).astype(np.int64) for f in frames],
                similarity_scores=[np.asarray(f[2], dtype=np.float64) for f in frames],
                num_gt_ids=int(gt_u.size),
                num_tracker_ids=int(tr_u.size),
            )
        )
    return out


def hota_metrics(seqs: list[SequenceData], min_iou: float = 0.25) -> dict[str, float]:
    """HOTA, DetA, AssA, LocA (TrackEval's definition, 3D IoU similarity) over all sequences, in [0, 1]."""
    total = HotaCounts.zeros()
    for h in hota_inputs(seqs, min_iou):
        total = total + hota_counts(h)
    return total.figures()


_RATES = ("samota", "amota", "amotp", "mota", "motp", "recall", "precision", "f1", "mt", "ml", "best_threshold")

#: The two score-averaging behaviours of :func:`evaluate`.
EVALUATORS = ("rule", "published-script")


def _threshold_sweep(seqs: list[SequenceData], min_iou: float, evaluator: str) -> dict[str, float]:
    if evaluator not in EVALUATORS:
        raise ValueError(f"evaluator must be one of {EVALUATORS}, got {evaluator!r}")
    state = PublishedScriptState(seqs) if evaluator == "published-script" else None
    base = clear_metrics(seqs, None, min_iou, state)
    num_gt = base.tp + base.fn
    thresholds, recalls = recall_thresholds(base.matched_scores, num_gt) if num_gt else ([], [])
    smota_sum = mota_sum = motp_sum = 0.0
    best: ClearResult | None = None
    best_mota = 0.0
    best_thr = float("nan")
    for thr, rec in zip(thresholds, recalls, strict=True):
        res = clear_metrics(seqs, thr, min_iou, state)
        smota_sum += res.smota(rec)
        mota_sum += res.mota
        motp_sum += res.motp
        if res.mota > best_mota:
            best, best_mota, best_thr = res, res.mota, thr
    if state is not None:
        # The script reports the single-threshold figures from one more pass at the best threshold (or with every
        # track kept when no threshold gives a positive MOTA), with the scores re-averaged once more.
        best = clear_metrics(seqs, best_thr if best is not None else None, min_iou, state)
    elif best is None:
        best = base
    n = NUM_SAMPLE_POINTS - 1
    return {
        "samota": 100 * smota_sum / n,
        "amota": 100 * mota_sum / n,
        "amotp": 100 * motp_sum / n,
        "mota": 100 * best.mota,
        "motp": 100 * best.motp,
        "ids": int(best.ids),
        "frag": int(best.frag),
        "recall": 100 * best.recall,
        "precision": 100 * best.precision,
        "f1": 100 * best.f1,
        "mt": 100 * best.mt,
        "ml": 100 * best.ml,
        "tp": best.tp,
        "fp": best.fp,
        "fn": best.fn,
        "best_threshold": best_thr,
        "num_gt": base.n_gt,
    }


def evaluate(
    seqs: list[SequenceData],
    min_iou: float = 0.25,
    with_hota: bool = True,
    evaluator: str = "rule",
    per_sequence: bool = False,
) -> dict[str, Any]:
    """The full protocol. Rates in percent, counts as integers, lowercase keys.

    ``evaluator`` "rule" scores each track by the average of its raw box scores; "published-script" reproduces
    AB3DMOT's script (see :class:`PublishedScriptState`), for figures set beside published tables. HOTA does not
    depend on scores, so it is the same under both. With ``per_sequence``, ``out["sequences"]`` maps each sequence
    name to its own figures (each sequence evaluated alone; the CLEAR rates are NaN where a sequence has no ground
    truth, and HOTA follows TrackEval there: 0, with LocA 100).
    """
    out: dict[str, Any] = dict(_threshold_sweep(seqs, min_iou, evaluator))
    hota_per_seq: list[HotaCounts] = []
    if with_hota:
        hota_per_seq = [hota_counts(h) for h in hota_inputs(seqs, min_iou)]
        total = HotaCounts.zeros()
        for c in hota_per_seq:
            total = total + c
        out.update({k: 100 * v for k, v in total.figures().items()})
    if per_sequence:
        per: dict[str, dict[str, float]] = {}
        for i, seq in enumerate(seqs):
            one: dict[str, float] = dict(_threshold_sweep([seq], min_iou, evaluator))
            if not one["num_gt"]:
                # No ground truth (only false positives possible): the rates are undefined, the counts stay.
                one.update({k: float("nan") for k in _RATES})
            if with_hota:
                one.update({k: 100 * v for k, v in hota_per_seq[i].figures().items()})
            per[seq.name] = {k: (v if np.isfinite(v) else float("nan")) for k, v in one.items()}
        out["sequences"] = per
    return out
