"""A tiny ray-cast room for detector tests: a static sensor, walls, floor, a cabinet and simple people."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]
F32 = npt.NDArray[np.float32]


@dataclass(frozen=True)
class Person:
    """A standing person: legs-and-torso cylinder plus a narrower head, at ``(x, y)`` on the floor."""

    x_m: float
    y_m: float
    height_m: float = 1.75
    radius_m: float = 0.22
    base_z_m: float = 0.0


@dataclass
class Room:
    """A rectangular room with the sensor at ``sensor_m`` (site frame, floor z = 0)."""

    half_x_m: float = 5.0
    half_y_m: float = 4.0
    height_m: float = 3.0
    sensor_m: tuple[float, float, float] = (0.0, 0.0, 2.6)
    cabinet: tuple[float, float, float, float, float] = (-4.0, 2.0, -3.0, 3.5, 1.2)  # x0, y0, x1, y1, height
    az_step_deg: float = 0.8
    el_range_deg: tuple[float, float] = (-60.0, 5.0)
    el_step_deg: float = 1.6
    ramp_start_x_m: float | None = None  # floor rises as z = ramp_slope * (x - start) beyond this x
    ramp_slope: float = 0.0
    noise_m: float = 0.01
    dropout: float = 0.03
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(7))

    def directions(self) -> F64:
        az = np.deg2rad(np.arange(-180.0, 180.0, self.az_step_deg))
        el = np.deg2rad(np.arange(self.el_range_deg[0], self.el_range_deg[1], self.el_step_deg))
        a, e = np.meshgrid(az, el, indexing="ij")
        d = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1)
        return d.reshape(-1, 3)

    def scan(self, people: list[Person]) -> F32:
        """One frame of ``(N, 4)`` points in the sensor frame (the sensor is level: pose = translation only)."""
        o = np.asarray(self.sensor_m)
        d = self.directions()
        t = np.full(len(d), np.inf)
        # Floor and ceiling.
        with np.errstate(divide="ignore", invalid="ignore"):
            for z in (0.0, self.height_m):
                tz = (z - o[2]) / d[:, 2]
                if z == 0.0 and self.ramp_start_x_m is not None:
                    tz = np.where(o[0] + tz * d[:, 0] <= self.ramp_start_x_m, tz, np.inf)
                t = np.where((tz > 0) & (tz < t), tz, t)
            if self.ramp_start_x_m is not None:
                s, x0 = self.ramp_slope, self.ramp_start_x_m
                tr = (s * (o[0] - x0) - o[2]) / (d[:, 2] - s * d[:, 0])
                t = np.where((tr > 0) & (o[0] + tr * d[:, 0] > x0) & (tr < t), tr, t)
            # Walls (inside faces).
            for axis, half in ((0, self.half_x_m), (1, self.half_y_m)):
                for sign in (-1.0, 1.0):
                    tw = (sign * half - o[axis]) / d[:, axis]
                    t = np.where((tw > 0) & (tw < t), tw, t)
        t = np.minimum(t, self._box(o, d))
        for p in people:
            z0 = p.base_z_m
            t = np.minimum(t, self._cylinder(o, d, p.x_m, p.y_m, p.radius_m, z0, z0 + p.height_m - 0.25))
            t = np.minimum(t, self._cylinder(o, d, p.x_m, p.y_m, 0.1, z0 + p.height_m - 0.25, z0 + p.height_m))
        hit = np.isfinite(t) & (self.rng.random(len(t)) > self.dropout)
        t = t[hit] + self.rng.normal(0.0, self.noise_m, hit.sum())
        pts = d[hit] * t[:, None]  # sensor frame = site frame minus the sensor position
        intensity = self.rng.uniform(10, 80, len(pts))
        return np.concatenate([pts, intensity[:, None]], axis=1).astype(np.float32)

    def _box(self, o: F64, d: F64) -> F64:
        x0, y0, x1, y1, h = self.cabinet
        lo, hi = np.array([x0, y0, 0.0]), np.array([x1, y1, h])
        with np.errstate(divide="ignore", invalid="ignore"):
            t0 = (lo - o) / d
            t1 = (hi - o) / d
        tmin = np.nanmax(np.minimum(t0, t1), axis=1)
        tmax = np.nanmin(np.maximum(t0, t1), axis=1)
        return np.where((tmin <= tmax) & (tmin > 0), tmin, np.inf)

    @staticmethod
    def _cylinder(o: F64, d: F64, cx: float, cy: float, r: float, z0: float, z1: float) -> F64:
        ox, oy = o[0] - cx, o[1] - cy
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = 2 * (ox * d[:, 0] + oy * d[:, 1])
        c = ox * ox + oy * oy - r * r
        disc = b * b - 4 * a * c
        ok = (disc >= 0) & (a > 1e-12)
        with np.errstate(invalid="ignore", divide="ignore"):
            t = (-b - np.sqrt(np.where(ok, disc, 0.0))) / (2 * a)
        z = o[2] + t * d[:, 2]
        return np.where(ok & (t > 0) & (z >= z0) & (z <= z1), t, np.inf)
