"""The classifier's input for each candidate box: its point neighbourhood and a few box-level figures (pure numpy).

For a box (a cluster the geometric detector turned into a person box) the neighbourhood is every point within
``context_radius_m`` (BEV) of the box centre and between ``z_min_m`` and ``z_max_m`` above the box's floor (its
bottom). Each point becomes ``(radial, tangential, height, in_box)``: its BEV offset from the box centre along and
across the ray from the sensor (so the input does not depend on where around the sensor the box is; the sensor sees
the side facing it), its height above the floor and whether it lies in the box's footprint. Context outside the box
(a car's flank, a wall, a canopy above) is as telling as the box itself.

Box-level figures (:data:`GLOBAL_NAMES`): the neighbourhood's point count, the box's count against what a person at
that range returns for the sensor's angular resolution (:func:`services.detector.shape.expected_points`), range,
sensor height above the floor, and the box's height, length and width.

Neighbourhoods are resampled to a fixed ``n_points``: at inference deterministically (points ordered by height and
taken at even strides, repeated when there are fewer), in training at random.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from services.detector.shape import ScoreConfig, expected_points

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]

POINT_CHANNELS = 4
GLOBAL_NAMES = (
    "log_points",
    "log_density",
    "range_per_40m",
    "sensor_above_floor_per_4m",
    "height_m",
    "length_m",
    "width_m",
)


class InputSpec(BaseModel):
    """How a neighbourhood is cut and sampled (fixed by the trained weights)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    n_points: int = Field(128, ge=8, le=2048, description="Points per neighbourhood fed to the network.")
    context_radius_m: float = Field(0.8, gt=0.1, le=5.0, description="BEV radius of the neighbourhood, metres.")
    z_min_m: float = Field(0.15, ge=0.0, le=1.0, description="Lowest point height above the box floor, metres.")
    z_max_m: float = Field(3.0, gt=0.5, le=10.0, description="Highest point height above the box floor, metres.")
    max_stored_points: int = Field(
        512, ge=8, le=8192, description="Most points kept per neighbourhood before resampling (even strides)."
    )
    min_geometric_score: float = Field(
        0.01,
        ge=0.0,
        le=1.0,
        description="Boxes the geometric detector scores below this are not classified and keep their geometric "
        "score (the classifier is trained on the boxes above it: the ones that can rank among people).",
    )


