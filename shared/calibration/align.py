"""Multi-sensor alignment: each static sensor's full pose against a reference sensor, from the static scene.

Pure (numpy and scipy only). For every sensor, from a few frames of its recording (sensor frame):

1. **Static background**: points are binned into voxels (``voxel_m``) and a voxel is kept when it is occupied in at
   least ``static_fraction`` of the frames, so people walking through do not bias the fit; each kept voxel gives the
   mean of its points.
2. **Floor** (height, roll, pitch): the background is tilted by the rough roll and pitch, the floor plane is fitted
   there by RANSAC and least squares (:func:`shared.calibration.floor.fit_floor`), and the rotation that makes it
   level is composed with the rough tilt. The result is a *levelled* cloud: the floor at z = 0, the sensor at
   ``(0, 0, height)``; only the yaw and x, y remain unknown.
3. **Plan features**: background points on vertical surfaces (walls, columns, furniture sides: local normals within
   ``vertical_max_nz`` of horizontal, floor and ceiling dropped) are projected onto the floor plan and thinned to
   one point per ``plan_cell_m`` cell, with their 2-D normals.
4. **2-D ICP** against the plan of the reference sensor (and of the sensors aligned before): point-to-line,
   trimmed (the worst ``1 - trim_fraction`` of the pairs are left out), coarse-to-fine over the correspondence
   distances ``distances_m``, started from the rough pose turned by every yaw offset of a small grid (up to
   ``yaw_search_deg``); the start whose result has the most inliers wins.
5. **Checks**: the residual (RMS point-to-line distance of the inlier pairs), the inlier fraction (of the sensor's
   plan points within ``inlier_m`` of the reference) and the mutual inliers (pairs that are each other's nearest
   neighbours within ``inlier_m``). Too few mutual inliers or too small a fraction fails the sensor with a message
   (the overlap is too small or the rough pose too far off); a direction the matched structure does not fix (a
   long bare corridor) is reported as weak.

The reference sensor keeps its yaw and x, y from the site config (they define the site frame); its height, roll and
pitch come from its floor like every sensor's.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from shared.calibration.floor import CalibrationError, FloorFit, fit_floor
from shared.geometry import Pose, rotation_matrix, rotation_to_rpy_rad

FloatArray = npt.NDArray[np.float64]


class AlignmentError(ValueError):
    """A sensor could not be aligned (no floor, no structure, or too little overlap with the reference)."""


class AlignOptions(BaseModel):
    """How sensors are aligned (defaults suit indoor QT128 recordings)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    voxel_m: float = Field(0.1, gt=0.01, le=1.0, description="Voxel size of the static-background filter, metres")
    static_fraction: float = Field(
        0.6, gt=0.0, le=1.0, description="A voxel is background when occupied in at least this fraction of frames"
    )
    min_range_m: float = Field(0.5, ge=0.0, le=10.0, description="Points closer to the sensor are ignored, metres")
    max_range_m: float = Field(40.0, gt=1.0, le=300.0, description="Points farther from the sensor are ignored, metres")
    max_tilt_deg: float = Field(
        20.0, gt=0.0, lt=90.0, description="Largest error of the rough roll/pitch the floor search allows, degrees"
    )
    floor_threshold_m: float = Field(0.03, gt=0.0, le=0.5, description="Floor RANSAC inlier distance, metres")
    floor_iterations: int = Field(500, ge=10, le=100_000, description="Floor RANSAC hypotheses")
    floor_margin_m: float = Field(
        0.15, ge=0.0, le=2.0, description="Plan features start this high above the floor, metres"
    )
    normal_neighbours: int = Field(12, ge=5, le=100, description="Neighbours of a point's local-normal estimate")
    vertical_max_nz: float = Field(
        0.3, gt=0.0, lt=1.0, description="A surface is vertical when its normal's |z| is below this"
    )
    plan_cell_m: float = Field(0.05, gt=0.005, le=0.5, description="Plan features: one point per cell, metres")
    yaw_search_deg: float = Field(
        12.0, ge=0.0, le=180.0, description="Yaw offsets from the rough pose tried as ICP starts, up to +-, degrees"
    )
    yaw_step_deg: float = Field(4.0, gt=0.1, le=90.0, description="Step of the yaw offsets tried, degrees")
    distances_m: tuple[float, ...] = Field(
        (2.0, 1.0, 0.5, 0.25, 0.12, 0.06),
        min_length=1,
        description="ICP correspondence distances, coarse to fine, metres",
    )
    iterations: int = Field(12, ge=1, le=500, description="ICP iterations per correspondence distance (at most)")
    trim_fraction: float = Field(0.8, gt=0.1, le=1.0, description="Share of the closest pairs each ICP step uses")
    inlier_m: float = Field(0.1, gt=0.0, le=2.0, description="Inlier distance of the residual and checks, metres")
    min_mutual_inliers: int = Field(
        100, ge=3, le=10_000_000, description="Fewer mutual inliers with the reference fails the sensor"
    )
    min_inlier_fraction: float = Field(
        0.15, ge=0.0, le=1.0, description="A smaller share of the sensor's plan points near the reference fails it"
    )
    weak_ratio: float = Field(
        0.02, gt=0.0, lt=1.0, description="A direction constrained this much less than the best is reported as weak"
    )
    seed: int = Field(0, ge=0, description="Random seed of the floor RANSAC")


