"""Frames, poses and angles shared by every service.

Conventions (see the Contracts in the architecture notes):

* Sensor frame: right-handed, x forward, y left, z up, metres.
* Site frame: right-handed, z up, floor at z = 0, metres.
* A sensor pose maps sensor coordinates to site coordinates:
  ``p_site = R @ p_sensor + t`` with ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.
* Boxes are ``(x, y, z, l, w, h, yaw)`` with z the box centre and yaw about +z in (-pi, pi].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.floating]


def wrap_angle_rad(angle_rad: npt.ArrayLike) -> FloatArray:
    """Wrap angles to (-pi, pi].

    Args:
        angle_rad: any array of angles in radians.

    Returns:
        The same angles wrapped to the half-open interval (-pi, pi], as float64.
    """
    a = np.asarray(angle_rad, dtype=np.float64)
    wrapped = np.mod(a + np.pi, 2.0 * np.pi) - np.pi
    # np.mod maps +pi to -pi; the contract is (-pi, pi], so move -pi back to +pi.
    return np.where(wrapped <= -np.pi, wrapped + 2.0 * np.pi, wrapped)


def rotation_matrix(roll_rad: float, pitch_rad: float, yaw_rad: float) -> npt.NDArray[np.float64]:
    """Rotation ``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (rotations about x, y, z applied in that order)."""
    cr, sr = np.cos(roll_rad), np.sin(roll_rad)
    cp, sp = np.cos(pitch_rad), np.sin(pitch_rad)
    cy, sy = np.cos(yaw_rad), np.sin(yaw_rad)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    return rz @ ry @ rx


def rotation_to_rpy_rad(rot: npt.ArrayLike) -> tuple[float, float, float]:
    """Inverse of :func:`rotation_matrix`: ``(roll, pitch, yaw)`` in radians (pitch in [-pi/2, pi/2])."""
    r = np.asarray(rot, dtype=np.float64)
    pitch = float(np.arcsin(np.clip(-r[2, 0], -1.0, 1.0)))
    roll = float(np.arctan2(r[2, 1], r[2, 2]))
    yaw = float(np.arctan2(r[1, 0], r[0, 0]))
    return roll, pitch, yaw


@dataclass(frozen=True)
class Pose:
    """A rigid transform from a sensor frame to the site frame.

    Attributes:
        position_m: sensor origin in the site frame ``(x, y, z)``, metres.
        rotation_deg: ``(roll, pitch, yaw)`` in degrees, applied about x, then y, then z.
    """

    position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def rotation(self) -> npt.NDArray[np.float64]:
        """The 3x3 rotation matrix of the pose."""
        roll, pitch, yaw = np.deg2rad(np.asarray(self.rotation_deg, dtype=np.float64))
        return rotation_matrix(float(roll), float(pitch), float(yaw))

    @property
    def translation_m(self) -> npt.NDArray[np.float64]:
        """The translation vector, metres."""
        return np.asarray(self.position_m, dtype=np.float64)

    @property
    def yaw_rad(self) -> float:
        """Heading of the sensor's x axis in the site frame, radians."""
        return float(np.arctan2(self.rotation[1, 0], self.rotation[0, 0]))

    @property
    def is_identity(self) -> bool:
        """True when the pose maps sensor coordinates unchanged."""
        return not any(self.position_m) and not any(self.rotation_deg)

    def matrix(self) -> npt.NDArray[np.float64]:
        """The 4x4 homogeneous matrix of the pose."""
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation_m
        return m

    def apply(self, xyz: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """Map ``(N, 3)`` sensor-frame points to the site frame (float32 out)."""
        p = np.asarray(xyz, dtype=np.float32)
        if self.is_identity:
            return p.copy()
        r = self.rotation.astype(np.float32)
        t = self.translation_m.astype(np.float32)
        out: npt.NDArray[np.float32] = p @ r.T + t
        return out

    def inverse_apply(self, xyz: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """Map ``(N, 3)`` site-frame points back to the sensor frame (float32 out)."""
        p = np.asarray(xyz, dtype=np.float32)
        r = self.rotation.astype(np.float32)
        t = self.translation_m.astype(np.float32)
        out = ((p - t) @ r).astype(np.float32, copy=False)
        return out


def points_in_polygon(xy: npt.ArrayLike, polygon: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """Even-odd rule test of ``(N, 2)`` points against a simple polygon ``(K, 2)``, vectorised over points."""
    p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    poly = np.asarray(polygon, dtype=np.float64).reshape(-1, 2)
    inside = np.zeros(len(p), dtype=bool)
    if len(poly) < 3 or len(p) == 0:
        return inside
    x, y = p[:, 0], p[:, 1]
    x0, y0 = poly[:, 0], poly[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    for a_x, a_y, b_x, b_y in zip(x0, y0, x1, y1, strict=True):
        crosses = (a_y > y) != (b_y > y)
        denom = np.where(b_y != a_y, b_y - a_y, 1.0)
        x_cross = a_x + (y - a_y) * (b_x - a_x) / denom
        inside ^= crosses & (x < x_cross)
    return inside
