"""Per-sensor ray casting: a static room rendered once, people re-cast every rotation.

A static sensor fires the same rays every rotation, so the room (walls, floor, ceiling, furniture) is ray cast
once per sensor at start-up. Each rotation then only re-casts the rays that can reach a person: the rays are
sorted by their azimuth in the site plan (BEV), and each person's bounding circle selects an angular window of
them with a binary search; a bounding-cylinder test narrows the window before the exact ellipsoid test. A ray
keeps the nearest of the static and the person hits, so people occlude the room and each other.

Measurement effects: Gaussian range noise, random dropouts (more on dark surfaces and at grazing incidence),
the sensor's 0.05-50 m range window, and, in dual-return mode, a second (last) return from the background for
beams grazing a person's outline.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from shared.geometry import Pose
from shared.sim.beams import RotationSchedule
from shared.sim.raycast import (
    box_hit_normal_axis,
    inverse_directions,
    ray_box_entry,
    ray_box_exit,
    ray_ellipsoids,
    ray_vertical_cylinder,
)
from shared.sim.scenes import Scene, SensorSpec

FloatArray = npt.NDArray[np.float64]

PERSON_RADIUS_M = 0.55
MIN_RANGE_M = 0.05
MAX_RANGE_M = 49.9


class NoiseOptions(BaseModel):
    """Measurement effects of the simulated sensor."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    range_sigma_m: float = Field(0.015, ge=0.0, le=0.5, description="Standard deviation of range noise, metres")
    dropout_probability: float = Field(
        0.003, ge=0.0, le=1.0, description="Chance that any return is lost, per ray and rotation"
    )
    dark_dropout_probability: float = Field(
        0.3, ge=0.0, le=1.0, description="Extra loss chance for a 0 % reflectivity surface (fades out at 20 %)"
    )
    grazing_dropout_probability: float = Field(
        0.6, ge=0.0, le=1.0, description="Extra loss chance at 90 deg incidence (fades out below 80 deg)"
    )
    intensity_sigma: float = Field(
        2.0, ge=0.0, le=50.0, description="Standard deviation of the (uniform, integer) reflectivity noise, percent"
    )
    edge_threshold: float = Field(
        0.93,
        ge=0.0,
        le=1.0,
        description="Dual return: beams passing a person's outline closer than this (0 centre, 1 outline, in "
        "ellipsoid units) also return from the background behind",
    )


#: Noise fitted to the real QT128 capture (the kit's ``data/hesai/qt128``, an indoor room) by ``spbtrack simulate
#: --compare-real`` (services/simulator/realism.py; before/after figures in docs/simulator.md): range noise along the
#: beam on the room's planes (surface roughness included), random dropout from the missing returns an empty box room
#: does not explain, and the reflectivity spread on the planes. The defaults of :class:`NoiseOptions` stay as they
#: were: every scene figure and the tuned presets were measured with them.
QT128_FITTED_NOISE = NoiseOptions(range_sigma_m=0.0181, dropout_probability=0.0124, intensity_sigma=11.5)


@dataclass
class PersonPose:
    """A posed person handed to the renderer.

    Attributes:
        index: person index (into the trajectories).
        xy: (2,) floor position of the body axis.
        height_m: body height (for the bounding cylinder).
        centres, scale_rot, reflectivity: the body ellipsoids (see :func:`people.body_primitives`).
        rays: which rays may hit this pose: ``None`` all, ``"early"`` only rays fired in the first half of the
            rotation, ``"late"`` only those of the second half. A person at the rotation's seam is hit by rays fired
            at its start and at its end, a period apart (channel azimuth offsets reach 10 degrees): it is posed twice.
    """

    index: int
    xy: FloatArray
    height_m: float
    centres: FloatArray
    scale_rot: FloatArray
    reflectivity: npt.NDArray[np.int64]
    rays: Literal["early", "late"] | None = None


@dataclass
class RenderedRotation:
    """One rotation's measurements.

    Attributes:
        range_m: (n_returns, R) range per ray; 0 = no return. Dual: row 0 last, row 1 strongest.
        intensity: (n_returns, R) reflectivity 0-255.
        person: (R,) person index hit by the strongest return, -1 for the room or no return.
    """

    range_m: npt.NDArray[np.float32]
    intensity: npt.NDArray[np.uint8]
    person: npt.NDArray[np.int64]

    def person_hits(self, n_people: int) -> npt.NDArray[np.int64]:
        """Number of returns on each person index (strongest return)."""
        hit = self.person[(self.person >= 0) & (self.range_m[-1] > 0)]
        return np.bincount(hit, minlength=n_people)


