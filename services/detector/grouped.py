"""Grouped minimum and maximum without ``ufunc.at`` (the detector's per-cell and per-cluster extrema).

``np.minimum.at`` / ``np.maximum.at`` update one element at a time (about 60 ns per point). Points of a scan come in
scan order, so neighbouring points mostly share a grid cell or a cluster: the extrema of each run of equal groups in
input order (``reduceat``) shrink the data several times, and a stable sort of the runs by group with a second
``reduceat`` finishes the job. Min and max do not depend on how the operations are grouped, with one exception: the
sequential update keeps the last of equal values (numpy returns the second operand of a tie), which tells zeros of
the two signs apart; so a group whose extremum is zero takes its last zero in input order. An empty group keeps the
identity (``+inf`` / ``-inf``); a group holding a NaN is NaN either way (NaN payloads aside: the values here are
finite).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.floating]
IndexArray = npt.NDArray[np.integer]


def _run_starts(index: IndexArray) -> npt.NDArray[np.intp]:
    """Start of each run of equal consecutive entries of a non-empty ``index``."""
    change = np.empty(len(index), dtype=bool)
    change[0] = True
    np.not_equal(index[1:], index[:-1], out=change[1:])
    return np.flatnonzero(change)


def group_extrema(
    values: FloatArray, index: IndexArray, size: int, want_min: bool = True, want_max: bool = True
) -> tuple[FloatArray | None, FloatArray | None]:
    """Per-group minimum and maximum of ``values``: the arrays that ``np.minimum.at`` / ``np.maximum.at`` leave in a
    ``size``-long array filled with ``+inf`` / ``-inf``, bit for bit.

    Args:
        values: ``(N,)`` floating values.
        index: ``(N,)`` group of each value, ``0 <= index < size``.
        size: number of groups.
        want_min: compute the minima (else None is returned in their place).
        want_max: compute the maxima (else None).

    Returns:
        ``(minima, maxima)``, each ``(size,)`` of the dtype of ``values`` (or None when not wanted).

    Raises:
        ValueError: when ``values`` and ``index`` are not of one 1-D shape or an index lies outside ``[0, size)``.
    """
    if values.shape != index.shape or values.ndim != 1:
        raise ValueError(f"values {values.shape} and index {index.shape} must be equal 1-D shapes")
    lo = np.full(size, np.inf, dtype=values.dtype) if want_min else None
    hi = np.full(size, -np.inf, dtype=values.dtype) if want_max else None
    if len(values) == 0:
        return lo, hi
    runs = _run_starts(index)
    run_group = index[runs]
    by_group = np.argsort(run_group, kind="stable")  # runs of one group stay in input order
    srt_group = run_group[by_group]
    if srt_group[0] < 0 or srt_group[-1] >= size:
        raise ValueError(f"group indices must lie in [0, {size})")
    starts = _run_starts(srt_group)
    groups = srt_group[starts]
    zero_fix: tuple[IndexArray, npt.NDArray[np.intp]] | None = None
    for res, ufunc in ((lo, np.minimum), (hi, np.maximum)):
        if res is None:
            continue
        red = ufunc.reduceat(ufunc.reduceat(values, runs)[by_group], starts)
        if not red.all():  # a zero extremum: the last zero of the group in input order, as the sequential update
            if zero_fix is None:
                zero_fix = _last_zero_per_group(values, index)
            grp, pos = zero_fix
            res[groups] = red
            hit = res[grp] == 0
            res[grp[hit]] = values[pos[hit]]
        else:
            res[groups] = red
    return lo, hi


def _last_zero_per_group(values: FloatArray, index: IndexArray) -> tuple[IndexArray, npt.NDArray[np.intp]]:
    """Groups holding a zero (either sign) and the position of the last zero of each, in input order."""
    pos = np.flatnonzero(values == 0)
    grp = index[pos]
    order = np.argsort(grp, kind="stable")
    grp, pos = grp[order], pos[order]
    last = np.empty(len(grp), dtype=bool)
    if len(grp):
        last[-1] = True
        np.not_equal(grp[1:], grp[:-1], out=last[:-1])
    return grp[last], pos[last]
