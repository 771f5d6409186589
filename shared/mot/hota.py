"""HOTA, DetA, AssA and LocA as TrackEval defines them, for any similarity (3D IoU, BEV distance, ...).

Input per sequence: ids renumbered 0..n-1 and one ground-truth x tracker similarity matrix per frame
(:class:`HotaSequence`); :func:`hota_counts` accumulates per-alpha true/false positives, misses and the
association sums with the global alignment score weighting the per-frame Hungarian matching, and
:meth:`HotaCounts.figures` turns (summed) counts into the figures. Which boxes take part is the protocol's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.optimize import linear_sum_assignment

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass
class HotaSequence:
    """One sequence in TrackEval's HOTA input form: ids renumbered 0..n-1, one similarity matrix per frame."""

    gt_ids: list[IntArray]
    tracker_ids: list[IntArray]
    similarity_scores: list[FloatArray]  # (G_t, T_t) 3D IoU per frame
    num_gt_ids: int
    num_tracker_ids: int

    @property
    def num_gt_dets(self) -> int:
        """Ground-truth boxes over all frames."""
        return sum(int(g.size) for g in self.gt_ids)

    @property
    def num_tracker_dets(self) -> int:
        """Tracker boxes over all frames."""
        return sum(int(t.size) for t in self.tracker_ids)

    def as_trackeval(self) -> dict[str, object]:
        """The ``data`` dict TrackEval's ``HOTA.eval_sequence`` takes."""
        return {
            "num_timesteps": len(self.gt_ids),
            "num_gt_ids": self.num_gt_ids,
            "num_tracker_ids": self.num_tracker_ids,
            "num_gt_dets": self.num_gt_dets,
            "num_tracker_dets": self.num_tracker_dets,
            "gt_ids": self.gt_ids,
            "tracker_ids": self.tracker_ids,
            "similarity_scores": self.similarity_scores,
        }


ALPHAS = np.arange(0.05, 0.99, 0.05)


@dataclass
class HotaCounts:
    """Per-alpha HOTA accumulators of one or more sequences (TrackEval's HOTA_TP / FN / FP, LocA and AssA sums)."""

    tp: FloatArray
    fn: FloatArray
    fp: FloatArray
    loc_sum: FloatArray  # sum of similarities of the matches
    ass_sum: FloatArray  # sum over matches of their id pair's association score

    @classmethod
    def zeros(cls) -> HotaCounts:
        """Empty accumulators."""
        return cls(*(np.zeros(ALPHAS.size) for _ in range(5)))

    def __add__(self, other: HotaCounts) -> HotaCounts:
        return HotaCounts(
            self.tp + other.tp,
            self.fn + other.fn,
            self.fp + other.fp,
            self.loc_sum + other.loc_sum,
            self.ass_sum + other.ass_sum,
        )

    def figures(self) -> dict[str, float]:
        """HOTA, DetA, AssA, LocA (means over the alphas), in [0, 1]; LocA is 1 without any match."""
        ass_a = self.ass_sum / np.maximum(1, self.tp)
        det_a = self.tp / np.maximum(1, self.tp + self.fn + self.fp)
        hota = np.sqrt(det_a * ass_a)
        loc_a = np.where(self.tp > 0, np.maximum(1e-10, self.loc_sum) / np.maximum(1e-10, self.tp), 1.0)
        return {
            "hota": float(hota.mean()),
            "deta": float(det_a.mean()),
            "assa": float(ass_a.mean()),
            "loca": float(loc_a.mean()),
        }


def hota_counts(h: HotaSequence) -> HotaCounts:
    """TrackEval's HOTA accumulation for one sequence (alphas 0.05 .. 0.95, global alignment score)."""
    res = HotaCounts.zeros()
    eps = np.finfo(float).eps
    if h.num_tracker_dets == 0:
        res.fn += h.num_gt_dets
        return res
    if h.num_gt_dets == 0:
        res.fp += h.num_tracker_dets
        return res
    ng, nt = h.num_gt_ids, h.num_tracker_ids
    pot = np.zeros((ng, nt))
    gcount = np.zeros((ng, 1))
    tcount = np.zeros((1, nt))
    for gi, ti, sim in zip(h.gt_ids, h.tracker_ids, h.similarity_scores, strict=True):
        if gi.size and ti.size:
            denom = sim.sum(0)[None, :] + sim.sum(1)[:, None] - sim
            siou = np.zeros_like(sim)
            mask = denom > eps
            siou[mask] = sim[mask] / denom[mask]
            pot[gi[:, None], ti[None, :]] += siou
        gcount[gi] += 1
        tcount[0, ti] += 1
    gas = pot / (gcount + tcount - pot)
    matches = np.zeros((ALPHAS.size, ng, nt))
    for gi, ti, sim in zip(h.gt_ids, h.tracker_ids, h.similarity_scores, strict=True):
        if gi.size == 0:
            res.fp += ti.size
            continue
        if ti.size == 0:
            res.fn += gi.size
            continue
        score = gas[gi[:, None], ti[None, :]] * sim
        r, c = linear_sum_assignment(-score)
        for a, alpha in enumerate(ALPHAS):
            ok = sim[r, c] >= alpha - eps
            k = int(ok.sum())
            res.tp[a] += k
            res.fn[a] += gi.size - k
            res.fp[a] += ti.size - k
            if k:
                res.loc_sum[a] += float(sim[r[ok], c[ok]].sum())
                matches[a, gi[r[ok]], ti[c[ok]]] += 1
    for a in range(ALPHAS.size):
        mc = matches[a]
        ass = mc / np.maximum(1, gcount + tcount - mc)
        res.ass_sum[a] = float((mc * ass).sum())
    return res