class SensorRenderer:
    """Renders the rotations of one static sensor in one scene.

    Args:
        scene: the scene.
        sensor: the sensor and its pose.
        schedule: the rotation's rays (sensor frame).
        dual: produce two returns per ray.
        noise: measurement effects.
    """

    def __init__(
        self, scene: Scene, sensor: SensorSpec, schedule: RotationSchedule, dual: bool, noise: NoiseOptions
    ) -> None:
        self.scene = scene
        self.sensor = sensor
        self.schedule = schedule
        self.dual = dual
        self.noise = noise
        self.pose = Pose(sensor.position_m, sensor.rotation_deg)
        self.rotation = self.pose.rotation
        self.origin = self.pose.translation_m
        self.dirs = schedule.directions @ self.rotation.T
        self.static_range, self.static_refl, self.static_cos = self._render_static()
        self._static_drop32 = self._drop_probability(self.static_refl.astype(np.float64), self.static_cos).astype(
            np.float32
        )
        self._static_range32 = self.static_range.astype(np.float32)
        self._static_refl32 = self.static_refl.astype(np.float32)
        bev_norm = np.linalg.norm(self.dirs[:, :2], axis=1)
        self._bev_norm = bev_norm
        az = np.arctan2(self.dirs[:, 1], self.dirs[:, 0])
        order = np.argsort(az, kind="stable")
        self._order = order
        self._az_sorted = az[order]
        # Rise per horizontal metre, and along-ray distance per horizontal metre (near-vertical rays: huge).
        safe_bev = np.maximum(bev_norm, 1e-9)
        self._slope_sorted = (self.dirs[:, 2] / safe_bev)[order]
        self._inv_bev = 1.0 / safe_bev
        self._late_ray = schedule.ray_time_ns >= 0.5 * schedule.period_ns

    # ---- static room ------------------------------------------------------------------------------------
    def _render_static(self) -> tuple[FloatArray, npt.NDArray[np.int64], FloatArray]:
        scene, o, d = self.scene, self.origin, self.dirs
        lo, hi = np.asarray(scene.bounds_lo, dtype=np.float64), np.asarray(scene.bounds_hi, dtype=np.float64)
        inv = inverse_directions(d)
        t = ray_box_exit(o, d, lo, hi, inv)
        axis = box_hit_normal_axis(o, d, t, lo, hi)
        refl = np.where(
            axis == 2,
            np.where(d[:, 2] < 0.0, scene.floor_reflectivity, scene.ceiling_reflectivity),
            scene.wall_reflectivity,
        ).astype(np.int64)
        cos = np.abs(d[np.arange(len(d)), axis])
        for box in scene.boxes:
            blo, bhi = np.asarray(box.lo, dtype=np.float64), np.asarray(box.hi, dtype=np.float64)
            tb = ray_box_entry(o, d, blo, bhi, inv)
            closer = tb < t
            if not closer.any():
                continue
            ax = box_hit_normal_axis(o, d[closer], tb[closer], blo, bhi)
            t = np.where(closer, tb, t)
            refl[closer] = box.reflectivity
            cos[closer] = np.abs(d[closer][np.arange(int(closer.sum())), ax])
        for cyl in scene.cylinders:
            tc = ray_vertical_cylinder(o, d, np.asarray(cyl.centre_xy, dtype=np.float64), cyl.radius_m,
                                       cyl.z0_m, cyl.z1_m)  # fmt: skip
            closer = tc < t
            if not closer.any():
                continue
            p = o + d[closer] * tc[closer][:, None]
            normal = p[:, :2] - np.asarray(cyl.centre_xy)
            normal /= np.linalg.norm(normal, axis=1, keepdims=True)
            t = np.where(closer, tc, t)
            refl[closer] = cyl.reflectivity
            cos[closer] = np.abs(np.einsum("ij,ij->i", d[closer][:, :2], normal))
        return t, refl, cos

    def _drop_probability(self, refl: FloatArray, cos_incidence: FloatArray) -> FloatArray:
        n = self.noise
        dark = np.clip((20.0 - refl) / 20.0, 0.0, 1.0)
        grazing = np.clip((0.17 - cos_incidence) / 0.17, 0.0, 1.0)
        return np.asarray(
            n.dropout_probability + n.dark_dropout_probability * dark + n.grazing_dropout_probability * grazing
        )

    # ---- people -----------------------------------------------------------------------------------------
    def azimuth_fractions(self, x_m: FloatArray, y_m: FloatArray, height_m: FloatArray) -> FloatArray:
        """Where in the rotation (0..1 from its start) the beams sweep past each floor position (vectorised)."""
        p = np.stack([x_m, y_m, 0.55 * np.asarray(height_m)], axis=1) - self.origin
        local = p @ self.rotation  # rows: R^T (p - o)
        phi_deg = (-np.degrees(np.arctan2(local[:, 1], local[:, 0]))) % 360.0
        return np.asarray(phi_deg / 360.0)

    def _candidates(self, person: PersonPose, current: npt.NDArray[np.floating]) -> npt.NDArray[np.int64]:
        """Rays that may hit the person: inside its BEV angular window and its bounding cylinder."""
        rel = person.xy - self.origin[:2]
        dist = float(np.hypot(rel[0], rel[1]))
        r0 = max(dist - PERSON_RADIUS_M, 0.0)
        r1 = dist + PERSON_RADIUS_M
        if dist <= PERSON_RADIUS_M + 0.05:
            spans = [(0, len(self._order))]
        else:
            centre = float(np.arctan2(rel[1], rel[0]))
            half = float(np.arcsin(PERSON_RADIUS_M / dist))
            a0, a1 = centre - half, centre + half
            spans = []
            for lo, hi in ((a0, a1), (a0 + 2 * np.pi, a1 + 2 * np.pi), (a0 - 2 * np.pi, a1 - 2 * np.pi)):
                i0 = int(np.searchsorted(self._az_sorted, lo, side="left"))
                i1 = int(np.searchsorted(self._az_sorted, hi, side="right"))
                if i1 > i0:
                    spans.append((i0, i1))
        oz = self.origin[2]
        top = person.height_m + 0.05
        found = []
        for i0, i1 in spans:
            # Height of each ray where it is within the person's horizontal reach (z is linear in that reach).
            slope = self._slope_sorted[i0:i1]
            za = oz + slope * r0
            zb = oz + slope * r1
            keep = (np.maximum(za, zb) >= 0.0) & (np.minimum(za, zb) <= top)
            idx = self._order[i0:i1][keep]
            # Rays already stopped before the person's reach are occluded.
            near_t = r0 * self._inv_bev[idx]
            found.append(idx[near_t < current[idx]])
        if not found:
            return np.zeros(0, dtype=np.int64)
        return np.concatenate(found) if len(found) > 1 else found[0]

    # ---- one rotation -----------------------------------------------------------------------------------
    def render(self, people: list[PersonPose], rng: np.random.Generator) -> RenderedRotation:
        """Render one rotation with the given posed people (noise drawn from ``rng``)."""
        n_rays = len(self.dirs)
        t = self._static_range32.copy()
        refl = self._static_refl32.copy()
        person = np.full(n_rays, -1, dtype=np.int64)
        edge = np.zeros(n_rays, dtype=np.float32) if self.dual else None
        for pp in people:
            idx = self._candidates(pp, t)
            if pp.rays is not None and len(idx):
                idx = idx[self._late_ray[idx] == (pp.rays == "late")]
            if len(idx) == 0:
                continue
            th, which, e = ray_ellipsoids(self.origin, self.dirs[idx], pp.centres, pp.scale_rot)
            better = th < t[idx]
            if not better.any():
                continue
            sel = idx[better]
            t[sel] = th[better]
            refl[sel] = pp.reflectivity[which[better]]
            person[sel] = pp.index
            if edge is not None:
                edge[sel] = e[better]
        on_person = np.flatnonzero(person >= 0)
        drop_p = self._static_drop32.copy()
        drop_p[on_person] = self._drop_probability(refl[on_person].astype(np.float64), np.ones(len(on_person)))
        strongest = t + rng.standard_normal(n_rays, dtype=np.float32) * np.float32(self.noise.range_sigma_m)
        lost = rng.random(n_rays, dtype=np.float32) < drop_p
        # Reflectivity noise: uniform integers with the configured standard deviation (cheaper than Gaussian).
        k = round(self.noise.intensity_sigma * np.sqrt(3.0))
        refl += rng.integers(-k, k + 1, n_rays, dtype=np.int16) if k > 0 else 0
        invalid = lost | ~(strongest >= MIN_RANGE_M) | ~(strongest <= MAX_RANGE_M)
        strongest[invalid] = 0.0
        inten = np.clip(refl, 1, 255).astype(np.uint8)
        inten[invalid] = 0
        person[invalid] = -1
        if edge is None:
            return RenderedRotation(strongest[None], inten[None], person)
        # Dual return: beams grazing a person's outline also return from the room behind (the last echo).
        last = strongest.copy()
        last_i = inten.copy()
        grazing = ~invalid & (person >= 0) & (edge > self.noise.edge_threshold)
        if grazing.any():
            back = self.static_range[grazing] + rng.normal(0.0, self.noise.range_sigma_m, int(grazing.sum()))
            ok = np.isfinite(back) & (back <= MAX_RANGE_M) & (back >= MIN_RANGE_M)
            g_idx = np.flatnonzero(grazing)
            last[g_idx[ok]] = back[ok]
            last_i[g_idx[ok]] = np.clip(self.static_refl[g_idx[ok]], 1, 255).astype(np.uint8)
        return RenderedRotation(np.stack([last, strongest]), np.stack([last_i, inten]), person)
