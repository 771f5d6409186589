"""The detector's fast paths give bit-identical results to the plain computation they replace."""

from __future__ import annotations

import numpy as np
import pytest

from services.detector.base import validate_points
from services.detector.box_time import box_time_offsets_ns
from services.detector.ground import GroundConfig, GroundModel, estimate_ground
from services.detector.grouped import group_extrema
from shared.boxes import bev_iou, nms_bev
from shared.geometry import Pose

N_BINS = 720


def plain_box_times(pts: np.ndarray, t: np.ndarray, boxes: np.ndarray, pose: Pose) -> np.ndarray:
    """Every point binned by float64 azimuth; empty box bins take the nearest filled bin (the documented rule)."""
    width = 2.0 * np.pi / N_BINS
    p = pts.astype(np.float64)
    bins = np.minimum(((np.arctan2(p[:, 1], p[:, 0]) + np.pi) / width).astype(np.int64), N_BINS - 1)
    count = np.bincount(bins, minlength=N_BINS).astype(np.float64)
    total = np.bincount(bins, weights=t.astype(np.float64), minlength=N_BINS)
    local = (boxes[:, :3].astype(np.float64) - pose.translation_m) @ pose.rotation
    bb = np.minimum(((np.arctan2(local[:, 1], local[:, 0]) + np.pi) / width).astype(np.int64), N_BINS - 1)
    filled = np.flatnonzero(count > 0)
    for i, b in enumerate(bb):
        if count[b] == 0:
            gap = np.abs(b - filled)
            bb[i] = filled[np.argmin(np.minimum(gap, N_BINS - gap))]
    return np.clip(np.rint(total[bb] / count[bb]), 0, np.iinfo(np.uint32).max).astype(np.uint32)


def test_box_times_equal_the_plain_binning_bit_for_bit() -> None:
    rng = np.random.default_rng(5)
    width = 2.0 * np.pi / N_BINS
    for case in range(60):
        n = int(rng.integers(1, 30_000))
        # Every third case: points on bin edges and at +-pi (and, below, at the origin and at signed zeros).
        edges = -np.pi + rng.integers(0, N_BINS + 1, n) * width
        az = edges if case % 3 == 0 else rng.uniform(-np.pi, np.pi, n)
        r = rng.uniform(0.3, 60.0, n)
        pts = np.stack([r * np.cos(az), r * np.sin(az), rng.normal(size=n), rng.random(n)], axis=1).astype(np.float32)
        if n > 30:
            pts[:5, :2] = 0.0
            pts[5:10, 0], pts[5:10, 1] = -2.0, 0.0
            pts[10:15, 0], pts[10:15, 1] = -2.0, -0.0
        t = rng.integers(0, 100_000_000, n).astype(np.uint32)
        m = int(rng.integers(1, 150))
        baz = rng.uniform(-np.pi, np.pi, m)
        baz[: min(m, 2)] = [np.pi, -np.pi][: min(m, 2)]
        pose = Pose(position_m=(1.5, -2.0, 3.0), rotation_deg=(0.0, 0.0, 30.0)) if case % 2 else Pose()
        local = np.stack([8.0 * np.cos(baz), 8.0 * np.sin(baz), np.zeros(m)], axis=1)
        boxes = (local @ pose.rotation.T + pose.translation_m).astype(np.float32)
        got = box_time_offsets_ns(pts, t, boxes, pose)
        assert got.dtype == np.uint32
        assert np.array_equal(got, plain_box_times(pts, t, boxes, pose)), case


def test_box_times_leave_out_points_without_a_position() -> None:
    rng = np.random.default_rng(2)
    pts = rng.uniform(-10, 10, (5000, 4)).astype(np.float32)
    t = rng.integers(0, 100_000_000, 5000).astype(np.uint32)
    bad = pts.copy()
    bad[::50, 0] = np.nan
    bad[7, 1] = np.inf
    ok = np.isfinite(bad[:, :2]).all(axis=1)
    boxes = np.array([[3.0, 1.0, 0.0], [-4.0, -4.0, 0.0]], np.float32)
    assert np.array_equal(
        box_time_offsets_ns(bad, t, boxes, Pose()), box_time_offsets_ns(bad[ok], t[ok], boxes, Pose())
    )


def test_validate_points_fast_path_keeps_finite_values_whose_sum_overflows() -> None:
    pts = np.full((10, 4), 3e38, np.float32)
    out, n_bad = validate_points(pts)
    assert n_bad == 0 and len(out) == 10
    pts[3, 2] = np.nan
    pts[4, 0] = -np.inf
    out, n_bad = validate_points(pts)
    assert n_bad == 2 and len(out) == 8


