"""The detector's fast paths give bit-identical results to the plain computation they replace."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from services.detector.base import validate_points
from services.detector.box_time import box_time_offsets_ns
from services.detector.clusters import ClusterConfig, _disk, cluster_points
from services.detector.ground import GroundConfig, GroundModel, estimate_ground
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


def plain_split(
    sub_h: np.ndarray, sub_mask: np.ndarray, cfg: ClusterConfig, disk: np.ndarray, ring: np.ndarray
) -> tuple[np.ndarray, bool] | None:
    """One component split around its head peaks, with footprint filters on its bounding box."""
    c = cfg.cell_m
    local_max = ndimage.maximum_filter(
        np.where(sub_mask, sub_h, -np.inf), footprint=disk, mode="constant", cval=-np.inf
    )
    ci0, cj0 = np.nonzero(sub_mask & (sub_h >= local_max) & (sub_h >= cfg.seed_min_height_m))
    r = ring.shape[0] // 2
    padded = np.pad(np.where(sub_mask, sub_h, np.nan), r, constant_values=np.nan)
    di, dj = np.nonzero(ring)
    ci, cj = [], []
    for i, j in zip(ci0, cj0, strict=True):
        around = np.sort(padded[i + di, j + dj])
        n_valid = int(np.isfinite(around).sum())
        low = around[int(np.floor(cfg.prominence_percentile / 100.0 * max(n_valid - 1, 0)))]
        if sub_h[i, j] - low >= cfg.seed_prominence_m:
            ci.append(i)
            cj.append(j)
    if not ci:
        return None
    seeds: list[tuple[int, int]] = []
    for k in np.argsort(-sub_h[ci, cj], kind="stable"):
        p = (int(ci[k]), int(cj[k]))
        if all((p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 >= (cfg.seed_separation_m / c) ** 2 for q in seeds):
            seeds.append(p)
    mi, mj = np.nonzero(sub_mask)
    sd = np.asarray(seeds, dtype=np.float64)
    d2 = (mi[:, None] - sd[None, :, 0]) ** 2 + (mj[:, None] - sd[None, :, 1]) ** 2
    nearest = np.argmin(d2, axis=1)
    close = d2[np.arange(len(mi)), nearest] <= (cfg.assign_radius_m / c) ** 2
    out = np.zeros(sub_mask.shape, dtype=np.int64)
    out[mi, mj] = nearest + 1
    if close.mean() >= cfg.group_explained_share:
        return out, True
    rest = np.zeros(sub_mask.shape, dtype=bool)
    rest[mi[~close], mj[~close]] = True
    rest_labels, _ = ndimage.label(rest, structure=np.ones((3, 3)))
    out[rest] = rest_labels[rest] + len(seeds)
    return out, False


def plain_cluster_points(
    xy: np.ndarray, h: np.ndarray, cfg: ClusterConfig, splits: list[bool]
) -> tuple[np.ndarray, ...]:
    """The clustering with ``ufunc.at``, full-grid filters and one component split at a time (``splits`` gets
    whether each split component was a group)."""
    band = np.flatnonzero((h >= cfg.min_height_m) & (h <= cfg.max_height_m))
    high = (h > cfg.tall_height_m) & (h <= cfg.tall_check_m)
    c = cfg.cell_m
    x0, y0 = float(xy[band, 0].min()), float(xy[band, 1].min())
    ix = ((xy[band, 0] - x0) / c).astype(np.int64)
    iy = ((xy[band, 1] - y0) / c).astype(np.int64)
    nx, ny = int(ix.max()) + 1, int(iy.max()) + 1
    flat = ix * ny + iy
    hmax = np.full(nx * ny, -np.inf, dtype=np.float32)
    np.maximum.at(hmax, flat, h[band])
    hmax_2d = hmax.reshape(nx, ny)
    tall = np.zeros((nx, ny), dtype=bool)
    hix = np.floor((xy[high, 0] - x0) / c).astype(np.int64)
    hiy = np.floor((xy[high, 1] - y0) / c).astype(np.int64)
    ok = (hix >= 0) & (hix < nx) & (hiy >= 0) & (hiy < ny)
    tall[hix[ok], hiy[ok]] = True
    tall |= np.isfinite(hmax_2d) & (hmax_2d > cfg.tall_height_m)
    labels_2d, n_comp = ndimage.label(np.isfinite(hmax_2d) & ~tall, structure=np.ones((3, 3)))
    margin = round(cfg.tall_margin_m / c)
    near_2d = np.zeros((nx, ny), dtype=bool)
    if margin:
        big = np.where(tall, n_comp + 1, labels_2d)
        size = 2 * margin + 1
        near_max = ndimage.maximum_filter(big, size=size, mode="constant", cval=0)
        near_min = ndimage.minimum_filter(
            np.where(big > 0, big, n_comp + 2), size=size, mode="constant", cval=n_comp + 2
        )
        near_2d = (labels_2d > 0) & ((near_max != labels_2d) | ((near_min != labels_2d) & (near_min <= n_comp + 1)))
    next_label, residual = n_comp + 1, []
    disk, ring = _disk(cfg.seed_radius_m / c), _disk(cfg.prominence_radius_m / c)
    for comp_id, slc in enumerate(ndimage.find_objects(labels_2d), start=1):
        ext = max(slc[0].stop - slc[0].start, slc[1].stop - slc[1].start)
        if ext <= cfg.split_extent_m / c or ext > cfg.max_split_extent_m / c:
            continue
        sub_mask = labels_2d[slc] == comp_id
        result = plain_split(hmax_2d[slc], sub_mask, cfg, disk, ring)
        if result is None:
            continue
        split, group = result
        splits.append(group)
        n_new = int(split.max())
        remap = np.concatenate([[0, comp_id], np.arange(next_label, next_label + n_new - 1)])
        labels_2d[slc][sub_mask] = remap[split[sub_mask]]
        if not group:
            residual += [*range(next_label, next_label + n_new - 1), comp_id]
        next_label += n_new - 1
    point_labels = labels_2d.reshape(-1)[flat]
    keep = point_labels > 0
    good = np.bincount(point_labels[keep], minlength=next_label) >= cfg.min_points
    good[0] = False
    sel = good[point_labels[keep]]
    is_residual = np.zeros(next_label, dtype=bool)
    is_residual[residual] = True
    dense = np.cumsum(good) - 1
    idx, lab = band[keep][sel], dense[point_labels[keep][sel]]
    return idx, lab, near_2d.reshape(-1)[flat[keep][sel]], is_residual[good]


def crowd_scene(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Points of people (alone, side by side, in groups), low furniture, walls and poles: site xy and heights."""
    parts = []
    for _ in range(int(rng.integers(3, 25))):
        centre = rng.uniform(-12.0, 12.0, 2)
        kind = rng.integers(0, 4)
        if kind < 2:  # people, one or several shoulder to shoulder
            for k in range(int(rng.integers(1, 5))):
                n = int(rng.integers(20, 400))
                r = np.abs(rng.normal(0.0, 0.15, n))
                a = rng.uniform(0.0, 2.0 * np.pi, n)
                top = rng.uniform(1.4, 2.0)
                hh = rng.uniform(0.0, top, n)
                rad = np.where(hh > top - 0.25, 0.4 * r, r)
                xy = centre + [0.5 * k, 0.1 * k] + np.c_[rad * np.cos(a), rad * np.sin(a)]
                parts.append(np.c_[xy, hh])
        elif kind == 2:  # low furniture or a car
            n = int(rng.integers(50, 800))
            size = rng.uniform(0.5, 4.0, 2)
            parts.append(
                np.c_[centre + rng.uniform(-0.5, 0.5, (n, 2)) * size, rng.uniform(0.0, rng.uniform(0.5, 1.6), n)]
            )
        else:  # a wall or a pole with points above the person band
            n = int(rng.integers(50, 800))
            t = rng.uniform(0.0, rng.uniform(0.1, 6.0), n)
            parts.append(np.c_[centre[0] + t, centre[1] + rng.normal(0.0, 0.03, n), rng.uniform(0.0, 3.0, n)])
    pts = np.concatenate(parts)
    pts = pts[rng.permutation(len(pts))] if rng.random() < 0.5 else pts  # scan-like runs or shuffled
    return pts[:, :2].astype(np.float32), pts[:, 2].astype(np.float32)


