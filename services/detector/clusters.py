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


class _Windows:
    """Square windows of a grid around given cells, read by flat index from a padded copy of the cells' bounding
    box (``fill`` outside the grid): far cheaper than padding the whole grid for a few thousand cells."""

    def __init__(self, ci: I64, cj: I64, shape: tuple[int, int], pad: int) -> None:
        self.i0, self.j0 = int(ci.min()) - pad, int(cj.min()) - pad
        self.shape = (int(ci.max()) + pad + 1 - self.i0, int(cj.max()) + pad + 1 - self.j0)
        self.grid_shape = shape
        self.base = (ci - self.i0) * self.shape[1] + (cj - self.j0)

    def source(self, grid: npt.NDArray[np.generic], fill: float) -> npt.NDArray[np.generic]:
        """The flattened padded box of ``grid``."""
        out = np.full(self.shape, fill, dtype=grid.dtype)
        gi0, gj0 = max(self.i0, 0), max(self.j0, 0)
        gi1 = min(self.i0 + self.shape[0], self.grid_shape[0])
        gj1 = min(self.j0 + self.shape[1], self.grid_shape[1])
        out[gi0 - self.i0 : gi1 - self.i0, gj0 - self.j0 : gj1 - self.j0] = grid[gi0:gi1, gj0:gj1]
        return out.reshape(-1)

    def offset(self, di: int, dj: int) -> int:
        """Flat offset of the cell ``(di, dj)`` away."""
        return di * self.shape[1] + dj


def _split_components(
    hmax_2d: F32, labels_2d: npt.NDArray[np.int32], cells: tuple[I64, I64, I64], n_comp: int, config: ClusterConfig
) -> tuple[int, list[int]]:
    """Split every oversized component around its head peaks, all components at once; ``labels_2d`` is relabelled
    in place. Returns the next free label and the labels of split residuals.

    Per component (those whose bounding extent lies in ``(split_extent_m, max_split_extent_m]``): head peaks are
    cells whose height is the maximum of the component's cells within ``seed_radius_m`` and rises
    ``seed_prominence_m`` above the ``prominence_percentile`` of the component's cells within
    ``prominence_radius_m``; seeds are taken highest first, at least ``seed_separation_m`` apart (ties in raster
    order); cells join the nearest seed within ``assign_radius_m``. When that explains ``group_explained_share`` of
    the cells, the rest join their nearest seed too (a group of people); otherwise the rest form further parts by
    8-connectivity, numbered in raster order, and all parts are split residuals. Part 1 keeps the component's label,
    the other parts take fresh labels in component order. A component without a peak is left whole. ``cells`` are
    the labelled cells (rows, columns, labels) in raster order.
    """
    c = config.cell_m
    next_label = n_comp + 1
    slices = ndimage.find_objects(labels_2d)
    ext = np.array([max(s[0].stop - s[0].start, s[1].stop - s[1].start) if s else 0 for s in slices], np.int64)
    todo = np.zeros(n_comp + 1, dtype=bool)
    todo[1:] = (ext > config.split_extent_m / c) & (ext <= config.max_split_extent_m / c)
    if not todo.any():
        return next_label, []
    disk = _disk(config.seed_radius_m / c)
    ring = _disk(config.prominence_radius_m / c)
    r_disk, r_ring = disk.shape[0] // 2, ring.shape[0] // 2
    pad = max(r_disk, r_ring)
    sel = np.flatnonzero(todo[cells[2]])  # the cells of the components to split, raster order
    ci, cj, cl = cells[0][sel], cells[1][sel], cells[2][sel]
    ch = hmax_2d[ci, cj]
    # Peaks: the highest of the component's cells within the seed radius, high enough.
    pk = np.flatnonzero(ch >= config.seed_min_height_m)
    if len(pk) == 0:
        return next_label, []
    pi, pj, pl, ph = ci[pk], cj[pk], cl[pk], ch[pk]
    win = _Windows(pi, pj, labels_2d.shape, pad)
    lab_src, h_src = win.source(labels_2d, 0), win.source(hmax_2d, -np.inf)
    local_max = np.full(len(pk), -np.inf, dtype=hmax_2d.dtype)
    for di, dj in zip(*np.nonzero(disk), strict=True):
        at = win.base + win.offset(int(di) - r_disk, int(dj) - r_disk)
        np.maximum(local_max, np.where(lab_src[at] == pl, h_src[at], -np.inf), out=local_max)
    top = ph >= local_max
    pi, pj, pl, ph, base = pi[top], pj[top], pl[top], ph[top], win.base[top]
    # Prominence against a low percentile of the component's cells around the peak (the shoulders of a person; the
    # same roof or side wall height for a vehicle), robust to the beam-pattern noise of flat surfaces.
    ri, rj = np.nonzero(ring)
    at = base[:, None] + ((ri - r_ring) * win.shape[1] + (rj - r_ring))[None, :]
    around = np.where(lab_src[at] == pl[:, None], h_src[at], np.nan)
    ordered = np.sort(around, axis=1)  # NaN (cells of no or another component) sort last
    n_valid = np.isfinite(ordered).sum(axis=1)
    rank = np.floor(config.prominence_percentile / 100.0 * np.maximum(n_valid - 1, 0)).astype(np.int64)
    low = ordered[np.arange(len(ordered)), rank]
    prominent = ph - low >= config.seed_prominence_m
    pi, pj, pl, ph = pi[prominent], pj[prominent], pl[prominent], ph[prominent]
    if len(pi) == 0:
        return next_label, []
    # Seeds per component: highest first (stable: raster order among equal heights), kept apart.
    sep2 = (config.seed_separation_m / c) ** 2
    seeds: dict[int, list[tuple[int, int]]] = {}
    for k in np.lexsort((-ph, pl)).tolist():
        p = (int(pi[k]), int(pj[k]))
        taken = seeds.setdefault(int(pl[k]), [])
        if all((p[0] - s[0]) ** 2 + (p[1] - s[1]) ** 2 >= sep2 for s in taken):
            taken.append(p)
    comps = np.fromiter(seeds, dtype=np.int64, count=len(seeds))  # ascending: candidates were sorted by label
    slot = np.full(n_comp + 1, -1, dtype=np.int64)
    slot[comps] = np.arange(len(comps))
    n_seeds = np.array([len(seeds[int(k)]) for k in comps], dtype=np.int64)
    seed_xy = np.full((len(comps), int(n_seeds.max()), 2), np.nan)
    for row, k in enumerate(comps.tolist()):
        seed_xy[row, : n_seeds[row]] = seeds[k]
    # Cells to their nearest seed (squared BEV distance in cells; padding slots never win).
    cell = np.flatnonzero(slot[cl] >= 0)
    mi, mj, ms = ci[cell], cj[cell], slot[cl[cell]]
    s_xy = seed_xy[ms]
    d2 = (mi[:, None] - s_xy[:, :, 0]) ** 2 + (mj[:, None] - s_xy[:, :, 1]) ** 2
    d2[np.isnan(d2)] = np.inf
    nearest = np.argmin(d2, axis=1)
    close = d2[np.arange(len(mi)), nearest] <= (config.assign_radius_m / c) ** 2
    n_cells = np.bincount(ms, minlength=len(comps)).astype(np.float64)
    share = np.bincount(ms, weights=close, minlength=len(comps)) / n_cells
    group = share >= config.group_explained_share
    part = nearest + 1
    # The unexplained rest of the other components: parts by 8-connectivity (components never touch, so one
    # labelling of the whole grid gives each component's parts, in raster order of their first cell).
    rest = ~close & ~group[ms]
    n_rest = np.zeros(len(comps), dtype=np.int64)
    if rest.any():
        # On the bounding box of the rest cells (raster order within a box is raster order on the grid).
        ri, rj = mi[rest] - mi[rest].min(), mj[rest] - mj[rest].min()
        rest_2d = np.zeros((int(ri.max()) + 1, int(rj.max()) + 1), dtype=bool)
        rest_2d[ri, rj] = True
        rest_labels, n_all = ndimage.label(rest_2d, structure=_EIGHT)
        g = rest_labels[ri, rj]
        g_comp = np.zeros(n_all + 1, dtype=np.int64)
        g_comp[g] = ms[rest]
        g_comp = g_comp[1:]
        by_comp = np.argsort(g_comp, kind="stable")  # labels of one component stay in raster order
        n_rest = np.bincount(g_comp, minlength=len(comps))
        local = np.empty(n_all, dtype=np.int64)
        local[by_comp] = np.arange(n_all) - np.repeat(np.cumsum(n_rest) - n_rest, n_rest)
        part[rest] = n_seeds[ms[rest]] + local[g - 1] + 1
    n_new = n_seeds + n_rest
    first_new = next_label + np.cumsum(n_new - 1) - (n_new - 1)
    labels_2d[mi, mj] = np.where(part == 1, comps[ms], first_new[ms] + part - 2)
    residual: list[int] = []
    for row in np.flatnonzero(~group).tolist():
        residual.extend(range(int(first_new[row]), int(first_new[row] + n_new[row] - 1)))
        residual.append(int(comps[row]))
    return next_label + int((n_new - 1).sum()), residual