@dataclass(frozen=True)
class Plan:
    """Plan features of one sensor: vertical-surface points projected on the floor, with 2-D unit normals.

    Attributes:
        xy: (N, 2) positions, metres (levelled sensor frame or site frame, see where it is used).
        normals: (N, 2) unit normals.
    """

    xy: FloatArray
    normals: FloatArray

    def transformed(self, yaw_rad: float, t_m: FloatArray) -> Plan:
        """The plan turned by ``yaw_rad`` about the origin and moved by ``t_m``."""
        r = _rot2(yaw_rad)
        return Plan(self.xy @ r.T + t_m, self.normals @ r.T)


@dataclass(frozen=True)
class Levelled:
    """One sensor's static scene, levelled by its floor.

    Attributes:
        tilt: 3x3 rotation from the sensor frame to the levelled frame (floor normal along +z, yaw left open).
        height_m: the sensor's height above the floor.
        floor: the floor fit (in the rough-tilted frame).
        points: (N, 3) background points in the levelled frame (floor at z = 0, sensor at (0, 0, height)).
        plan: plan features in the levelled frame.
    """

    tilt: FloatArray
    height_m: float
    floor: FloorFit
    points: FloatArray
    plan: Plan


@dataclass(frozen=True)
class Icp2dResult:
    """A 2-D rigid alignment of a plan onto a target plan.

    Attributes:
        yaw_rad, t_m: the transform ``p_target = R(yaw) p + t``.
        rms_m: RMS point-to-line distance of the inlier pairs.
        inlier_fraction: share of the source points with a target point within the inlier distance.
        mutual_inliers: pairs that are each other's nearest neighbours within the inlier distance.
        constraint: (3,) eigenvalues of the normal equations at the solution (rotation in radians times the plan's
            radius, x, y), smallest first: how well each direction is fixed.
        weak_direction: unit (2,) direction of translation the matched structure barely fixes, or None.
    """

    yaw_rad: float
    t_m: FloatArray
    rms_m: float
    inlier_fraction: float
    mutual_inliers: int
    constraint: FloatArray
    weak_direction: FloatArray | None


@dataclass(frozen=True)
class SensorAlignment:
    """The aligned pose of one sensor and how well it fits.

    Attributes:
        sensor: sensor id.
        pose: the estimated sensor-to-site pose.
        reference: True for the reference sensor (its yaw and x, y are the rough ones).
        floor_rms_m, floor_inliers: the floor fit.
        icp: the 2-D alignment (None for the reference).
        ok: False when the sensor failed the checks (``message`` says why).
        message: what went wrong, or an empty string.
        elapsed_s: time spent on this sensor (background, floor, features, ICP).
    """

    sensor: str
    pose: Pose
    reference: bool
    floor_rms_m: float
    floor_inliers: int
    icp: Icp2dResult | None
    ok: bool
    message: str
    elapsed_s: float


def _rot2(angle_rad: float) -> FloatArray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s], [s, c]])


