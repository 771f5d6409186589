"""Foreground clustering on a bird's-eye-view grid, with person-aware splitting.

1. Points between ``min_height_m`` and ``max_height_m`` above the floor are binned in BEV cells.
2. Cells that hold points above ``tall_height_m`` (walls, poles, tree trunks, trucks) are set apart, so a person
   standing against a wall is not merged into it.
3. The remaining cells are grouped by 8-connected components.
4. A component wider than ``split_extent_m`` (people walking side by side, a person beside a car) is split around
   its head peaks: cells whose highest point is a local maximum, at least ``seed_min_height_m`` high and at least
   ``seed_prominence_m`` above a low percentile of the occupied cells around it. Cells go to the nearest peak
   within ``assign_radius_m``; the rest forms further clusters (so one peak is enough to cut a person from a
   low cabinet or a car). When the peaks do not explain nearly all of the
   component (a person beside a car, or a vehicle's roof line), the parts are flagged as split residuals.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field
from scipy import ndimage

from services.detector.grouped import group_extrema

F32 = npt.NDArray[np.float32]
I64 = npt.NDArray[np.int64]

_EIGHT = np.ones((3, 3), dtype=bool)


class ClusterConfig(BaseModel):
    """Options of the BEV clustering."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    cell_m: float = Field(0.12, gt=0.02, le=1.0, description="BEV cell size, metres.")
    min_height_m: float = Field(
        0.2, ge=0.0, le=1.0, description="Points lower than this above the floor are floor or noise, metres."
    )
    max_height_m: float = Field(
        2.5, gt=0.5, le=5.0, description="Points higher than this above the floor (ceilings, canopies) are ignored, m."
    )
    tall_height_m: float = Field(
        2.25,
        gt=0.5,
        le=5.0,
        description="Cells holding points above this height are structure (walls, poles), not people, metres.",
    )
    tall_check_m: float = Field(
        2.5,
        gt=0.5,
        le=10.0,
        description="Points up to this height above the floor mark tall cells (higher ones, such as tree crowns "
        "over a person, do not), metres.",
    )
    tall_margin_m: float = Field(
        0.25,
        ge=0.0,
        le=2.0,
        description="Cells this close to a tall cell or another component count as touching structure, metres.",
    )
    max_grid_cells: int = Field(
        4_000_000, ge=1000, description="Cap on BEV grid cells; points beyond it (very far) are not clustered."
    )
    min_points: int = Field(3, ge=1, le=1000, description="Fewest points in a cluster.")
    split_extent_m: float = Field(
        0.75, gt=0.2, le=10.0, description="Clusters whose BEV bounding extent exceeds this are split by peaks, m."
    )
    max_split_extent_m: float = Field(
        15.0,
        gt=0.2,
        le=20.0,
        description="Components larger than this are not split (their size keeps them from being person "
        "candidates); below it a person beside a row of cars or a long desk is still cut out, metres.",
    )
    seed_min_height_m: float = Field(0.9, ge=0.0, le=3.0, description="Lowest height of a head peak, metres.")
    seed_radius_m: float = Field(
        0.3, gt=0.0, le=2.0, description="Radius within which a head peak is the highest cell, metres."
    )
    seed_prominence_m: float = Field(
        0.2,
        ge=0.0,
        le=2.0,
        description="Height of a peak above the prominence_percentile of the occupied cells around it, metres.",
    )
    prominence_radius_m: float = Field(
        0.4, gt=0.0, le=2.0, description="Radius of the neighbourhood a peak's prominence is measured in, metres."
    )
    prominence_percentile: float = Field(
        30.0, ge=0.0, le=100.0, description="Percentile of the neighbourhood heights a peak must rise above, %."
    )
    seed_separation_m: float = Field(0.4, gt=0.0, le=2.0, description="Closest distance of two head peaks, metres.")
    group_explained_share: float = Field(
        0.85,
        gt=0.0,
        le=1.0,
        description="Share of a split component's cells near its peaks above which it is a group of people "
        "(otherwise the parts are split residuals, scored lower).",
    )
    assign_radius_m: float = Field(
        0.5, gt=0.0, le=2.0, description="Cells within this BEV distance of a peak join its person, metres."
    )


@dataclass(frozen=True)
class Clusters:
    """Point indices grouped into clusters.

    Attributes:
        point_index: indices (into the clustered point array) of every clustered point.
        labels: ``(len(point_index),)`` cluster id of each of those points, ``0 .. count - 1``.
        count: number of clusters.
        near_tall: ``(len(point_index),)`` whether each point's cell lies within ``tall_margin_m`` of a tall cell
            or of another component (before splitting): fragments of walls, vehicles and vegetation are mostly
            such points; a person beside a wall only on one side.
        split_residual: ``(count,)`` clusters cut out of a larger component that their peaks did not explain (a
            person beside a car, or fragments of a vehicle): weaker evidence, scored lower.
    """

    point_index: I64
    labels: I64
    count: int
    near_tall: npt.NDArray[np.bool_]
    split_residual: npt.NDArray[np.bool_]


