"""When each detected box was seen: per-box time offsets from the points' time offsets (pure numpy).

A spinning LiDAR sees a person at the moment its beams sweep past: up to one rotation period (100 ms at 10 Hz,
200 ms at 5 Hz) after the frame's ``stamp_ns``. Two sensors facing each other therefore pose one walker at
different times, and a tracker that puts every box at the frame stamp sees them disagree by ``speed x delay``
(about 0.25 m at 5 Hz). The time of a box is the mean time of the points at its azimuth: the points of the frame are
binned by azimuth around the sensor, each bin holds the mean time offset of its points, and a box takes the bin of its
centre (seen from the sensor). This works for any detector backend, since it needs only the box centres.

A backend that knows which points its boxes can be made of (the geometric backend's organised path: the few hundred
returns nearer than the learned background) lets the box times be taken over those only
(:func:`subset_box_time_offsets_ns`): the cost follows the foreground instead of the ~85k points of a frame. The
bin of a box's centre then holds the foreground's points of that azimuth, not the background behind them; those
share the azimuth, hence nearly the time (a 0.5 degree bin spans 0.14 ms at 10 Hz).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from shared.geometry import Pose

#: Azimuth bins per rotation (0.5 degree each).
N_AZIMUTH_BINS = 720


def box_time_offsets_ns(
    points_xyz: npt.ArrayLike,
    time_offset_ns: npt.ArrayLike,
    boxes_site: npt.ArrayLike,
    pose: Pose,
    n_bins: int = N_AZIMUTH_BINS,
) -> npt.NDArray[np.uint32]:
    """Time offset (after the frame stamp) at which each box was seen, ns.

    Args:
        points_xyz: (N, >=2) points in the sensor frame (x forward, y left), metres.
        time_offset_ns: (N,) point time minus the frame stamp, ns.
        boxes_site: (M, >=3) boxes, centre (x, y, z) first, in the site frame.
        pose: the sensor's pose in the site frame (sensor -> site).
        n_bins: azimuth bins per rotation.

    Returns:
        (M,) uint32 offsets; all zeros when the frame has no points.

    Raises:
        ValueError: for arrays of the wrong shape (points and times of different lengths) or ``n_bins`` < 1.
    """
    pts = np.asarray(points_xyz)
    t = np.asarray(time_offset_ns).reshape(-1)
    boxes = _checked(pts, t, boxes_site, n_bins)
    m = boxes.shape[0]
    if m == 0 or pts.shape[0] == 0:
        return np.zeros(m, dtype=np.uint32)
    width = 2.0 * np.pi / n_bins
    bb = _box_bins(boxes, pose, n_bins)
    if pts.dtype not in (np.float32, np.float64):  # the candidate margin holds for float32 precision or better
        pts = pts.astype(np.float64)
    x, y = pts[:, 0], pts[:, 1]
    with np.errstate(over="ignore", invalid="ignore"):
        finite = bool(np.isfinite(x.sum() + y.sum()))
    if not finite:
        # A point without a finite position has no azimuth: left out (it would make no valid bin).
        ok = np.isfinite(x) & np.isfinite(y)
        x, y, t = x[ok], y[ok], t[ok]
        if len(x) == 0:
            return np.zeros(m, dtype=np.uint32)
    # Only the bins of the boxes matter when none is empty: bin exactly (arctan2 in float64, as below) only the
    # points that may fall in them, found with a cheap monotone pseudo-angle and a margin; the sums per bin are the
    # same additions in the same order, so the result is bit-identical to binning every point.
    cand = _candidates(x, y, np.unique(bb), n_bins, width)
    if cand is not None:
        xc, yc = x[cand].astype(np.float64), y[cand].astype(np.float64)
        bins = np.minimum(((np.arctan2(yc, xc) + np.pi) / width).astype(np.int64), n_bins - 1)
        count = np.bincount(bins, minlength=n_bins).astype(np.float64)
        if (count[bb] > 0).all():
            total = np.bincount(bins, weights=t[cand].astype(np.float64), minlength=n_bins)
            return _offsets(total[bb] / count[bb])
    x, y = x.astype(np.float64), y.astype(np.float64)
    az = np.arctan2(y, x)
    bins = np.minimum(((az + np.pi) / width).astype(np.int64), n_bins - 1)
    count = np.bincount(bins, minlength=n_bins).astype(np.float64)
    total = np.bincount(bins, weights=t.astype(np.float64), minlength=n_bins)
    filled = np.flatnonzero(count > 0)
    # A box in an empty bin takes the nearest filled bin around the circle.
    empty = count[bb] == 0
    if empty.any():
        gap = np.abs(bb[empty, None] - filled[None, :])
        bb[empty] = filled[np.argmin(np.minimum(gap, n_bins - gap), axis=1)]
    return _offsets(total[bb] / count[bb])


def subset_box_time_offsets_ns(
    points_xyz: npt.ArrayLike,
    time_offset_ns: npt.ArrayLike,
    subset: npt.ArrayLike,
    boxes_site: npt.ArrayLike,
    pose: Pose,
    n_bins: int = N_AZIMUTH_BINS,
) -> npt.NDArray[np.uint32] | None:
    """The box time offsets of :func:`box_time_offsets_ns` over a subset of the points only, ns; None when the
    centre bin of a box holds none of them (the caller then takes every point).

    The subset's points are binned exactly as :func:`box_time_offsets_ns` bins them (float64 ``arctan2``), so when
    the subset holds every point of each box's bin, in ascending index order, the result is bit-identical to it.

    Args:
        points_xyz: (N, >=2) points in the sensor frame (x forward, y left), metres.
        time_offset_ns: (N,) point time minus the frame stamp, ns.
        subset: (K,) indices into the points (the points the boxes can be made of); ascending for the bit-identity.
        boxes_site: (M, >=3) boxes, centre (x, y, z) first, in the site frame.
        pose: the sensor's pose in the site frame (sensor -> site).
        n_bins: azimuth bins per rotation.

    Returns:
        (M,) uint32 offsets, or None.

    Raises:
        ValueError: for arrays of the wrong shape, ``subset`` not integer indices within the points, or ``n_bins`` < 1.
    """
    pts = np.asarray(points_xyz)
    t = np.asarray(time_offset_ns).reshape(-1)
    idx = np.asarray(subset)
    boxes = _checked(pts, t, boxes_site, n_bins)
    if idx.ndim != 1 or not (np.issubdtype(idx.dtype, np.integer) or idx.size == 0):
        raise ValueError(f"subset must be (K,) integer indices, got {idx.shape} {idx.dtype}")
    idx = idx.astype(np.int64, copy=False)
    if idx.size and (int(idx.min()) < 0 or int(idx.max()) >= pts.shape[0]):
        raise ValueError(f"subset indices must be within [0, {pts.shape[0]})")
    m = boxes.shape[0]
    if m == 0:
        return np.zeros(0, dtype=np.uint32)
    if idx.size == 0:
        return None
    width = 2.0 * np.pi / n_bins
    bb = _box_bins(boxes, pose, n_bins)
    x, y, ts = pts[idx, 0].astype(np.float64), pts[idx, 1].astype(np.float64), t[idx]
    ok = np.isfinite(x) & np.isfinite(y)
    if not ok.all():  # a point without a finite position has no azimuth (left out, as in the full binning)
        x, y, ts = x[ok], y[ok], ts[ok]
    bins = np.minimum(((np.arctan2(y, x) + np.pi) / width).astype(np.int64), n_bins - 1)
    count = np.bincount(bins, minlength=n_bins).astype(np.float64)
    if not (count[bb] > 0).all():
        return None
    total = np.bincount(bins, weights=ts.astype(np.float64), minlength=n_bins)
    return _offsets(total[bb] / count[bb])


def _box_bins(boxes: npt.NDArray[np.float64], pose: Pose, n_bins: int) -> npt.NDArray[np.int64]:
    """The azimuth bin (around the sensor) of each box centre."""
    # Box centres into the sensor frame (site = R @ sensor + t  =>  sensor = R^T (site - t)).
    local = (boxes[:, :3] - pose.translation_m) @ pose.rotation
    baz = np.arctan2(local[:, 1], local[:, 0])
    return np.minimum(((baz + np.pi) / (2.0 * np.pi / n_bins)).astype(np.int64), n_bins - 1)


def _checked(
    pts: npt.NDArray[np.generic], t: npt.NDArray[np.generic], boxes_site: npt.ArrayLike, n_bins: int
) -> npt.NDArray[np.float64]:
    """The boxes as float64, after checking the shapes of points, time offsets and boxes and the bin count."""
    boxes = np.asarray(boxes_site, dtype=np.float64)
    if boxes.ndim != 2 or boxes.shape[1] < 3:
        raise ValueError(f"boxes must be (M, >=3), got {boxes.shape}")
    if pts.ndim != 2 or pts.shape[1] < 2 or pts.shape[0] != t.shape[0]:
        raise ValueError(f"points ({pts.shape}) and time offsets ({t.shape}) disagree")
    if n_bins < 1:
        raise ValueError(f"n_bins must be >= 1, got {n_bins}")
    return boxes


def _offsets(mean_ns: npt.NDArray[np.float64]) -> npt.NDArray[np.uint32]:
    return np.clip(np.rint(mean_ns), 0, np.iinfo(np.uint32).max).astype(np.uint32)


#: Levels of the pseudo-angle table (finer: fewer candidate points, larger table).
_LEVELS = 8192
#: Angular margin around a bin within which points are binned exactly, rad: the pseudo-angle of float32 points is
#: off by under 1e-6 (in its own units, which move at least 0.5 per radian), the margin moves it by at least 1e-5.
_MARGIN_RAD = 2e-5
#: Above this share of candidate points (estimated on every _SAMPLE_STEP-th point) every point is binned.
_MAX_CANDIDATE_SHARE = 0.4
_SAMPLE_STEP = 16


def _pseudo_angle(x: npt.NDArray[np.floating], y: npt.NDArray[np.floating]) -> npt.NDArray[np.floating]:
    """A cheap function of (x, y) increasing with the azimuth over (-pi, pi], in [-2, 2] (NaN at the origin)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        p = x / (np.abs(x) + np.abs(y))
    return np.where(y < 0, p - 1.0, 1.0 - p)


