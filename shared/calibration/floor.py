"""A static sensor's height, roll and pitch from the floor plane in its points (pure numpy).

The floor is found by RANSAC among planes whose normal lies within ``max_tilt_deg`` of the sensor's +z axis and that
pass below the sensor, then refined by a least-squares fit of its inliers. With the floor's unit normal ``n``
(pointing up, towards the sensor) and the sensor's height ``h`` above it, roll and pitch are the rotations
``R = Ry(pitch) Rx(roll)`` that take ``n`` to the site's +z (the Contracts' ``R = Rz(yaw) Ry(pitch) Rx(roll)`` with
yaw = 0). Yaw and the x, y position cannot be seen from a floor: :mod:`shared.calibration.align` finds them from
two sensors' floors and walls.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


class CalibrationError(ValueError):
    """No floor plane could be found in the points."""


@dataclass(frozen=True)
class FloorFit:
    """A floor plane ``n . p + d = 0`` in the sensor frame, ``n`` unit and pointing up, ``d`` = height (m)."""

    normal: tuple[float, float, float]
    height_m: float
    inliers: int
    points: int
    rms_m: float


@dataclass(frozen=True)
class PoseEstimate:
    """What the floor tells about a sensor's pose."""

    height_m: float
    roll_deg: float
    pitch_deg: float


def fit_floor(
    points: npt.ArrayLike,
    max_tilt_deg: float = 30.0,
    threshold_m: float = 0.03,
    iterations: int = 500,
    min_range_m: float = 0.5,
    seed: int = 0,
    max_points: int = 200_000,
    mount: str = "upright",
    min_height_m: float = 0.3,
) -> FloorFit:
    """RANSAC fit of the floor in sensor-frame points.

    Args:
        points: (N, >= 3) x, y, z in metres, sensor frame.
        max_tilt_deg: largest angle between the floor normal and the sensor's +z axis, degrees (0-89).
        threshold_m: inlier distance to the plane, metres.
        iterations: RANSAC hypotheses.
        min_range_m: points closer than this to the sensor are ignored (housing, mount), metres.
        seed: random seed (the fit is deterministic for a seed).
        max_points: points subsampled for speed.
        mount: ``upright`` (floor normal near the sensor's +z), ``inverted`` (ceiling mount, upside down: near -z)
            or ``any``.
        min_height_m: planes closer to the sensor than this are not the floor (a ceiling above a ceiling-mounted
            sensor, a desk under a tripod head), metres.

    Raises:
        ValueError: bad arguments.
        CalibrationError: no plane with enough support below the sensor.
    """
    if not 0.0 <= max_tilt_deg < 90.0:
        raise ValueError(f"max_tilt_deg must be in [0, 90), got {max_tilt_deg}")
    if mount not in ("upright", "inverted", "any"):
        raise ValueError(f"mount must be upright, inverted or any, got {mount!r}")
    if threshold_m <= 0 or iterations < 1:
        raise ValueError("threshold_m must be > 0 and iterations >= 1")
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] < 3:
        raise ValueError(f"points must have shape (N, >= 3), got {p.shape}")
    p = p[:, :3]
    p = p[np.isfinite(p).all(axis=1) & (np.linalg.norm(p, axis=1) >= min_range_m)]
    rng = np.random.default_rng(seed)
    if len(p) > max_points:
        p = p[rng.choice(len(p), max_points, replace=False)]
    if len(p) < 50:
        raise CalibrationError(f"only {len(p)} usable points: record longer or check the input")
    cos_tilt = math.cos(math.radians(max_tilt_deg))
    best_count, best_n, best_d = 0, np.zeros(3), 0.0
    idx = rng.integers(0, len(p), size=(iterations, 3))
    for a, b, c in idx:
        n = np.cross(p[b] - p[a], p[c] - p[a])
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n /= norm
        d = -float(n @ p[a])
        if d < 0:  # orient so the sensor (origin) is on the positive side: n points up, d is the height
            n, d = -n, -d
        up = n[2] if mount == "upright" else (-n[2] if mount == "inverted" else abs(n[2]))
        if up < cos_tilt or d < min_height_m:
            continue
        count = int(np.count_nonzero(np.abs(p @ n + d) < threshold_m))
        if count > best_count:
            best_count, best_n, best_d = count, n, d
    if best_count < max(50, 0.02 * len(p)):
        raise CalibrationError(
            f"no floor found: the best plane within {max_tilt_deg} deg of the sensor's z axis has {best_count} of "
            f"{len(p)} points (raise max_tilt_deg for a strongly tilted sensor, or use mount inverted for a "
            "sensor hung upside down)"
        )
    inl = p[np.abs(p @ best_n + best_d) < threshold_m]
    centre = inl.mean(axis=0)
    _, _, vt = np.linalg.svd(inl - centre, full_matrices=False)
    n = vt[2]
    if n @ best_n < 0:
        n = -n
    d = -float(n @ centre)
    resid = inl @ n + d
    return FloorFit(
        normal=(float(n[0]), float(n[1]), float(n[2])),
        height_m=d,
        inliers=len(inl),
        points=len(p),
        rms_m=float(np.sqrt(np.mean(resid**2))),
    )


def pose_from_floor(fit: FloorFit) -> PoseEstimate:
    """Height, roll and pitch (yaw = 0) that put the fitted floor at z = 0 with +z up."""
    nx, ny, nz = fit.normal
    roll = math.atan2(ny, nz)  # Rx(roll) zeroes the normal's y component
    m = math.hypot(ny, nz)
    pitch = math.atan2(-nx, m)  # then Ry(pitch) zeroes its x component
    return PoseEstimate(height_m=fit.height_m, roll_deg=math.degrees(roll), pitch_deg=math.degrees(pitch))


def pose_block(est: PoseEstimate, x_m: float = 0.0, y_m: float = 0.0, yaw_deg: float = 0.0) -> str:
    """The ``pose:`` block of a sensor in the site config YAML."""
    return (
        "pose:\n"
        f"  position_m: [{x_m:.3f}, {y_m:.3f}, {est.height_m:.3f}]  # x, y from the plan (by hand)\n"
        f"  rotation_deg: [{est.roll_deg:.2f}, {est.pitch_deg:.2f}, {yaw_deg:.2f}]  # roll, pitch from the floor; "
        "yaw by hand\n"
    )
