"""Per-cluster shape statistics, person box fitting and the calibrated person score (all clusters at once).

Box: the footprint comes from the principal axis of the cluster's BEV points (heading = major axis; a person's
front and back look alike, so the heading is ambiguous by pi), the height from the floor to the highest point. A
LiDAR sees only the side of a person that faces it, so footprints thinner than a person are widened to
``min_length_m`` / ``min_width_m`` by moving the far side away from the sensor (the centre moves along the ray).

Score: a logistic function of soft window penalties on shape features, each zero inside a person-like window and
growing quadratically outside it: height, major and minor BEV extent, gap between floor and lowest point, the share
of the height covered by points, the head-to-torso width ratio, the share of points touching tall structure, the
depth spread along the viewing ray, and the point count against the count expected at that range for the sensor's
angular resolution; plus a smooth preference for the typical person that ranks the clusters fitting every window.
No cut is applied: unlikely shapes get low scores and are still returned.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]


class BoxConfig(BaseModel):
    """Options of the person box fit."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    min_length_m: float = Field(0.6, ge=0.0, le=3.0, description="Smallest box length (along the heading), m.")
    min_width_m: float = Field(0.5, ge=0.0, le=3.0, description="Smallest box width, metres.")
    extent_percentile: float = Field(
        2.0, ge=0.0, le=20.0, description="Footprint extent from this percentile to its complement (outliers), %."
    )
    head_band_m: float = Field(0.2, gt=0.05, le=1.0, description="Depth of the head band below the top, m.")
    max_candidate_extent_m: float = Field(
        2.5,
        gt=0.5,
        le=20.0,
        description="Clusters whose BEV major extent exceeds this are not person candidates (a car side, a wall) "
        "and produce no box, metres.",
    )