def _disk(radius_cells: float) -> npt.NDArray[np.bool_]:
    r = max(int(np.ceil(radius_cells)), 1)
    yy, xx = np.mgrid[-r : r + 1, -r : r + 1]
    return np.asarray((xx * xx + yy * yy) <= radius_cells * radius_cells + 1e-9)


def _padded(values: F32, r: int, fill: float) -> F32:
    """``values`` with ``r`` cells of ``fill`` around (``np.pad`` costs more in its set-up than in the copy here)."""
    h, w = values.shape
    out = np.full((h + 2 * r, w + 2 * r), fill, dtype=values.dtype)
    out[r : r + h, r : r + w] = values
    return out


def _disk_max(values: F32, disk: npt.NDArray[np.bool_]) -> F32:
    """Maximum over a symmetric odd-sized footprint, -inf outside the array (the same values as
    ``ndimage.maximum_filter(..., footprint=disk, mode="constant", cval=-inf)``, as shifted maxima: faster on the
    small arrays of one component)."""
    r = disk.shape[0] // 2
    h, w = values.shape
    padded = _padded(values, r, -np.inf)
    out = np.full(values.shape, -np.inf, dtype=values.dtype)
    for di, dj in zip(*np.nonzero(disk), strict=True):
        np.maximum(out, padded[di : di + h, dj : dj + w], out=out)
    return out


def _split_component(
    sub_hmax: F32,
    sub_mask: npt.NDArray[np.bool_],
    config: ClusterConfig,
    disk: npt.NDArray[np.bool_],
    ring_disk: npt.NDArray[np.bool_],
) -> tuple[npt.NDArray[np.int64], bool] | None:
    """Labels (1..K) for the cells of one oversized component split around head peaks, and whether the peaks explain
    the whole component (a group of people); None when not split. ``disk`` and ``ring_disk`` are the footprints of
    ``seed_radius_m`` and ``prominence_radius_m`` in cells (made once per frame)."""
    c = config.cell_m
    hmax_lo = np.where(sub_mask, sub_hmax, -np.inf)
    local_max = _disk_max(hmax_lo, disk)
    # Prominence against a low percentile of the occupied cells around the peak (the shoulders of a person; the
    # same roof or side wall height for a vehicle), robust to the beam-pattern noise of flat surfaces.
    filled = np.where(sub_mask, sub_hmax, np.nan)
    ci0, cj0 = np.nonzero(sub_mask & (sub_hmax >= local_max) & (sub_hmax >= config.seed_min_height_m))
    if len(ci0) == 0:
        return None
    r = ring_disk.shape[0] // 2
    padded = _padded(filled, r, np.nan)
    di, dj = np.nonzero(ring_disk)
    di, dj = di - r, dj - r
    around = padded[ci0[:, None] + r + di[None, :], cj0[:, None] + r + dj[None, :]]
    ordered = np.sort(around, axis=1)  # NaN (empty cells) sort last
    n_valid = np.isfinite(ordered).sum(axis=1)
    rank = np.floor(config.prominence_percentile / 100.0 * np.maximum(n_valid - 1, 0)).astype(np.int64)
    low = ordered[np.arange(len(ordered)), rank]
    prominent = sub_hmax[ci0, cj0] - low >= config.seed_prominence_m
    cand = np.zeros(sub_mask.shape, dtype=bool)
    cand[ci0[prominent], cj0[prominent]] = True
    ci, cj = np.nonzero(cand)
    if len(ci) == 0:
        return None
    order = np.argsort(-sub_hmax[ci, cj], kind="stable")
    seeds: list[tuple[int, int]] = []
    sep2 = (config.seed_separation_m / c) ** 2
    for k in order:
        p = (int(ci[k]), int(cj[k]))
        if all((p[0] - s[0]) ** 2 + (p[1] - s[1]) ** 2 >= sep2 for s in seeds):
            seeds.append(p)
    mi, mj = np.nonzero(sub_mask)
    s = np.asarray(seeds, dtype=np.float64)
    d2 = (mi[:, None] - s[None, :, 0]) ** 2 + (mj[:, None] - s[None, :, 1]) ** 2
    nearest = np.argmin(d2, axis=1)
    close = d2[np.arange(len(mi)), nearest] <= (config.assign_radius_m / c) ** 2
    out = np.zeros(sub_mask.shape, dtype=np.int64)
    out[mi[close], mj[close]] = nearest[close] + 1
    if close.mean() >= config.group_explained_share:
        # A group of people: the cells left over are stragglers of the nearest person.
        out[mi[~close], mj[~close]] = nearest[~close] + 1
        return out, True
    rest = np.zeros(sub_mask.shape, dtype=bool)
    rest[mi[~close], mj[~close]] = True
    if rest.any():
        rest_labels, _n_rest = ndimage.label(rest, structure=_EIGHT)
        out[rest] = rest_labels[rest] + len(seeds)
    return out, False