@dataclass(frozen=True)
class Neighbourhoods:
    """Neighbourhoods of K boxes, packed.

    Attributes:
        points: ``(sum n_k, 4)`` float32 per-point channels (radial, tangential, height, in_box), box after box.
        offsets: ``(K + 1,)`` int64 start of each box's points in ``points``.
        globals: ``(K, len(GLOBAL_NAMES))`` float32 box-level figures.
    """

    points: F32
    offsets: npt.NDArray[np.int64]
    globals: F32

    @property
    def count(self) -> int:
        """Number of boxes."""
        return len(self.offsets) - 1

    def take(self, index: npt.NDArray[np.int64]) -> Neighbourhoods:
        """The neighbourhoods of the boxes at ``index`` (repacked)."""
        parts = [self.points[self.offsets[i] : self.offsets[i + 1]] for i in index]
        sizes = np.array([len(p) for p in parts], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        pts = np.concatenate(parts) if parts else np.zeros((0, POINT_CHANNELS), np.float32)
        return Neighbourhoods(pts.astype(np.float32), offsets, self.globals[index])

    @staticmethod
    def concat(items: list[Neighbourhoods]) -> Neighbourhoods:
        """Join several packs."""
        if not items:
            return Neighbourhoods(np.zeros((0, POINT_CHANNELS), np.float32), np.zeros(1, np.int64),
                                  np.zeros((0, len(GLOBAL_NAMES)), np.float32))  # fmt: skip
        pts = np.concatenate([n.points for n in items])
        sizes = np.concatenate([np.diff(n.offsets) for n in items])
        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        return Neighbourhoods(pts, offsets, np.concatenate([n.globals for n in items]))


def neighbourhoods(
    xyz: F32, boxes: F32, sensor_xyz: tuple[float, float, float], score: ScoreConfig, spec: InputSpec
) -> Neighbourhoods:
    """Cut the neighbourhood of every box out of ``(N, 3)`` site-frame points (see the module notes).

    Args:
        xyz: the frame's points in the site frame.
        boxes: ``(K, 7)`` person boxes in the site frame (z = centre, the bottom on the floor).
        sensor_xyz: the sensor's position in the site frame.
        score: the geometric score options (angular resolution, person areas) for the expected point count.
        spec: the neighbourhood options.
    """
    k = len(boxes)
    g = np.zeros((k, len(GLOBAL_NAMES)), dtype=np.float32)
    if k == 0:
        return Neighbourhoods(np.zeros((0, POINT_CHANNELS), np.float32), np.zeros(1, np.int64), g)
    b = boxes.astype(np.float64)
    floor = b[:, 2] - 0.5 * b[:, 5]
    z = xyz[:, 2]
    sel = np.flatnonzero((z >= floor.min() + spec.z_min_m) & (z <= floor.max() + spec.z_max_m))
    if len(sel):
        found = cKDTree(xyz[sel, :2].astype(np.float64)).query_ball_point(b[:, :2], r=spec.context_radius_m)
        sizes0 = np.array([len(f) for f in found], dtype=np.int64)
        flat = [i for f in found for i in f]
    else:
        sizes0, flat = np.zeros(k, dtype=np.int64), []
    owner = np.repeat(np.arange(k), sizes0)
    p = xyz[sel[np.asarray(flat, dtype=np.int64)]].astype(np.float64)
    h = p[:, 2] - floor[owner]
    keep = (h >= spec.z_min_m) & (h <= spec.z_max_m)
    p, h, owner = p[keep], h[keep], owner[keep]
    sx, sy, sz = sensor_xyz
    rng_m = np.hypot(b[:, 0] - sx, b[:, 1] - sy)
    ux = (b[:, 0] - sx) / np.maximum(rng_m, 1e-6)
    uy = (b[:, 1] - sy) / np.maximum(rng_m, 1e-6)
    dx, dy = p[:, 0] - b[owner, 0], p[:, 1] - b[owner, 1]
    radial = dx * ux[owner] + dy * uy[owner]
    tangential = -dx * uy[owner] + dy * ux[owner]
    c, s = np.cos(b[owner, 6]), np.sin(b[owner, 6])
    inside = (np.abs(dx * c + dy * s) <= 0.5 * b[owner, 3]) & (np.abs(-dx * s + dy * c) <= 0.5 * b[owner, 4])
    inside &= h <= b[owner, 5] + 0.05
    in_box_counts = np.bincount(owner[inside], minlength=k).astype(np.float64)
    counts = np.bincount(owner, minlength=k)
    chan = np.stack([radial, tangential, h, inside.astype(np.float64)], axis=1).astype(np.float32)
    # Points grouped by box (owner is already sorted), each group in height order; long groups thinned evenly.
    order = np.lexsort((chan[:, 2], owner))
    chan, owner = chan[order], owner[order]
    sizes = counts
    cap = spec.max_stored_points
    if (counts > cap).any():  # thin long groups to every stride-th point (stride = ceil(n / cap))
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        rank = np.arange(len(owner)) - starts[owner]
        stored = rank % np.ceil(counts / cap).astype(np.int64)[owner] == 0
        chan, owner = chan[stored], owner[stored]
        sizes = np.bincount(owner, minlength=k)
    g[:, 0] = np.log1p(counts.astype(np.float64)) / 6.0
    above = sz - b[:, 2]
    expected = expected_points(rng_m, score, above)
    g[:, 1] = np.clip(np.log(np.maximum(in_box_counts, 1.0) / np.maximum(expected, 1e-6)), -5.0, 3.0) / 2.0
    g[:, 2] = rng_m / 40.0
    g[:, 3] = (sz - floor) / 4.0
    g[:, 4] = b[:, 5]
    g[:, 5] = b[:, 3]
    g[:, 6] = b[:, 4]
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    return Neighbourhoods(np.ascontiguousarray(chan, dtype=np.float32), offsets, g)


def resample(hoods: Neighbourhoods, n_points: int, rng: np.random.Generator | None = None) -> F32:
    """``(K, n_points, 4)`` fixed-size point sets: deterministic (``rng`` None: even strides through each
    neighbourhood in height order, repeating points when there are fewer) or random draws with replacement.

    A box without points (nothing in its band) gets zeros.
    """
    k = hoods.count
    n = np.diff(hoods.offsets)
    frac = np.arange(n_points, dtype=np.float64)[None, :] / n_points if rng is None else rng.random((k, n_points))
    pick = hoods.offsets[:-1, None] + np.minimum(
        np.floor(frac * n[:, None]).astype(np.int64), np.maximum(n - 1, 0)[:, None]
    )
    if len(hoods.points) == 0:
        return np.zeros((k, n_points, POINT_CHANNELS), dtype=np.float32)
    out = hoods.points[np.minimum(pick, len(hoods.points) - 1)]
    out[n == 0] = 0.0
    return np.ascontiguousarray(out, dtype=np.float32)