class ScoreConfig(BaseModel):
    """Weights of the logistic person score; each window is ``[lo, hi]`` with a soft ``scale`` outside it."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    bias: float = Field(3.0, ge=-10.0, le=10.0, description="Logit of a cluster that fits every window.")
    height_window_m: tuple[float, float] = Field((1.3, 2.0), description="Person height window, metres.")
    height_scale_m: float = Field(0.25, gt=0.0, description="Soft scale of the height window, metres.")
    major_window_m: tuple[float, float] = Field(
        (0.35, 0.85), description="Window of the BEV major extent (visible width or stride), metres."
    )
    major_scale_m: float = Field(0.2, gt=0.0, description="Soft scale of the major extent window, metres.")
    minor_window_m: tuple[float, float] = Field(
        (0.12, 0.7), description="Window of the BEV minor extent (depth of the visible body surface), metres."
    )
    minor_scale_m: float = Field(0.1, gt=0.0, description="Soft scale of the minor extent window, metres.")
    bottom_max_m: float = Field(
        0.6,
        ge=0.0,
        le=2.0,
        description="Largest floor-to-lowest-point gap without penalty, metres (larger gaps are often occluded "
        "legs, hence the soft scale).",
    )
    bottom_scale_m: float = Field(0.5, gt=0.0, description="Soft scale of the bottom gap, metres.")
    fill_min: float = Field(
        0.7, ge=0.0, le=1.0, description="Least share of 0.2 m height slices (lowest to top point) holding points."
    )
    fill_scale: float = Field(0.2, gt=0.0, description="Soft scale of the fill share.")
    head_ratio_max: float = Field(
        0.75, gt=0.0, le=2.0, description="Largest head-to-torso extent ratio of a person (people taper)."
    )
    head_ratio_scale: float = Field(0.12, gt=0.0, description="Soft scale of the head ratio.")
    tall_share_max: float = Field(
        0.35, ge=0.0, le=1.0, description="Largest share of a person's points next to tall structure."
    )
    tall_share_scale: float = Field(0.15, gt=0.0, description="Soft scale of the tall-structure share.")
    radial_std_max_m: float = Field(
        0.14,
        gt=0.0,
        le=2.0,
        description="Largest depth spread (std of the BEV distance from the sensor) of a person's points, metres.",
    )
    radial_std_scale_m: float = Field(0.05, gt=0.0, description="Soft scale of the depth spread, metres.")
    split_residual_penalty: float = Field(
        1.0, ge=0.0, le=20.0, description="Logit penalty of a cluster cut from a larger, unexplained component."
    )
    platt: tuple[float, float] = Field(
        (1.0, 0.0),
        description="Platt calibration (a, b): score = sigmoid(a * logit + b). Fit it on labelled frames of the "
        "site with `spbtrack eval detector` (it prints the fit); (1, 0) keeps the hand-set scale.",
    )
    typical_person: tuple[float, float, float] = Field(
        (1.7, 0.6, -0.3), description="Typical height (m), BEV major extent (m) and log density of a person."
    )
    typical_weight: float = Field(
        0.5, ge=0.0, le=5.0, description="Weight of the smooth preference for the typical person (0 disables)."
    )
    density_min_log: float = Field(
        -1.6, le=0.0, description="Least log of (points / expected points at that range) before a penalty."
    )
    density_scale_log: float = Field(0.5, gt=0.0, description="Soft scale of the log density.")
    density_max_log: float = Field(
        0.6,
        ge=0.0,
        description="Largest log of (points / expected points) before a penalty (more points than a person "
        "returns means a larger object).",
    )
    density_weight: float = Field(
        0.0,
        ge=0.0,
        le=5.0,
        description="Logit gain per unit of log density below 0 (more of the expected points, more evidence).",
    )
    horizontal_resolution_deg: float = Field(
        0.2, gt=0.0, le=5.0, description="Sensor horizontal angular resolution, degrees (expected point counts)."
    )
    vertical_resolution_deg: float = Field(
        0.4, gt=0.0, le=10.0, description="Sensor vertical angular resolution, degrees (expected point counts)."
    )
    fov_min_elevation_deg: float = Field(
        -90.0,
        ge=-90.0,
        le=0.0,
        description="Elevation of the sensor's lowest beam, degrees (negative; -90 = no limit): parts of a person "
        "below it are not missing, just unseen.",
    )
    person_area_m2: float = Field(0.7, gt=0.0, le=5.0, description="Side area of a standing person, m^2.")
    person_top_area_m2: float = Field(
        0.15, ge=0.0, le=2.0, description="Area of a person seen from straight above (head, shoulders), m^2."
    )


@dataclass(frozen=True)
class ClusterShapes:
    """Shape statistics of K clusters (arrays of length K) and their boxes.

    Attributes:
        boxes: ``(K, 7)`` float32 person boxes in the site frame.
        counts: points per cluster.
        top_m, bottom_m: highest and lowest point above the floor, metres.
        major_m, minor_m: observed BEV extents along and across the principal axis, metres.
        fill: share of 0.2 m height slices between the lowest and the highest point that hold points (0..1).
        range_m: BEV distance from the sensor to the cluster centroid, metres.
        sensor_above_m: height of the sensor above the box centre, metres.
        radial_std_m: standard deviation of the points' BEV distance from the sensor (depth spread), metres.
        head_ratio: BEV extent (major axis) of the top band over that of the torso band.
        tall_share: share of points in cells next to tall structure (walls, poles, vehicles).
        split_residual: cut out of a larger component that head peaks did not explain.
        candidate: clusters that may be a person (the others get no box).
    """

    boxes: F32
    counts: I64
    top_m: F32
    bottom_m: F32
    major_m: F32
    minor_m: F32
    fill: F32
    range_m: F32
    sensor_above_m: F32
    radial_std_m: F32
    head_ratio: F32
    tall_share: F32
    split_residual: npt.NDArray[np.bool_]
    candidate: npt.NDArray[np.bool_]


def _group_minmax(values: F32, labels: I64, k: int) -> tuple[F32, F32]:
    lo = np.full(k, np.inf, dtype=np.float32)
    hi = np.full(k, -np.inf, dtype=np.float32)
    np.minimum.at(lo, labels, values)
    np.maximum.at(hi, labels, values)
    return lo, hi


def cluster_shapes(
    xy: F32,
    height_m: F32,
    labels: I64,
    k: int,
    floor_z_m: F32,
    sensor_xy_m: tuple[float, float],
    config: BoxConfig,
    near_tall: npt.NDArray[np.bool_] | None = None,
    split_residual: npt.NDArray[np.bool_] | None = None,
    sensor_z_m: float = 0.0,
) -> ClusterShapes:
    """Statistics and boxes of ``k`` clusters.

    Args:
        xy: ``(n, 2)`` site positions of the clustered points.
        height_m: ``(n,)`` heights of those points above the floor.
        labels: ``(n,)`` cluster id per point (0 .. k-1).
        k: number of clusters.
        floor_z_m: ``(k,)`` floor height (site z) under each cluster.
        sensor_xy_m: sensor position in the site frame.
        config: box options.
        near_tall: ``(n,)`` whether each point touches tall structure (see the clustering), or None.
        split_residual: ``(k,)`` clusters cut from a larger component (see the clustering), or None.
        sensor_z_m: sensor height in the site frame, metres.
    """
    counts = np.bincount(labels, minlength=k).astype(np.int64)
    n = counts.astype(np.float64)
    if near_tall is None:
        tall_share = np.zeros(k)
    else:
        tall_share = np.bincount(labels, near_tall.astype(np.float64), k) / np.maximum(n, 1.0)
    x = xy[:, 0].astype(np.float64)
    y = xy[:, 1].astype(np.float64)
    mx = np.bincount(labels, x, k) / n
    my = np.bincount(labels, y, k) / n
    dx = x - mx[labels]
    dy = y - my[labels]
    cxx = np.bincount(labels, dx * dx, k) / n
    cyy = np.bincount(labels, dy * dy, k) / n
    cxy = np.bincount(labels, dx * dy, k) / n
    theta = 0.5 * np.arctan2(2.0 * cxy, cxx - cyy)
    ct, st = np.cos(theta), np.sin(theta)
    u = (dx * ct[labels] + dy * st[labels]).astype(np.float32)
    v = (-dx * st[labels] + dy * ct[labels]).astype(np.float32)
    u_lo, u_hi = _group_minmax(u, labels, k)
    v_lo, v_hi = _group_minmax(v, labels, k)
    bottom, top = _group_minmax(height_m, labels, k)
    # Height fill: which 0.2 m slices hold points.
    n_slices = 15
    slc = np.clip((height_m / 0.2).astype(np.int64), 0, n_slices - 1)
    occ = np.bincount(labels * n_slices + slc, minlength=k * n_slices).reshape(k, n_slices) > 0
    top_slice = np.clip((top / 0.2).astype(np.int64), 0, n_slices - 1)
    bottom_slice = np.clip((bottom / 0.2).astype(np.int64), 0, n_slices - 1)
    fill = occ.sum(axis=1) / (top_slice - bottom_slice + 1.0)
    # Head narrowness: BEV extent of the top band over the extent of the torso band (people taper at the head;
    # walls, vehicle sides and poles do not).
    top_pt = top[labels]
    head = height_m >= top_pt - config.head_band_m
    torso = (height_m >= 0.45 * top_pt) & (height_m < top_pt - config.head_band_m - 0.1)
    head_lo, head_hi = _group_minmax(u[head], labels[head], k)
    torso_lo, torso_hi = _group_minmax(u[torso], labels[torso], k)
    head_w = np.where(np.isfinite(head_lo), head_hi - head_lo, 0.0)
    torso_w = torso_hi - torso_lo
    with np.errstate(invalid="ignore"):
        head_ratio = np.where(np.isfinite(torso_w), head_w / np.maximum(torso_w, 0.1), 0.5)

    major = (u_hi - u_lo).astype(np.float64)
    minor = (v_hi - v_lo).astype(np.float64)
    # Depth spread along the viewing ray: a person's visible side is a thin curved surface; vegetation and
    # clutter are volumetric.
    r_pt = np.hypot(x - sensor_xy_m[0], y - sensor_xy_m[1])
    r_mean = np.bincount(labels, r_pt, k) / n
    radial_std = np.sqrt(np.bincount(labels, (r_pt - r_mean[labels]) ** 2, k) / n)
    cu = 0.5 * (u_hi + u_lo).astype(np.float64)
    cv = 0.5 * (v_hi + v_lo).astype(np.float64)
    cx = mx + cu * ct - cv * st
    cy = my + cu * st + cv * ct
    # Widen thin footprints away from the sensor: grow each axis to its minimum and move the centre by half the
    # growth times the share of that axis that points along the viewing ray.
    ray_x, ray_y = cx - sensor_xy_m[0], cy - sensor_xy_m[1]
    rng = np.hypot(ray_x, ray_y)
    ux, uy = ray_x / np.maximum(rng, 1e-6), ray_y / np.maximum(rng, 1e-6)
    length = np.maximum(major, config.min_length_m)
    width = np.maximum(minor, config.min_width_m)
    along_u = np.abs(ux * ct + uy * st)
    along_v = np.abs(-ux * st + uy * ct)
    shift = 0.5 * ((length - major) * along_u + (width - minor) * along_v)
    cx = cx + shift * ux
    cy = cy + shift * uy
    h = np.maximum(top.astype(np.float64), 0.3)
    cz = floor_z_m.astype(np.float64) + 0.5 * h
    yaw = np.mod(theta + np.pi, 2.0 * np.pi) - np.pi
    yaw = np.where(yaw <= -np.pi, yaw + 2.0 * np.pi, yaw)
    boxes = np.stack([cx, cy, cz, length, width, h, yaw], axis=1).astype(np.float32)
    candidate = major <= config.max_candidate_extent_m
    return ClusterShapes(
        boxes=boxes,
        counts=counts,
        top_m=top.astype(np.float32),
        bottom_m=bottom.astype(np.float32),
        major_m=major.astype(np.float32),
        minor_m=minor.astype(np.float32),
        fill=fill.astype(np.float32),
        range_m=rng.astype(np.float32),
        sensor_above_m=(sensor_z_m - cz).astype(np.float32),
        radial_std_m=radial_std.astype(np.float32),
        head_ratio=head_ratio.astype(np.float32),
        tall_share=tall_share.astype(np.float32),
        split_residual=np.zeros(k, dtype=bool) if split_residual is None else split_residual.astype(bool),
        candidate=candidate,
    )


def _window_penalty(x: F64, lo: float, hi: float, scale: float) -> F64:
    d = np.maximum(lo - x, 0.0) + np.maximum(x - hi, 0.0)
    out: F64 = (d / scale) ** 2
    return out


def expected_points(range_m: npt.ArrayLike, config: ScoreConfig, height_above_m: npt.ArrayLike = 0.0) -> F64:
    """Points a fully visible person returns, for the configured angular resolution.

    Args:
        range_m: BEV distance from the sensor, metres.
        config: score options (resolution, person areas).
        height_above_m: height of the sensor above the person's mid-height, metres: seen from above, a person
            shows less of its side and some of its top, from further away.
    """
    r = np.maximum(np.asarray(range_m, dtype=np.float64), 0.3)
    dz = np.asarray(height_above_m, dtype=np.float64)
    d2 = np.maximum(r * r + dz * dz, 0.25)
    elevation = np.arctan2(np.abs(dz), r)
    area = config.person_area_m2 * np.cos(elevation) + config.person_top_area_m2 * np.sin(elevation)
    cell_sr = np.deg2rad(config.horizontal_resolution_deg) * np.deg2rad(config.vertical_resolution_deg)
    out: F64 = area / d2 / cell_sr
    return out


def person_logit(shapes: ClusterShapes, config: ScoreConfig) -> F64:
    """The logit of the person score of each cluster."""
    pen = _window_penalty(shapes.top_m.astype(np.float64), *config.height_window_m, config.height_scale_m)
    pen += _window_penalty(shapes.major_m.astype(np.float64), *config.major_window_m, config.major_scale_m)
    pen += _window_penalty(shapes.minor_m.astype(np.float64), *config.minor_window_m, config.minor_scale_m)
    # Below the sensor's lowest beam nothing is seen: close to a ceiling sensor the legs are out of view. Measure
    # the floor gap and the expected count from the lowest visible height.
    top = shapes.top_m.astype(np.float64)
    sensor_h = shapes.sensor_above_m.astype(np.float64) + 0.5 * np.maximum(top, 0.3)
    blind_m = np.clip(sensor_h - shapes.range_m * np.tan(np.deg2rad(-config.fov_min_elevation_deg)), 0.0, None)
    bottom_seen = np.maximum(shapes.bottom_m.astype(np.float64) - blind_m, 0.0)
    visible = np.clip((top - blind_m) / np.maximum(top, 0.3), 0.2, 1.0)
    pen += _window_penalty(bottom_seen, -np.inf, config.bottom_max_m, config.bottom_scale_m)
    pen += _window_penalty(shapes.fill.astype(np.float64), config.fill_min, np.inf, config.fill_scale)
    pen += _window_penalty(
        shapes.head_ratio.astype(np.float64), -np.inf, config.head_ratio_max, config.head_ratio_scale
    )
    pen += _window_penalty(
        shapes.tall_share.astype(np.float64), -np.inf, config.tall_share_max, config.tall_share_scale
    )
    expected = expected_points(shapes.range_m, config, shapes.sensor_above_m) * visible
    log_density = np.log(np.maximum(shapes.counts, 1) / expected)
    pen += _window_penalty(log_density, config.density_min_log, config.density_max_log, config.density_scale_log)
    pen -= config.density_weight * np.clip(log_density, -3.0, 0.0)
    pen += config.split_residual_penalty * shapes.split_residual
    pen += _window_penalty(
        shapes.radial_std_m.astype(np.float64), -np.inf, config.radial_std_max_m, config.radial_std_scale_m
    )
    # Smooth preference for the typical person inside the windows (ranks the many clusters that fit them all).
    w = config.typical_weight
    if w > 0.0:
        h_t, maj_t, ld_t = config.typical_person
        pen += w * ((shapes.top_m - h_t) / 0.3) ** 2
        pen += w * ((shapes.major_m - maj_t) / 0.3) ** 2
        pen += w * ((log_density - ld_t) / 1.5) ** 2
        pen += w * (shapes.head_ratio / 0.6) ** 2
        pen += 4.0 * w * shapes.tall_share
    out: F64 = config.bias - pen
    return out


def person_score(shapes: ClusterShapes, config: ScoreConfig) -> F32:
    """Person probability of each cluster: the logistic of :func:`person_logit` after the Platt calibration."""
    a, b = config.platt
    logit = np.clip(a * person_logit(shapes, config) + b, -30.0, 30.0)
    out: F32 = (1.0 / (1.0 + np.exp(-logit))).astype(np.float32)
    return out
