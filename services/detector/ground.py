"""Floor estimation in the site frame: a robust global plane plus a coarse grid of local floor heights.

The plane (RANSAC over the lowest point of each grid cell, biased towards the lowest surface) absorbs a sensor tilt
that the pose does not describe and a gentle overall slope; the per-cell heights follow local slopes and steps up to
``max_local_offset_m`` from that plane. Cells whose lowest point sits far above the plane (under a car, a desk or a
person that hides the floor) take the plane's height.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field
from scipy import ndimage

F32 = npt.NDArray[np.float32]


class GroundConfig(BaseModel):
    """Options of the floor estimator."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    cell_m: float = Field(1.0, gt=0.1, le=10.0, description="Grid cell size of the floor height map, metres.")
    ransac_iterations: int = Field(48, ge=1, le=1000, description="RANSAC plane hypotheses per frame.")
    ransac_inlier_m: float = Field(
        0.15, gt=0.0, le=1.0, description="Distance of a cell's lowest point to the plane that counts as inlier, m."
    )
    below_penalty: float = Field(
        2.0,
        ge=0.0,
        le=10.0,
        description="RANSAC score penalty per cell whose lowest point lies below the plane by more than the inlier "
        "distance (keeps the plane on the lowest surface, not on table tops or car roofs).",
    )
    max_tilt_deg: float = Field(
        25.0, gt=0.0, lt=90.0, description="Largest angle between the floor plane normal and +z that is accepted, deg."
    )
    max_local_offset_m: float = Field(
        0.35,
        ge=0.0,
        le=2.0,
        description="A cell's lowest point within this distance of the plane is taken as the local floor height "
        "(slopes, ramps, kerbs); further away the plane height is used, m.",
    )
    smooth_cells: int = Field(3, ge=1, le=9, description="Median filter size over the floor height map, cells (odd).")
    min_cells: int = Field(
        6, ge=3, le=10000, description="Fewest occupied cells for a plane fit; fewer keeps the prior floor height."
    )
    prior_height_m: float = Field(
        0.0, ge=-100.0, le=100.0, description="Floor height used when there are too few points to fit one, m."
    )
    seed: int = Field(0, ge=0, description="Seed of the RANSAC random generator (the estimate is deterministic).")


@dataclass(frozen=True)
class GroundModel:
    """A floor height map in the site frame.

    Attributes:
        origin_xy_m: site coordinates of the lower corner of cell (0, 0), metres.
        cell_m: cell size, metres.
        heights_m: ``(nx, ny)`` float32 floor height per cell, metres.
        plane: ``(a, b, c)`` of the global floor plane ``z = a x + b y + c``.
    """

    origin_xy_m: tuple[float, float]
    cell_m: float
    heights_m: F32
    plane: tuple[float, float, float]

    def height_at(self, xy: npt.ArrayLike) -> F32:
        """Floor height under ``(N, 2)`` site positions (nearest cell; the plane outside the map), metres."""
        p = np.asarray(xy, dtype=np.float32).reshape(-1, 2)
        nx, ny = self.heights_m.shape
        ix = np.floor((p[:, 0] - self.origin_xy_m[0]) / self.cell_m).astype(np.int64)
        iy = np.floor((p[:, 1] - self.origin_xy_m[1]) / self.cell_m).astype(np.int64)
        inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
        if inside.all():  # the usual case (the points the map was built from): no plane evaluation
            return self.heights_m.reshape(-1)[ix * ny + iy].astype(np.float32, copy=False)
        a, b, c = self.plane
        out = (a * p[:, 0] + b * p[:, 1] + c).astype(np.float32)
        out[inside] = self.heights_m[ix[inside], iy[inside]]
        return out

    @staticmethod
    def flat(height_m: float = 0.0) -> GroundModel:
        """A horizontal floor at ``height_m`` everywhere."""
        return GroundModel((0.0, 0.0), 1.0, np.zeros((0, 0), np.float32), (0.0, 0.0, float(height_m)))


def _fit_plane_lstsq(x: F32, y: F32, z: F32) -> tuple[float, float, float]:
    a_mat = np.stack([x, y, np.ones_like(x)], axis=1).astype(np.float64)
    sol, *_ = np.linalg.lstsq(a_mat, z.astype(np.float64), rcond=None)
    return float(sol[0]), float(sol[1]), float(sol[2])