def test_clustering_equals_the_per_component_splitting() -> None:
    rng = np.random.default_rng(21)
    splits: list[bool] = []
    for case in range(80):
        xy, h = crowd_scene(rng)
        cfg = ClusterConfig()
        if case % 4 == 1:
            cfg = ClusterConfig(split_extent_m=0.4, group_explained_share=0.5, seed_prominence_m=0.0)
        elif case % 4 == 2:
            cfg = ClusterConfig(cell_m=0.2, tall_margin_m=0.0, assign_radius_m=0.3, prominence_percentile=0.0)
        elif case % 4 == 3:
            cfg = ClusterConfig(min_height_m=0.0, seed_min_height_m=0.0, seed_radius_m=0.6, tall_margin_m=0.6)
        idx, lab, near, residual = plain_cluster_points(xy, h, cfg, splits)
        got = cluster_points(xy, h, cfg)
        assert got.count == len(residual), case
        for want, have in (
            (idx, got.point_index),
            (lab, got.labels),
            (near, got.near_tall),
            (residual, got.split_residual),
        ):
            assert have.dtype == want.dtype and np.array_equal(have, want), case
    # Both kinds of split were exercised (groups of people, and residuals whose rest forms further parts).
    assert sum(splits) > 20 and len(splits) - sum(splits) > 20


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