def _level(q: npt.NDArray[np.floating]) -> npt.NDArray[np.int64]:
    """Table level of pseudo-angles (any level for NaN: those points are candidates anyway)."""
    with np.errstate(invalid="ignore"):
        lv = ((q + 2.0) * (_LEVELS / 4.0)).astype(np.int64)  # q >= -2: truncation is the floor
    return np.clip(lv, 0, _LEVELS - 1)


def _candidates(
    x: npt.NDArray[np.floating], y: npt.NDArray[np.floating], needed: npt.NDArray[np.int64], n_bins: int, width: float
) -> npt.NDArray[np.int64] | None:
    """Indices of the points that may lie in the ``needed`` azimuth bins (a superset), or None when that would be
    most of the points anyway."""
    if len(needed) * 2 > n_bins:
        return None
    lo = -np.pi + needed * width - _MARGIN_RAD
    hi = -np.pi + (needed + 1) * width + _MARGIN_RAD
    l_lo = _level(_pseudo_angle(np.cos(lo), np.sin(lo)))
    l_hi = _level(_pseudo_angle(np.cos(hi), np.sin(hi)))
    table = np.zeros(_LEVELS + 1, dtype=np.int64)
    wrap = (lo <= -np.pi) | (hi >= np.pi)
    np.add.at(table, l_lo[~wrap], 1)
    np.add.at(table, l_hi[~wrap] + 1, -1)
    if wrap.any():
        # The bins at +-pi: mark both ends of the table, up to the level one bin (plus the margin) inside.
        edge = np.array([-np.pi + width + _MARGIN_RAD, np.pi - width - _MARGIN_RAD])
        near_lo, near_hi = _level(_pseudo_angle(np.cos(edge), np.sin(edge))).tolist()
        table[0] += 1
        table[near_lo + 1] -= 1
        table[near_hi] += 1
        table[_LEVELS] -= 1
    marked = np.cumsum(table[:_LEVELS]) > 0
    # Points crowd where the boxes are (a front-facing crop): when a sample says most points are candidates,
    # binning them all costs less.
    step = _SAMPLE_STEP if len(x) >= 64 * _SAMPLE_STEP else 1
    if marked[_level(_pseudo_angle(x[::step], y[::step]))].mean() > _MAX_CANDIDATE_SHARE:
        return None
    q = _pseudo_angle(x, y)
    # Points at the origin or not finite (NaN pseudo-angle) are always binned exactly.
    return np.flatnonzero(marked[_level(q)] | ~np.isfinite(q))