def _ransac_plane(
    cx: F32, cy: F32, cz: F32, config: GroundConfig, rng: np.random.Generator
) -> tuple[float, float, float] | None:
    n = len(cz)
    max_tilt_cos = np.cos(np.deg2rad(config.max_tilt_deg))
    picks = rng.integers(0, n, size=(config.ransac_iterations, 3))
    pts = np.stack([cx, cy, cz], axis=1).astype(np.float64)
    p0, p1, p2 = pts[picks[:, 0]], pts[picks[:, 1]], pts[picks[:, 2]]
    normal = np.cross(p1 - p0, p2 - p0)
    norm = np.linalg.norm(normal, axis=1)
    valid = (norm > 1e-9) & (np.abs(normal[:, 2]) >= max_tilt_cos * np.maximum(norm, 1e-12))
    best: tuple[float, float, float] | None = None
    if valid.any():
        nz = np.where(valid, normal[:, 2], 1.0)
        a_all = -normal[:, 0] / nz
        b_all = -normal[:, 1] / nz
        c_all = p0[:, 2] - a_all * p0[:, 0] - b_all * p0[:, 1]
        resid = cz[None, :] - (a_all[:, None] * cx[None, :] + b_all[:, None] * cy[None, :] + c_all[:, None])
        score = np.count_nonzero(np.abs(resid) <= config.ransac_inlier_m, axis=1) - (
            config.below_penalty * np.count_nonzero(resid < -config.ransac_inlier_m, axis=1)
        )
        score = np.where(valid, score, -np.inf)
        i = int(np.argmax(score))
        best = (float(a_all[i]), float(b_all[i]), float(c_all[i]))
    if best is None:
        return None
    a, b, c = best
    inl = np.abs(cz - (a * cx + b * cy + c)) <= config.ransac_inlier_m
    if inl.sum() >= 3:
        best = _fit_plane_lstsq(cx[inl], cy[inl], cz[inl])
        a, b, _ = best
        if 1.0 / np.sqrt(a * a + b * b + 1.0) < max_tilt_cos:
            return None
    return best


def estimate_ground(xyz: F32, config: GroundConfig) -> GroundModel:
    """Estimate the floor under ``(N, 3)`` site-frame points.

    Deterministic for given points and config. Falls back to a horizontal floor at ``prior_height_m`` when there
    are too few cells to fit a plane.
    """
    if len(xyz) == 0:
        return GroundModel.flat(config.prior_height_m)
    cell = config.cell_m
    x0 = float(np.floor(xyz[:, 0].min() / cell) * cell)
    y0 = float(np.floor(xyz[:, 1].min() / cell) * cell)
    ix = ((xyz[:, 0] - x0) / cell).astype(np.int64)
    iy = ((xyz[:, 1] - y0) / cell).astype(np.int64)
    nx, ny = int(ix.max()) + 1, int(iy.max()) + 1
    flat_idx = ix * ny + iy
    zmin = np.full(nx * ny, np.inf, dtype=np.float32)
    np.minimum.at(zmin, flat_idx, xyz[:, 2])
    occupied = np.isfinite(zmin)
    occ_idx = np.flatnonzero(occupied)
    if len(occ_idx) < config.min_cells:
        return GroundModel.flat(config.prior_height_m)
    cx = ((occ_idx // ny).astype(np.float32) + 0.5) * cell + x0
    cy = ((occ_idx % ny).astype(np.float32) + 0.5) * cell + y0
    cz = zmin[occ_idx]
    rng = np.random.default_rng(config.seed)
    plane = _ransac_plane(cx, cy, cz, config, rng)
    if plane is None:
        plane = (0.0, 0.0, float(np.percentile(cz, 10.0)))
    a, b, c = plane
    gx = (np.arange(nx, dtype=np.float32) + 0.5) * cell + x0
    gy = (np.arange(ny, dtype=np.float32) + 0.5) * cell + y0
    plane_map = (a * gx[:, None] + b * gy[None, :] + c).astype(np.float32)
    heights = plane_map.copy().reshape(-1)
    resid = cz - heights[occ_idx]
    local = np.abs(resid) <= config.max_local_offset_m
    heights[occ_idx[local]] = cz[local]
    heights_2d = heights.reshape(nx, ny)
    if config.smooth_cells > 1 and min(nx, ny) >= config.smooth_cells:
        heights_2d = ndimage.median_filter(heights_2d, size=config.smooth_cells, mode="nearest")
    return GroundModel((x0, y0), cell, heights_2d.astype(np.float32), plane)