def static_background(
    frames: Sequence[npt.ArrayLike],
    voxel_m: float = 0.1,
    static_fraction: float = 0.6,
    min_range_m: float = 0.5,
    max_range_m: float = 40.0,
) -> FloatArray:
    """The points of a static sensor's frames that belong to the static scene.

    A voxel is kept when at least ``static_fraction`` of the frames have a point in it (with one frame, every
    occupied voxel is kept); each kept voxel contributes the mean of its points.

    Raises:
        ValueError: no frames, or a frame not shaped (N, >= 3).
    """
    if not frames:
        raise ValueError("no frames")
    keys_per_frame: list[npt.NDArray[np.int64]] = []
    pts_all: list[FloatArray] = []
    for i, f in enumerate(frames):
        p = np.asarray(f, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] < 3:
            raise ValueError(f"frame {i}: points must have shape (N, >= 3), got {p.shape}")
        p = p[:, :3]
        r = np.linalg.norm(p, axis=1)
        p = p[np.isfinite(p).all(axis=1) & (r >= min_range_m) & (r <= max_range_m)]
        pts_all.append(p)
        keys_per_frame.append(_voxel_keys(p, voxel_m))
    n_frames = len(frames)
    need = max(1, math.ceil(static_fraction * n_frames - 1e-9))
    # Frames per voxel: unique per frame, then count over frames.
    uniq = [np.unique(k) for k in keys_per_frame]
    all_keys, counts = np.unique(np.concatenate(uniq), return_counts=True) if uniq else (np.zeros(0), np.zeros(0))
    static_keys = all_keys[counts >= need]
    pts = np.concatenate(pts_all) if pts_all else np.zeros((0, 3))
    keys = np.concatenate(keys_per_frame) if keys_per_frame else np.zeros(0, dtype=np.int64)
    keep = np.isin(keys, static_keys)
    pts, keys = pts[keep], keys[keep]
    if len(pts) == 0:
        return np.zeros((0, 3))
    _, inverse, n = np.unique(keys, return_inverse=True, return_counts=True)
    sums = np.zeros((len(n), 3))
    np.add.at(sums, inverse, pts)
    return np.asarray(sums / n[:, None])


def _voxel_keys(p: FloatArray, voxel_m: float) -> npt.NDArray[np.int64]:
    """One int64 key per point's voxel (21 bits per axis: +-100 km at 0.1 m)."""
    v = np.floor(p / voxel_m).astype(np.int64) + (1 << 20)
    return np.asarray((v[:, 0] << 42) | (v[:, 1] << 21) | v[:, 2])


def local_normals(points: FloatArray, neighbours: int = 12) -> FloatArray:
    """Unit normals (N, 3) of points from the PCA of their ``neighbours`` nearest neighbours."""
    n = len(points)
    if n < 3:
        return np.zeros((n, 3))
    k = min(neighbours, n)
    _, idx = cKDTree(points).query(points, k=k)
    nb = points[idx]  # (N, k, 3)
    centred = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", centred, centred)
    _, vecs = np.linalg.eigh(cov)
    return np.asarray(vecs[:, :, 0])