def cluster_points(xy: F32, height_m: F32, config: ClusterConfig) -> Clusters:
    """Cluster ``(N, 2)`` site positions with their heights above the floor ``(N,)``.

    Returns indices into the inputs and a cluster id per clustered point; points outside the height band, in tall
    cells or in clusters smaller than ``min_points`` are left out.
    """
    band = np.flatnonzero((height_m >= config.min_height_m) & (height_m <= config.max_height_m))
    high = (height_m > config.tall_height_m) & (height_m <= config.tall_check_m)
    empty = Clusters(np.zeros(0, np.int64), np.zeros(0, np.int64), 0, np.zeros(0, dtype=bool), np.zeros(0, dtype=bool))
    if len(band) == 0:
        return empty
    c = config.cell_m
    bxy = xy[band]
    bh = height_m[band]
    x0 = float(bxy[:, 0].min())
    y0 = float(bxy[:, 1].min())
    ix = ((bxy[:, 0] - x0) / c).astype(np.int64)
    iy = ((bxy[:, 1] - y0) / c).astype(np.int64)
    nx, ny = int(ix.max()) + 1, int(iy.max()) + 1
    if nx * ny > config.max_grid_cells:
        # Keep the cells nearest the origin of the data's bounding box; clip the grid to the cap.
        side = int(np.sqrt(config.max_grid_cells))
        keep = (ix < side) & (iy < side)
        band, bh, ix, iy = band[keep], bh[keep], ix[keep], iy[keep]
        if len(band) == 0:
            return empty
        nx, ny = int(ix.max()) + 1, int(iy.max()) + 1
    flat = ix * ny + iy
    _, hmax = group_extrema(bh.astype(np.float32, copy=False), flat, nx * ny, want_min=False)
    assert hmax is not None
    hmax_2d = hmax.reshape(nx, ny)
    tall = np.zeros(nx * ny, dtype=bool)
    if high.any():
        hix = np.floor((xy[high, 0] - x0) / c).astype(np.int64)
        hiy = np.floor((xy[high, 1] - y0) / c).astype(np.int64)
        ok = (hix >= 0) & (hix < nx) & (hiy >= 0) & (hiy < ny)
        tall[hix[ok] * ny + hiy[ok]] = True
    tall_2d = tall.reshape(nx, ny) | (np.isfinite(hmax_2d) & (hmax_2d > config.tall_height_m))
    occupied = np.isfinite(hmax_2d) & ~tall_2d
    labels_2d, n_comp = ndimage.label(occupied, structure=_EIGHT)
    if n_comp == 0:
        return empty
    # Cells within tall_margin_m of another component or of tall structure: clutter (vegetation, vehicle and
    # wall fragments) is mostly such cells, a person standing in free space has few.
    margin = round(config.tall_margin_m / c)
    if margin:
        big = np.where(tall_2d, n_comp + 1, labels_2d)
        size = 2 * margin + 1
        near_max = ndimage.maximum_filter(big, size=size, mode="constant", cval=0)
        near_min = ndimage.minimum_filter(
            np.where(big > 0, big, n_comp + 2), size=size, mode="constant", cval=n_comp + 2
        )
        near_tall_2d = (labels_2d > 0) & (
            (near_max != labels_2d) | ((near_min != labels_2d) & (near_min <= n_comp + 1))
        )
    else:
        near_tall_2d = np.zeros_like(occupied)
    split_cells = config.split_extent_m / c
    max_split_cells = config.max_split_extent_m / c
    next_label = n_comp + 1
    residual_split: list[int] = []
    disk = _disk(config.seed_radius_m / c)
    ring_disk = _disk(config.prominence_radius_m / c)
    for comp_id, slc in enumerate(ndimage.find_objects(labels_2d), start=1):
        if slc is None:
            continue
        ext_i = slc[0].stop - slc[0].start
        ext_j = slc[1].stop - slc[1].start
        if max(ext_i, ext_j) <= split_cells or max(ext_i, ext_j) > max_split_cells:
            continue
        sub_mask = labels_2d[slc] == comp_id
        result = _split_component(hmax_2d[slc], sub_mask, config, disk, ring_disk)
        if result is None:
            continue
        split, group = result
        sub = labels_2d[slc]
        n_new = int(split.max())
        # Part 1 keeps the component id; the others get fresh ids.
        remap = np.concatenate([[0, comp_id], np.arange(next_label, next_label + n_new - 1)])
        sub[sub_mask] = remap[split[sub_mask]]
        if not group:
            residual_split.extend(range(next_label, next_label + n_new - 1))
            residual_split.append(comp_id)
        next_label += n_new - 1
    point_labels = labels_2d.reshape(-1)[flat]
    keep = point_labels > 0
    idx = band[keep]
    lab = point_labels[keep]
    counts = np.bincount(lab, minlength=next_label)
    good = counts >= config.min_points
    good[0] = False
    dense = np.cumsum(good) - 1
    sel = good[lab]
    near = near_tall_2d.reshape(-1)[flat[keep][sel]]
    is_residual = np.zeros(next_label, dtype=bool)
    is_residual[residual_split] = True
    return Clusters(
        idx[sel].astype(np.int64), dense[lab[sel]].astype(np.int64), int(good.sum()), near, is_residual[good]
    )
