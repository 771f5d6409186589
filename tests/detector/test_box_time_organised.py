"""The box times over the organised path's range foreground, on a ray-cast QT128 office with the firing times."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import numpy.typing as npt
import pytest
from test_range_image import PERIOD_NS, _detector, _learned, _office, _people

from services.detector.box_time import box_time_offsets_ns, subset_box_time_offsets_ns
from shared.geometry import Pose

# Floor positions seen from the office's first sensor (near, mid and far range).
PEOPLE_XY = ((8.0, 7.5), (10.5, 5.0), (4.0, 5.5), (13.0, 8.0))

TimedFrame = tuple[npt.NDArray[np.float32], npt.NDArray[np.uint16], npt.NDArray[np.uint32]]


@lru_cache(maxsize=1)
def _timed_frames() -> list[TimedFrame]:
    """Frames with the people, both returns: points (N, 4), the channel and the firing time of each point."""
    _, schedule, renderer, _ = _office()
    out = []
    for seed in range(200, 203):
        r = renderer.render(_people(PEOPLE_XY), np.random.default_rng(seed))
        pts, rings, times = [], [], []
        for k in range(r.range_m.shape[0]):
            ok = r.range_m[k] > 0
            if k == 1:
                ok &= r.range_m[1] != r.range_m[0]
            xyz = schedule.directions[ok] * r.range_m[k][ok, None]
            pts.append(np.concatenate([xyz, r.intensity[k][ok, None]], axis=1))
            rings.append(schedule.ray_channel[ok])
            times.append(schedule.ray_time_ns[ok])
        out.append(
            (
                np.concatenate(pts).astype(np.float32),
                np.concatenate(rings).astype(np.uint16),
                np.rint(np.concatenate(times)).astype(np.uint32),
            )
        )
    return out


def _own_times_ns(
    kept_pts: npt.NDArray[np.float32], kept_t: npt.NDArray[np.uint32], boxes: npt.NDArray[np.float32], pose: Pose
) -> npt.NDArray[np.float64]:
    """Mean firing time of the kept points inside each box, ns (NaN: none, or on both sides of the frame's cut)."""
    xyz = kept_pts[:, :3].astype(np.float64) @ pose.rotation.T + pose.translation_m
    out = np.full(len(boxes), np.nan)
    for i, (x, y, z, length, width, height, yaw) in enumerate(boxes.astype(np.float64)):
        dx, dy = xyz[:, 0] - x, xyz[:, 1] - y
        u, v = dx * np.cos(yaw) + dy * np.sin(yaw), dy * np.cos(yaw) - dx * np.sin(yaw)
        inside = (np.abs(u) <= length / 2) & (np.abs(v) <= width / 2) & (np.abs(xyz[:, 2] - z) <= height / 2)
        if inside.any() and np.ptp(kept_t[inside]) < PERIOD_NS / 2:
            out[i] = kept_t[inside].mean()
    return out


def test_the_organised_path_reports_its_range_foreground_for_the_box_times() -> None:
    pose = _office()[3]
    det = _detector()
    first_pts, first_ring, _ = _timed_frames()[0]
    det.detect(first_pts, pose, 0, ring=first_ring)
    assert det.last_kept_index is None  # learning: every point may make a box
    k0 = _learned(det)
    for k, (pts, ring, t) in enumerate(_timed_frames()):
        d = det.detect(pts, pose, (k0 + k) * PERIOD_NS, ring=ring)
        kept = det.last_kept_index
        assert d.extras["organised"] == 1.0 and kept is not None
        assert len(kept) == d.extras["points_range_foreground"] < 0.1 * len(pts)
        assert kept.dtype == np.int64 and (np.diff(kept) > 0).all() and kept[0] >= 0 and kept[-1] < len(pts)
        people = d.boxes[d.scores >= 0.5]
        assert len(people) >= 3
        sub = subset_box_time_offsets_ns(pts, t, kept, people, pose)
        every = box_time_offsets_ns(pts, t, people, pose)
        assert sub is not None  # the people's centre bins hold some of their own returns
        # The QT128's channels fire up to 10 degrees (2.8 ms) apart in azimuth: over all points a bin also holds
        # floor and wall returns of other channels than the person's, over the foreground mostly the person's.
        own = _own_times_ns(pts[kept], t[kept], people, pose)
        has = np.isfinite(own)
        assert has.sum() >= 3
        err_sub, err_all = np.abs(sub[has] - own[has]), np.abs(every[has] - own[has])
        assert err_sub.max() <= 1e6 and err_sub.sum() < err_all.sum()
    # Without channels (the unorganised path) or for a refused frame there is no subset.
    det.detect(pts, pose, (k0 + 10) * PERIOD_NS)
    assert det.last_kept_index is None
    det.detect(pts, pose, (k0 + 11) * PERIOD_NS, ring=ring)
    assert det.last_kept_index is not None
    with pytest.raises(ValueError):
        det.detect(pts[:, :3], pose, (k0 + 12) * PERIOD_NS, ring=ring)
    assert det.last_kept_index is None


def test_the_kept_indices_are_rows_of_the_frame_given_with_non_finite_rows() -> None:
    pose = _office()[3]
    det = _detector()
    k0 = _learned(det)
    pts, ring, _ = _timed_frames()[0]
    det.detect(pts, pose, k0 * PERIOD_NS, ring=ring)
    clean = det.last_kept_index
    assert clean is not None and len(clean) > 0
    bad = np.full((3, 4), np.nan, np.float32)
    at = len(pts) // 2
    with_nan = np.concatenate([bad[:1], pts[:at], bad[1:], pts[at:]])
    ring_nan = np.concatenate([ring[:1], ring[:at], ring[:2], ring[at:]])
    d = det.detect(with_nan, pose, (k0 + 1) * PERIOD_NS, ring=ring_nan)
    kept = det.last_kept_index
    assert d.extras["points_dropped_nonfinite"] == 3.0 and kept is not None
    np.testing.assert_array_equal(with_nan[kept], pts[clean])
