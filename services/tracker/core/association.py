"""Gated Hungarian assignment."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy.optimize import linear_sum_assignment

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]


def gated_pairs(track_xy: FloatArray, det_xy: FloatArray, gate_m: FloatArray) -> tuple[IntArray, IntArray, FloatArray]:
    """Pairs (track, detection) whose BEV centre distance is within the track's gate.

    Args:
        track_xy: (N, 2) predicted track centres, metres.
        det_xy: (M, 2) detection centres, metres.
        gate_m: (N,) gate radius of each track, metres.

    Returns:
        ``(ti, di, dist_m)``: track indices, detection indices and distances of the gated pairs.
    """
    n, m = track_xy.shape[0], det_xy.shape[0]
    if n == 0 or m == 0:
        e = np.zeros(0, dtype=np.int64)
        return e, e.copy(), np.zeros(0)
    d = track_xy[:, None, :] - det_xy[None, :, :]
    dist = np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2)
    ti, di = np.nonzero(dist <= gate_m[:, None])
    return ti.astype(np.int64), di.astype(np.int64), dist[ti, di]


def assign(
    n_rows: int,
    n_cols: int,
    rows: IntArray,
    cols: IntArray,
    affinity: FloatArray,
    min_affinity: float | FloatArray,
    max_cardinality: bool = False,
) -> tuple[IntArray, IntArray]:
    """Maximum-weight one-to-one assignment over sparse candidate pairs.

    Only the given pairs with ``affinity >= min_affinity`` are allowed; a match gains
    ``affinity - min_affinity`` and leaving a track or detection unmatched costs nothing, so the result maximises
    the total gain (not the number of matches: forcing cardinality makes chains of shifted IDs when one extra
    detection appears in a crowd). The Hungarian algorithm runs on the rows and columns that have at least one
    allowed pair, so the cost follows the real candidates.

    ``min_affinity`` is one threshold or one per pair.

    ``max_cardinality=True`` instead fills disallowed pairs with a huge cost, which forces as many matches as
    possible before maximising affinity (kept only to measure the difference).

    Returns:
        ``(matched_rows, matched_cols)``, equal-length index arrays.
    """
    thr = np.broadcast_to(np.asarray(min_affinity, dtype=np.float64), affinity.shape)
    keep = affinity >= thr
    rows, cols, affinity, thr = rows[keep], cols[keep], affinity[keep], thr[keep]
    if rows.size == 0:
        e = np.zeros(0, dtype=np.int64)
        return e, e.copy()
    ur, rinv = np.unique(rows, return_inverse=True)
    uc, cinv = np.unique(cols, return_inverse=True)
    cost = np.full((ur.size, uc.size), 1e6 if max_cardinality else 0.0)
    allowed = np.zeros((ur.size, uc.size), dtype=bool)
    # Duplicate pairs keep their best affinity; the small epsilon keeps a pair at the threshold preferable to none.
    np.minimum.at(cost, (rinv, cinv), -(affinity - thr) - 1e-9)
    allowed[rinv, cinv] = True
    r, c = linear_sum_assignment(cost)
    ok = allowed[r, c]
    return ur[r[ok]].astype(np.int64), uc[c[ok]].astype(np.int64)