def plan_features(points: FloatArray, options: AlignOptions) -> Plan:
    """Plan features of levelled background points (floor at z = 0): vertical surfaces, projected and thinned.

    Horizontal surfaces (floor, ceiling, desk tops) are dropped by their local normals.
    """
    p = points[points[:, 2] > options.floor_margin_m]
    if len(p) < 10:
        return Plan(np.zeros((0, 2)), np.zeros((0, 2)))
    nz = np.abs(local_normals(p, options.normal_neighbours)[:, 2])
    p = p[nz < options.vertical_max_nz]
    if len(p) < 10:
        return Plan(np.zeros((0, 2)), np.zeros((0, 2)))
    cell = np.floor(p[:, :2] / options.plan_cell_m).astype(np.int64)
    _, inverse, counts = np.unique(cell, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    xy = np.zeros((len(counts), 2))
    np.add.at(xy, inverse, p[:, :2])
    xy /= counts[:, None]
    normals = _normals_2d(xy, 8)
    return Plan(xy, normals)


def _normals_2d(xy: FloatArray, neighbours: int) -> FloatArray:
    n = len(xy)
    if n < 3:
        return np.tile([1.0, 0.0], (n, 1))
    k = min(neighbours, n)
    _, idx = cKDTree(xy).query(xy, k=k)
    nb = xy[idx]
    centred = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", centred, centred)
    _, vecs = np.linalg.eigh(cov)
    return np.asarray(vecs[:, :, 0])


def level(background: FloatArray, rough: Pose, options: AlignOptions) -> Levelled:
    """Level a sensor's background by its floor, starting from the rough pose's roll and pitch.

    Raises:
        AlignmentError: no floor found.
    """
    roll0, pitch0, _ = (math.radians(a) for a in rough.rotation_deg)
    tilt0 = rotation_matrix(roll0, pitch0, 0.0)
    q = background @ tilt0.T
    try:
        fit = fit_floor(
            q,
            max_tilt_deg=options.max_tilt_deg,
            threshold_m=options.floor_threshold_m,
            iterations=options.floor_iterations,
            min_range_m=options.min_range_m,
            seed=options.seed,
            mount="upright",
        )
    except CalibrationError as exc:
        raise AlignmentError(f"floor: {exc}") from exc
    nx, ny, nz = fit.normal
    roll = math.atan2(ny, nz)
    pitch = math.atan2(-nx, math.hypot(ny, nz))
    tilt = rotation_matrix(roll, pitch, 0.0) @ tilt0
    pts = background @ tilt.T
    pts[:, 2] += fit.height_m
    return Levelled(tilt, fit.height_m, fit, pts, plan_features(pts, options))


def icp_2d(
    source: Plan,
    target: Plan,
    yaw0_rad: float,
    t0_m: npt.ArrayLike,
    options: AlignOptions,
    target_tree: cKDTree | None = None,
    distances_m: Sequence[float] | None = None,
) -> Icp2dResult:
    """Align ``source`` onto ``target`` (point-to-line, trimmed, coarse to fine) from ``R(yaw0) p + t0``.

    ``distances_m`` overrides the options' correspondence distances.
    """
    tree = target_tree if target_tree is not None else cKDTree(target.xy)
    yaw = float(yaw0_rad)
    t = np.asarray(t0_m, dtype=np.float64).reshape(2).copy()
    src = source.xy
    for dist in options.distances_m if distances_m is None else distances_m:
        for _ in range(options.iterations):
            cur = src @ _rot2(yaw).T + t
            d, j = tree.query(cur, distance_upper_bound=dist)
            ok = np.isfinite(d)
            if ok.sum() < 3:
                break
            s, q, n = cur[ok], target.xy[j[ok]], target.normals[j[ok]]
            r = np.einsum("ij,ij->i", n, s - q)
            if options.trim_fraction < 1.0 and len(r) > 10:
                keep = np.abs(r) <= np.quantile(np.abs(r), options.trim_fraction)
                s, q, n, r = s[keep], q[keep], n[keep], r[keep]
            c = s.mean(axis=0)
            sc = s - c
            jac = np.column_stack([n[:, 1] * sc[:, 0] - n[:, 0] * sc[:, 1], n[:, 0], n[:, 1]])
            h = jac.T @ jac + 1e-9 * np.eye(3) * max(len(r), 1)
            step = -np.linalg.solve(h, jac.T @ r)
            dth, dt = float(step[0]), step[1:]
            rd = _rot2(dth)
            # p' = Rd (R p + t - c) + c + dt
            yaw += dth
            t = rd @ (t - c) + c + dt
            if abs(dth) < 1e-6 and float(np.hypot(dt[0], dt[1])) < 1e-5:
                break
    return _score(source, target, tree, yaw, t, options)


def _score(source: Plan, target: Plan, tree: cKDTree, yaw: float, t: FloatArray, options: AlignOptions) -> Icp2dResult:
    cur = source.xy @ _rot2(yaw).T + t
    d, j = tree.query(cur, distance_upper_bound=options.inlier_m)
    ok = np.isfinite(d)
    n_src = max(len(cur), 1)
    if ok.sum() < 3:
        return Icp2dResult(yaw, t, float("inf"), float(ok.sum()) / n_src, 0, np.zeros(3), None)
    n = target.normals[j[ok]]
    r = np.einsum("ij,ij->i", n, cur[ok] - target.xy[j[ok]])
    # Mutual: the target point's nearest source point is this one.
    back_d, back_i = cKDTree(cur).query(target.xy[j[ok]], distance_upper_bound=options.inlier_m)
    mutual = int(np.count_nonzero(np.isfinite(back_d) & (back_i == np.flatnonzero(ok))))
    s = cur[ok]
    sc = s - s.mean(axis=0)
    radius = max(float(np.sqrt(np.mean(np.sum(sc**2, axis=1)))), 1e-6)
    jac = np.column_stack([(n[:, 1] * sc[:, 0] - n[:, 0] * sc[:, 1]) / radius, n[:, 0], n[:, 1]])
    evals = np.linalg.eigvalsh(jac.T @ jac)
    tr_vals, tr_vecs = np.linalg.eigh(n.T @ n)
    weak = tr_vecs[:, 0] if tr_vals[0] < options.weak_ratio * max(tr_vals[1], 1e-12) else None
    return Icp2dResult(
        yaw_rad=float(math.atan2(math.sin(yaw), math.cos(yaw))),
        t_m=t,
        rms_m=float(np.sqrt(np.mean(r**2))),
        inlier_fraction=float(ok.sum()) / n_src,
        mutual_inliers=mutual,
        constraint=np.asarray(evals),
        weak_direction=None if weak is None else np.asarray(weak),
    )


def best_icp(source: Plan, target: Plan, yaw0_rad: float, t0_m: npt.ArrayLike, options: AlignOptions) -> Icp2dResult:
    """:func:`icp_2d` from the rough pose turned by each yaw offset of the search grid; the most inliers wins.

    Every start runs the coarse distances (0.25 m and up) on a subsample of the source; only the winner runs the fine
    ones on all of it.
    """
    tree = cKDTree(target.xy)
    coarse = [d for d in options.distances_m if d >= 0.25] or list(options.distances_m[:1])
    fine = [d for d in options.distances_m if d < 0.25]
    stride = max(1, len(source.xy) // 3000)
    sub = Plan(source.xy[::stride], source.normals[::stride])
    steps = int(options.yaw_search_deg // options.yaw_step_deg)
    offsets = [k * options.yaw_step_deg for k in range(-steps, steps + 1)]
    t0 = np.asarray(t0_m, dtype=np.float64).reshape(2)
    # Turning about the plan's centroid (not the sensor) keeps the start overlapping the target.
    centroid = source.xy.mean(axis=0) if len(source.xy) else np.zeros(2)
    best: Icp2dResult | None = None
    for off in offsets:
        yaw = yaw0_rad + math.radians(off)
        anchor = _rot2(yaw0_rad) @ centroid + t0
        t = anchor - _rot2(yaw) @ centroid
        res = icp_2d(sub, target, yaw, t, options, tree, coarse)
        if best is None or (res.inlier_fraction, -res.rms_m) > (best.inlier_fraction, -best.rms_m):
            best = res
    assert best is not None
    return icp_2d(source, target, best.yaw_rad, best.t_m, options, tree, fine) if fine else best


def _pose(tilt: FloatArray, height_m: float, yaw_rad: float, t_m: FloatArray) -> Pose:
    rot = rotation_matrix(0.0, 0.0, yaw_rad) @ tilt
    roll, pitch, yaw = rotation_to_rpy_rad(rot)
    return Pose(
        (float(t_m[0]), float(t_m[1]), float(height_m)),
        (math.degrees(roll), math.degrees(pitch), math.degrees(yaw)),
    )


def _levelled_yaw_xy(pose: Pose, tilt: FloatArray) -> tuple[float, FloatArray]:
    """The yaw of the levelled frame and x, y that reproduce ``pose`` best given the levelled tilt."""
    r = pose.rotation @ tilt.T  # ~ Rz(yaw)
    return float(math.atan2(r[1, 0], r[0, 0])), np.asarray(pose.position_m[:2], dtype=np.float64)


def align_site(
    frames: Mapping[str, Sequence[npt.ArrayLike]],
    rough: Mapping[str, Pose],
    reference: str | None = None,
    options: AlignOptions | None = None,
) -> list[SensorAlignment]:
    """Align every sensor of ``frames`` to the reference sensor (the first one when ``reference`` is None).

    Sensors are aligned in the given order, each against the plan of the reference and of the sensors aligned
    successfully before it, so a sensor overlapping only a neighbour of the reference is still placed.

    Args:
        frames: per sensor id, its frames (each (N, >= 3) sensor-frame points, metres).
        rough: per sensor id, its rough pose (the site config's).
        reference: the sensor whose yaw and x, y define the site frame.
        options: alignment options.

    Raises:
        AlignmentError: the reference itself cannot be levelled or has no plan features.
        ValueError: a sensor without a rough pose, an unknown reference, or fewer than two sensors.
    """
    opts = options or AlignOptions()
    ids = list(frames)
    if len(ids) < 2:
        raise ValueError(f"alignment needs two or more sensors, got {len(ids)}")
    missing = [s for s in ids if s not in rough]
    if missing:
        raise ValueError(f"no rough pose for {missing}")
    ref = reference if reference is not None else ids[0]
    if ref not in frames:
        raise ValueError(f"reference {ref!r} is not among the sensors {ids}")
    order = [ref, *(s for s in ids if s != ref)]
    out: list[SensorAlignment] = []
    target: Plan | None = None
    for sid in order:
        t0 = time.perf_counter()
        bg = static_background(frames[sid], opts.voxel_m, opts.static_fraction, opts.min_range_m, opts.max_range_m)
        try:
            lev = level(bg, rough[sid], opts)
        except AlignmentError as exc:
            if sid == ref:
                raise AlignmentError(f"reference {sid}: {exc}") from exc
            out.append(_failed(sid, rough[sid], str(exc), time.perf_counter() - t0))
            continue
        yaw0, xy0 = _levelled_yaw_xy(rough[sid], lev.tilt)
        if sid == ref:
            if len(lev.plan.xy) < opts.min_mutual_inliers:
                raise AlignmentError(
                    f"reference {sid}: only {len(lev.plan.xy)} points on walls and columns: record longer or pick "
                    "another reference"
                )
            target = lev.plan.transformed(yaw0, xy0)
            out.append(
                SensorAlignment(
                    sid,
                    _pose(lev.tilt, lev.height_m, yaw0, xy0),
                    True,
                    lev.floor.rms_m,
                    lev.floor.inliers,
                    None,
                    True,
                    "",
                    time.perf_counter() - t0,
                )
            )
            continue
        assert target is not None
        if len(lev.plan.xy) < opts.min_mutual_inliers:
            msg = f"only {len(lev.plan.xy)} points on walls and columns (need {opts.min_mutual_inliers})"
            out.append(_failed(sid, rough[sid], msg, time.perf_counter() - t0))
            continue
        res = best_icp(lev.plan, target, yaw0, xy0, opts)
        msg = ""
        if res.mutual_inliers < opts.min_mutual_inliers or res.inlier_fraction < opts.min_inlier_fraction:
            msg = (
                f"overlap too small: {res.mutual_inliers} mutual inliers (need {opts.min_mutual_inliers}), "
                f"{res.inlier_fraction:.0%} of its wall points within {opts.inlier_m} m of the reference (need "
                f"{opts.min_inlier_fraction:.0%}); check that the sensors see common walls or columns and that the "
                f"rough pose is within {opts.yaw_search_deg:.0f} deg and about 1 m"
            )
        ok = not msg
        out.append(
            SensorAlignment(
                sid,
                _pose(lev.tilt, lev.height_m, res.yaw_rad, res.t_m),
                False,
                lev.floor.rms_m,
                lev.floor.inliers,
                res,
                ok,
                msg,
                time.perf_counter() - t0,
            )
        )
        if ok:
            placed = lev.plan.transformed(res.yaw_rad, res.t_m)
            target = Plan(np.concatenate([target.xy, placed.xy]), np.concatenate([target.normals, placed.normals]))
    return out


def _failed(sensor: str, rough: Pose, message: str, elapsed_s: float) -> SensorAlignment:
    return SensorAlignment(sensor, rough, False, float("nan"), 0, None, False, message, elapsed_s)


def pose_errors(estimate: Pose, truth: Pose) -> dict[str, float]:
    """Errors of a pose against the truth: yaw (deg, wrapped), xy (m), height (m), roll and pitch (deg)."""
    er, ep, ey = estimate.rotation_deg
    tr, tp, ty = truth.rotation_deg
    return {
        "yaw_deg": abs((ey - ty + 180.0) % 360.0 - 180.0),
        "xy_m": float(
            math.hypot(estimate.position_m[0] - truth.position_m[0], estimate.position_m[1] - truth.position_m[1])
        ),
        "height_m": abs(estimate.position_m[2] - truth.position_m[2]),
        "roll_deg": abs((er - tr + 180.0) % 360.0 - 180.0),
        "pitch_deg": abs(ep - tp),
    }