def test_floor_lookup_on_and_off_the_map() -> None:
    rng = np.random.default_rng(4)
    xyz = np.c_[rng.uniform(-20, 20, (20_000, 2)), rng.normal(0.0, 0.02, 20_000)].astype(np.float32)
    ground = estimate_ground(xyz, GroundConfig())
    nx, ny = ground.heights_m.shape
    on = ground.height_at(xyz[:, :2])
    ix = np.floor((xyz[:, 0] - ground.origin_xy_m[0]) / ground.cell_m).astype(np.int64)
    iy = np.floor((xyz[:, 1] - ground.origin_xy_m[1]) / ground.cell_m).astype(np.int64)
    assert on.dtype == np.float32 and np.array_equal(on, ground.heights_m[ix, iy])
    # One point off the map: the plane there, the map elsewhere.
    probe = np.vstack([xyz[:100, :2], [[500.0, 500.0]]]).astype(np.float32)
    got = ground.height_at(probe)
    a, b, c = ground.plane
    assert np.array_equal(got[:100], on[:100])
    assert got[100] == np.float32(a * np.float32(500.0) + b * np.float32(500.0) + c)
    assert GroundModel.flat(1.5).height_at(np.zeros((3, 2))).tolist() == [1.5, 1.5, 1.5]
    assert (nx, ny) == ground.heights_m.shape


def test_disk_maximum_equals_the_footprint_filter() -> None:
    from scipy import ndimage

    from services.detector.clusters import _disk, _disk_max

    rng = np.random.default_rng(8)
    for _ in range(100):
        h, w = (int(v) for v in rng.integers(1, 40, 2))
        values = rng.normal(size=(h, w)).astype(np.float32)
        values[rng.random((h, w)) < 0.4] = -np.inf
        disk = _disk(float(rng.uniform(0.5, 5.0)))
        want = ndimage.maximum_filter(values, footprint=disk, mode="constant", cval=-np.inf)
        got = _disk_max(values, disk)
        assert got.dtype == want.dtype and np.array_equal(got, want)


def plain_nms(boxes: np.ndarray, scores: np.ndarray, thr: float) -> np.ndarray:
    """Greedy NMS over the IoU of every pair whose bounding circles touch, from a dense matrix."""
    n = len(boxes)
    order = np.argsort(-scores, kind="stable")
    radius = 0.5 * np.hypot(boxes[:, 3], boxes[:, 4])
    dxy = boxes[:, None, :2] - boxes[None, :, :2]
    near = np.hypot(dxy[..., 0], dxy[..., 1]) <= radius[:, None] + radius[None, :]
    ii, jj = np.nonzero(np.triu(near, 1))
    iou = np.zeros((n, n))
    if ii.size:
        iou[ii, jj] = iou[jj, ii] = bev_iou(boxes[ii], boxes[jj])
    suppressed = np.zeros(n, dtype=bool)
    kept: list[int] = []
    for idx in order:
        if not suppressed[idx]:
            kept.append(int(idx))
            suppressed |= iou[idx] > thr
    return np.asarray(kept, dtype=np.int64)


def test_nms_sweep_and_sparse_suppression_equal_the_dense_greedy_loop() -> None:
    rng = np.random.default_rng(12)
    for case in range(400):
        n = int(rng.integers(0, 90))
        boxes = np.zeros((n, 7))
        boxes[:, :2] = rng.uniform(-3.0, 3.0, (n, 2)) * rng.choice([0.3, 1.0, 6.0])
        boxes[:, 3:6] = rng.uniform(0.1, 2.0, (n, 3))
        boxes[:, 6] = rng.uniform(-4.0, 4.0, n)
        if n > 5 and case % 4 == 0:  # duplicates, shared centres, a box without a position, an endless box
            boxes[1], boxes[2, :2] = boxes[0], boxes[0, :2]
            boxes[3, 0] = np.nan
            boxes[4, 3] = np.inf
        scores = rng.random(n) if case % 3 else rng.integers(0, 3, n).astype(np.float64)  # ties every third case
        thr = float(rng.choice([0.0, 0.1, 0.3, 0.7, 1.0]))
        with np.errstate(invalid="ignore"):
            want = plain_nms(boxes, scores, thr)
            got = nms_bev(boxes, scores, thr)
        assert got.dtype == np.int64 and np.array_equal(got, want), case


def test_grouped_extrema_equal_the_sequential_updates_bit_for_bit() -> None:
    rng = np.random.default_rng(13)
    signed = np.array([0.0, -0.0, 1.0, -1.0, 2.5])
    for case in range(600):
        n = int(rng.integers(0, 400))
        size = int(rng.integers(1, 12))
        dtype = np.float32 if case % 2 else np.float64
        # Zeros of both signs tied with each other every other case; scan-like runs of one group every third.
        values = (signed[rng.integers(0, 5, n)] if case % 4 < 2 else rng.normal(size=n)).astype(dtype)
        index = rng.integers(0, size, n)
        if case % 3 == 0:
            index = np.repeat(index, rng.integers(1, 6, n))[:n]
        lo_want = np.full(size, np.inf, dtype=dtype)
        hi_want = np.full(size, -np.inf, dtype=dtype)
        np.minimum.at(lo_want, index, values)
        np.maximum.at(hi_want, index, values)
        lo, hi = group_extrema(values, index, size)
        assert lo is not None and hi is not None
        assert lo.dtype == dtype and lo.tobytes() == lo_want.tobytes(), case
        assert hi.dtype == dtype and hi.tobytes() == hi_want.tobytes(), case
    with pytest.raises(ValueError, match="group indices"):
        group_extrema(np.zeros(3), np.array([0, 1, 5]), 3)