def _near_other(
    labels_2d: npt.NDArray[np.int32], tall_2d: npt.NDArray[np.bool_], cells: tuple[I64, I64, I64], margin: int
) -> npt.NDArray[np.bool_]:
    """Labelled cells with a tall cell or a cell of another component within ``margin`` cells (Chebyshev).

    The square window is looked at only around the labelled ``cells`` (rows, columns, labels; a few thousand of a
    grid of 10^4-10^6): the same cells as a maximum and a minimum filter of the label grid over the whole grid.
    """
    near = np.zeros(labels_2d.shape, dtype=bool)
    ci, cj, own = cells
    if margin <= 0 or len(ci) == 0:
        return near
    win = _Windows(ci, cj, labels_2d.shape, margin)
    # Tall cells get a label no component has (0 stays empty, also outside the grid).
    other = np.where(win.source(tall_2d, False), -1, win.source(labels_2d, 0))
    hit = np.zeros(len(ci), dtype=bool)
    for di in range(-margin, margin + 1):
        for dj in range(-margin, margin + 1):
            v = other[win.base + win.offset(di, dj)]
            hit |= (v != 0) & (v != own)
    near[ci, cj] = hit
    return near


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
    hmax = np.full(nx * ny, -np.inf, dtype=np.float32)
    np.maximum.at(hmax, flat, bh)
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
    ci, cj = np.nonzero(labels_2d)
    cells = (ci, cj, labels_2d[ci, cj].astype(np.int64))
    near_tall_2d = _near_other(labels_2d, tall_2d, cells, round(config.tall_margin_m / c))
    next_label, residual_split = _split_components(hmax_2d, labels_2d, cells, n_comp, config)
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
