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

HOTA / DetA / AssA follow TrackEval's definition (alphas 0.05 .. 0.95, global alignment score weighting the
per-frame Hungarian matching) with 3D IoU as the similarity, on the unthresholded output after the same ignore
rules (tracker boxes ignored by the rules above, or matched to ignored ground truth, are removed).
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy.optimize import linear_sum_assignment

from shared.boxes import iou3d_matrix

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]

NUM_SAMPLE_POINTS = 41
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


@dataclass
class _Match:
    rows: IntArray
    cols: IntArray
    ious: FloatArray
    ignored_trk: BoolArray  # (T,) unmatched tracker boxes ignored by the 25 px / DontCare rules


def _match_frame(fr: FrameData, keep: BoolArray, min_iou: float) -> _Match:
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
    box2d = fr.trk_box2d[keep]
    height = np.abs(box2d[:, 3] - box2d[:, 1])
    in_dc = np.any(_dontcare_overlap(box2d, fr.dc_boxes) > DONTCARE_OVERLAP, axis=1) if t else np.zeros(0, bool)
    ignored_trk = ~matched_trk & ((height <= MIN_HEIGHT_PX) | in_dc)
    return _Match(rows, cols, iou[rows, cols] if rows.size else np.zeros(0), ignored_trk)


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


def clear_metrics(seqs: list[SequenceData], threshold: float | None, min_iou: float = 0.25) -> ClearResult:
    """All counts with tracks of average score below ``threshold`` removed (None: keep everything)."""
    _prepare(seqs)
    tp = fp = fn = 0
    n_gt = 0
    total_iou = 0.0
    ids = frag = 0
    mt = ml = 0
    n_traj = 0
    n_ignored_traj = 0
    scores: list[float] = []
    for seq in seqs:
        avg = _track_average_scores(seq)
        traj: dict[int, list[int]] = defaultdict(list)
        ign: dict[int, list[bool]] = defaultdict(list)
        for fr in seq.frames:
            trk_avg = np.array([avg[t] for t in fr.trk_ids.tolist()], dtype=np.float64)
            keep = np.ones(fr.trk_ids.shape[0], dtype=bool) if threshold is None else trk_avg >= threshold
            m = _match_frame(fr, keep, min_iou)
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


def hota_metrics(seqs: list[SequenceData], min_iou: float = 0.25) -> dict[str, float]:
    """HOTA, DetA, AssA, LocA (TrackEval's definition, 3D IoU similarity), in [0, 1]."""
    _prepare(seqs)
    alphas = np.arange(0.05, 0.99, 0.05)
    na = alphas.size
    tp = np.zeros(na)
    fn = np.zeros(na)
    fp = np.zeros(na)
    loc = np.zeros(na)
    ass_sum = np.zeros(na)
    eps = np.finfo(float).eps
    for seq in seqs:
        # Remove ignored ground truth and the tracker boxes the reference rules ignore (or that match ignored GT).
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
        ng, nt = gt_u.size, tr_u.size
        pot = np.zeros((ng, nt))
        gcount = np.zeros((ng, 1))
        tcount = np.zeros((1, nt))
        idx_frames = []
        for gids, tids, sim in frames:
            gi = np.searchsorted(gt_u, gids)
            ti = np.searchsorted(tr_u, tids)
            idx_frames.append((gi, ti, sim))
            if gi.size and ti.size:
                denom = sim.sum(0)[None, :] + sim.sum(1)[:, None] - sim
                siou = np.where(denom > eps, sim / np.maximum(denom, eps), 0.0)
                pot[np.ix_(gi, ti)] += siou
            gcount[gi] += 1
            tcount[0, ti] += 1
        gas = pot / np.maximum(gcount + tcount - pot, eps)
        matches = np.zeros((na, ng, nt))
        for gi, ti, sim in idx_frames:
            if gi.size == 0:
                fp += ti.size
                continue
            if ti.size == 0:
                fn += gi.size
                continue
            score = gas[np.ix_(gi, ti)] * sim
            r, c = linear_sum_assignment(-score)
            for a, alpha in enumerate(alphas):
                ok = sim[r, c] >= alpha - eps
                k = int(ok.sum())
                tp[a] += k
                fn[a] += gi.size - k
                fp[a] += ti.size - k
                if k:
                    loc[a] += float(sim[r[ok], c[ok]].sum())
                    matches[a, gi[r[ok]], ti[c[ok]]] += 1
        for a in range(na):
            mc = matches[a]
            ass = mc / np.maximum(1, gcount + tcount - mc)
            ass_sum[a] += float((mc * ass).sum())
    ass_a = ass_sum / np.maximum(1, tp)
    det_a = tp / np.maximum(1, tp + fn + fp)
    hota = np.sqrt(det_a * ass_a)
    loc_a = np.maximum(1e-10, loc) / np.maximum(1e-10, tp)
    return {
        "hota": float(hota.mean()),
        "deta": float(det_a.mean()),
        "assa": float(ass_a.mean()),
        "loca": float(loc_a.mean()),
    }


def evaluate(seqs: list[SequenceData], min_iou: float = 0.25, with_hota: bool = True) -> dict[str, float]:
    """The full protocol. Rates in percent, counts as integers, lowercase keys."""
    base = clear_metrics(seqs, None, min_iou)
    num_gt = base.tp + base.fn
    thresholds, recalls = recall_thresholds(base.matched_scores, num_gt) if num_gt else ([], [])
    smota_sum = mota_sum = motp_sum = 0.0
    best: ClearResult | None = None
    best_mota = 0.0
    best_thr = float("nan")
    for thr, rec in zip(thresholds, recalls, strict=True):
        res = clear_metrics(seqs, thr, min_iou)
        smota_sum += res.smota(rec)
        mota_sum += res.mota
        motp_sum += res.motp
        if res.mota > best_mota:
            best, best_mota, best_thr = res, res.mota, thr
    if best is None:
        best = base
    n = NUM_SAMPLE_POINTS - 1
    out: dict[str, float] = {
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
    if with_hota:
        out.update({k: 100 * v for k, v in hota_metrics(seqs, min_iou).items()})
    return out
