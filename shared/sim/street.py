"""Outdoor street scenes seen by a car-mounted spinning LiDAR: random layouts, people on them, rendered frames.

A street runs along x through the sensor's position: a road with kerbs, a sidewalk on each side, then building
facades with gaps (side streets, driveways) or low walls and fences. On it stand the things that look a little like
people to a LiDAR and none of which is one: parked and stopped cars (a body and a dark glazed cabin; some vans),
tree trunks with canopies and low foliage, poles, sign posts, bollards, bins, kiosks, box-shaped and irregular
shrubs (clumps of ellipsoids, cast like people), hedges, railings, parked bicycles. People
(the walking body model of :mod:`shared.sim.people`, at random gait phases) stand or walk on the sidewalks, between
parked cars, beside walls and trees, and across the road, alone or side by side.

Everything is drawn from a seed: :func:`build_street` makes a layout, :func:`place_people` poses people on it and
:func:`render_street` ray-casts frames with the HDL-64E pattern (:func:`shared.sim.beams.spinning_schedule`) from a
sensor 1.55-2.05 m above the road. There is no sky: the scene's enclosing box lies beyond the sensor's 50 m range,
so rays that hit nothing return nothing. These scenes are training data for detectors that must work on streets;
they are not used by the indoor scene simulator (``spbtrack simulate``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from shared.sim.beams import HDL64E_AZIMUTH_STEP_DEG, HDL64E_ELEVATIONS_DEG, spinning_schedule
from shared.sim.people import BodyArrays, pose_bodies, posed_boxes, random_body
from shared.sim.render import NoiseOptions, PersonPose, SensorRenderer
from shared.sim.scenes import Box, Cylinder, Scene, SensorSpec

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]

#: Half length of the generated street along x, metres (beyond the sensor's useful range both ways).
STREET_HALF_LENGTH_M = 48.0
#: The enclosing box: farther than the sensor's 49.9 m range from anywhere the sensor stands, so it never returns.
_BOUNDS_M = 110.0
_PERSON_CLEARANCE_M = 0.32


class StreetOptions(BaseModel):
    """Ranges the random street layouts and populations are drawn from."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    road_half_width_m: tuple[float, float] = Field((3.0, 7.0), description="Half width of the road, metres.")
    sidewalk_width_m: tuple[float, float] = Field((1.8, 5.0), description="Width of each sidewalk, metres.")
    people: tuple[int, int] = Field((4, 22), description="People per frame (inclusive range).")
    group_probability: float = Field(
        0.3, ge=0.0, le=1.0, description="Chance that a person gets a companion side by side."
    )
    road_person_probability: float = Field(
        0.2, ge=0.0, le=1.0, description="Chance that a person stands on the road (crossing, beside a car)."
    )
    parked_car_probability: tuple[float, float] = Field(
        (0.3, 0.9), description="Share of the kerbside slots holding a parked car (drawn per street side)."
    )
    clutter_per_10m: tuple[float, float] = Field(
        (1.0, 4.0), description="Street furniture items (poles, bins, bushes, ...) per 10 m of sidewalk."
    )
    sensor_height_m: tuple[float, float] = Field((1.55, 2.05), description="Sensor height above the road, metres.")
    tilt_deg: float = Field(1.5, ge=0.0, le=10.0, description="Sensor roll and pitch drawn within +- this, degrees.")
    range_sigma_m: float = Field(0.02, ge=0.0, le=0.5, description="Range noise of the sensor, metres.")


@dataclass(frozen=True)
class Blob:
    """An irregular static object made of a few ellipsoids (a shrub, a clump of foliage), rendered like a person.

    Attributes:
        xy: ``(2,)`` its position (every ellipsoid lies within 0.55 m of it, the renderer's person radius).
        top_m: height of its highest point.
        centres: ``(k, 3)`` ellipsoid centres; ``scale_rot``: ``(k, 3, 3)`` as the body model's; ``reflectivity``:
            ``(k,)`` percent.
    """

    xy: F64
    top_m: float
    centres: F64
    scale_rot: F64
    reflectivity: npt.NDArray[np.int64]


@dataclass(frozen=True)
class StreetLayout:
    """A street's static geometry and where people may stand.

    Attributes:
        scene: the solids (boxes and cylinders) in a :class:`~shared.sim.scenes.Scene` for the renderer.
        road_half_width_m: half width of the road (the road spans ``|y| <= road_half_width_m``).
        sidewalk_width_m: width of each sidewalk (beyond the kerb).
        blobs: irregular objects (shrubs, foliage) ray-cast with the people.
    """

    scene: Scene
    road_half_width_m: float
    sidewalk_width_m: float
    blobs: tuple[Blob, ...] = ()


def _blob(rng: np.random.Generator, x: float, y: float, z_lo: float, z_hi: float) -> Blob:
    """3-7 random ellipsoids (semi-axes 0.08-0.3 m) around ``(x, y)`` between heights ``z_lo`` and ``z_hi``."""
    k = int(rng.integers(3, 8))
    semi = rng.uniform(0.08, 0.3, (k, 3))
    reach = np.maximum(0.55 - semi.max(axis=1), 0.0)
    ang = rng.uniform(0, 2 * np.pi, k)
    rad = rng.uniform(0, 1, k) * np.minimum(reach, 0.3)
    z = rng.uniform(z_lo, max(z_hi, z_lo + 0.05), k)
    centres = np.column_stack([x + rad * np.cos(ang), y + rad * np.sin(ang), np.maximum(z, semi[:, 2])])
    yaw = rng.uniform(-np.pi, np.pi, k)
    rot = np.zeros((k, 3, 3))
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = (
        np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw), 1.0
    )  # fmt: skip
    scale_rot = np.swapaxes(rot, 1, 2) / semi[:, :, None]
    top = float((centres[:, 2] + semi[:, 2]).max())
    refl = rng.integers(8, 45, k).astype(np.int64)
    return Blob(np.array([x, y]), top, centres, scale_rot, refl)


@dataclass(frozen=True)
class StreetFrame:
    """One rendered frame in the sensor frame (x forward along the street, y left, z up; the road at -height).

    Attributes:
        points: ``(N, 4)`` float32 ``x, y, z, reflectivity`` (0-255) of the strongest returns.
        boxes: ``(M, 7)`` float32 person boxes ``(x, y, z, l, w, h, yaw)``, same frame.
        hits: ``(M,)`` int64 returns on each person.
        sensor_height_m: the sensor's height above the road.
    """

    points: F32
    boxes: F32
    hits: npt.NDArray[np.int64]
    sensor_height_m: float


def _u(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(rng.uniform(lo_hi[0], lo_hi[1]))


def _car(rng: np.random.Generator, x0: float, y_lo: float, length: float) -> list[Box]:
    """A car (or van) along x from ``x0``, its right side at ``y_lo``: a body and a narrower glazed cabin."""
    width = float(rng.uniform(1.65, 1.95))
    van = rng.random() < 0.15
    bottom = float(rng.uniform(0.18, 0.32))
    belt = float(rng.uniform(0.85, 1.05))
    roof = float(rng.uniform(1.85, 2.5)) if van else float(rng.uniform(1.35, 1.6))
    paint = int(rng.integers(5, 85))
    body = Box((x0, y_lo, bottom), (x0 + length, y_lo + width, belt), paint)
    if van:
        return [body, Box((x0, y_lo + 0.03, belt), (x0 + length * 0.85, y_lo + width - 0.03, roof), paint)]
    c0 = x0 + length * float(rng.uniform(0.2, 0.35))
    c1 = x0 + length * float(rng.uniform(0.7, 0.85))
    glass = int(rng.integers(2, 12))
    return [body, Box((c0, y_lo + 0.1, belt), (c1, y_lo + width - 0.1, roof), glass)]


def _furniture(rng: np.random.Generator, x: float, y: float) -> tuple[list[Box], list[Cylinder], list[Blob]]:
    """One item of street furniture standing at ``(x, y)``."""
    kind = int(rng.integers(0, 14))
    refl = int(rng.integers(8, 80))
    if kind >= 12:  # person-sized clump: a narrow shrub, a small conifer, a topiary, a bagged pile
        top = float(rng.uniform(1.0, 2.1))
        return [], [], [_blob(rng, x, y, 0.3 * top, 0.8 * top)]
    if kind in (9, 10):  # shrub, or a row of them (an untrimmed hedge)
        n = 1 if kind == 9 else int(rng.integers(3, 9))
        top = float(rng.uniform(0.5, 2.0))
        return [], [], [_blob(rng, x + 0.7 * i, y, 0.1, top) for i in range(n)]
    if kind == 11:  # railing: thin posts and a top rail
        length = float(rng.uniform(2.0, 8.0))
        h = float(rng.uniform(0.8, 1.3))
        step = float(rng.uniform(0.12, 1.2))
        posts = [Cylinder((x + t, y), 0.025, 0.0, h, refl) for t in np.arange(0.0, length, step)]
        return [Box((x, y - 0.03, h - 0.05), (x + length, y + 0.03, h), refl)], posts, []
    if kind == 0:  # lamp post or mast
        return [], [Cylinder((x, y), float(rng.uniform(0.05, 0.16)), 0.0, float(rng.uniform(3.5, 8.0)), refl)], []
    if kind == 1:  # sign post
        r = float(rng.uniform(0.025, 0.06))
        h = float(rng.uniform(2.0, 3.0))
        sign = float(rng.uniform(0.3, 0.7))
        return (
            [Box((x - 0.03, y - sign / 2, h - sign), (x + 0.03, y + sign / 2, h), refl)],
            [Cylinder((x, y), r, 0.0, h, refl)],
            [],
        )
    if kind == 2:  # bollard
        return [], [Cylinder((x, y), float(rng.uniform(0.06, 0.15)), 0.0, float(rng.uniform(0.6, 1.2)), refl)], []
    if kind == 3:  # bin or post box
        a, b = float(rng.uniform(0.35, 0.8)), float(rng.uniform(0.35, 0.8))
        return [Box((x - a / 2, y - b / 2, 0.0), (x + a / 2, y + b / 2, float(rng.uniform(0.7, 1.4))), refl)], [], []
    if kind == 4:  # bush
        a, b = float(rng.uniform(0.4, 1.6)), float(rng.uniform(0.4, 1.2))
        return [Box((x - a / 2, y - b / 2, 0.0), (x + a / 2, y + b / 2, float(rng.uniform(0.4, 1.6))), refl)], [], []
    if kind == 5:  # hedge along the street
        a = float(rng.uniform(2.0, 8.0))
        return [Box((x - a / 2, y - 0.4, 0.0), (x + a / 2, y + 0.4, float(rng.uniform(0.6, 1.8))), refl)], [], []
    if kind == 6:  # kiosk, ticket machine, electrical cabinet
        a, b = float(rng.uniform(0.4, 1.5)), float(rng.uniform(0.3, 1.2))
        return [Box((x - a / 2, y - b / 2, 0.0), (x + a / 2, y + b / 2, float(rng.uniform(1.2, 2.4))), refl)], [], []
    if kind == 7:  # parked bicycle (along the street)
        return [Box((x - 0.85, y - 0.03, 0.05), (x + 0.85, y + 0.03, float(rng.uniform(0.9, 1.1))), refl)], [], []
    # tree: trunk and canopy
    trunk_top = float(rng.uniform(1.8, 3.2))
    low_foliage = [
        _blob(rng, x + float(rng.uniform(-0.3, 0.3)), y, 1.2, trunk_top) for _ in range(int(rng.integers(0, 3)))
    ]
    return (
        [],
        [
            Cylinder((x, y), float(rng.uniform(0.08, 0.3)), 0.0, trunk_top, int(rng.integers(8, 40))),
            Cylinder((x, y), float(rng.uniform(1.0, 2.8)), trunk_top, trunk_top + float(rng.uniform(2.0, 5.0)), 20),
        ],
        low_foliage,
    )


def build_street(rng: np.random.Generator, options: StreetOptions | None = None) -> StreetLayout:
    """A random street layout around the origin (the street along x)."""
    opt = options or StreetOptions()
    road = _u(rng, opt.road_half_width_m)
    walk = _u(rng, opt.sidewalk_width_m)
    half = STREET_HALF_LENGTH_M
    boxes: list[Box] = []
    cylinders: list[Cylinder] = []
    blobs: list[Blob] = []
    for side in (-1.0, 1.0):
        # Kerb: a 0.1-0.16 m step along the road's edge.
        kerb_h = float(rng.uniform(0.1, 0.16))
        y0, y1 = sorted((side * road, side * (road + 0.25)))
        boxes.append(Box((-half, y0, 0.0), (half, y1, kerb_h), int(rng.integers(20, 50))))
        # Frontage: facades, low walls or fences, with gaps.
        setback = float(rng.uniform(0.0, 3.0))
        front = road + walk + setback
        x = -half
        while x < half:
            seg = float(rng.uniform(4.0, 25.0))
            kind = rng.random()
            depth = 6.0
            if kind < 0.6:
                top = float(rng.uniform(3.0, 20.0))
            elif kind < 0.85:
                top, depth = float(rng.uniform(0.5, 2.2)), float(rng.uniform(0.15, 0.4))
            else:
                top = 0.0  # a gap: side street, car park, driveway
            if top > 0.0:
                inset = float(rng.uniform(0.0, 0.8)) if rng.random() < 0.3 else 0.0
                fy0, fy1 = sorted((side * (front + inset), side * (front + inset + depth)))
                boxes.append(Box((x, fy0, 0.0), (min(x + seg, half), fy1, top), int(rng.integers(10, 75))))
            x += seg
        # Parked cars in kerbside slots.
        share = _u(rng, opt.parked_car_probability)
        x = -half + float(rng.uniform(0.0, 4.0))
        while x < half - 5.0:
            length = float(rng.uniform(3.6, 5.2))
            if rng.random() < share:
                gap_kerb = float(rng.uniform(0.1, 0.5))
                width_guess = 1.8
                y_lo = road - gap_kerb - width_guess if side > 0 else -road + gap_kerb
                boxes.extend(_car(rng, x, y_lo, length))
            x += length + float(rng.uniform(0.5, 3.0))
        # Street furniture and trees on the sidewalk.
        n_items = round(2 * half / 10.0 * _u(rng, opt.clutter_per_10m))
        for _ in range(n_items):
            fx = float(rng.uniform(-half, half))
            fy = side * float(rng.uniform(road + 0.4, road + walk + setback - 0.2))
            b, c, bl = _furniture(rng, fx, fy)
            boxes.extend(b)
            cylinders.extend(c)
            blobs.extend(bl)
    # Cars on the road (stopped in traffic, oncoming), clear of the sensor's own lane near it.
    for _ in range(int(rng.integers(0, 5))):
        cx = float(rng.uniform(-half, half - 5.0))
        if abs(cx) < 8.0:
            continue
        y_lo = float(rng.uniform(-road + 0.3, road - 2.2))
        boxes.extend(_car(rng, cx, y_lo, float(rng.uniform(3.6, 5.2))))
    scene = Scene(
        name="street",
        room_size_m=(2 * half, 2 * (road + walk + 3.0)),
        ceiling_m=_BOUNDS_M,
        bounds_lo=(-_BOUNDS_M, -_BOUNDS_M, 0.0),
        bounds_hi=(_BOUNDS_M, _BOUNDS_M, _BOUNDS_M),
        boxes=boxes,
        cylinders=cylinders,
        floor_reflectivity=int(rng.integers(8, 30)),
        wall_reflectivity=40,
        ceiling_reflectivity=1,
    )
    return StreetLayout(scene, road, walk, tuple(blobs))


def _clearance_ok(scene: Scene, xy: F64, clearance_m: float, blobs: tuple[Blob, ...] = ()) -> bool:
    """Whether a person at ``xy`` keeps ``clearance_m`` from every solid rising above 0.2 m (and from ``blobs``
    below head height)."""
    x, y = float(xy[0]), float(xy[1])
    for blob in blobs:
        if blob.top_m > 0.3 and np.hypot(x - blob.xy[0], y - blob.xy[1]) < 0.55 + clearance_m:
            lowest = float((blob.centres[:, 2]).min())
            if lowest < 1.5:
                return False
    for box in scene.boxes:
        if box.hi[2] < 0.2:
            continue
        dx = max(box.lo[0] - x, 0.0, x - box.hi[0])
        dy = max(box.lo[1] - y, 0.0, y - box.hi[1])
        if dx * dx + dy * dy < clearance_m * clearance_m:
            return False
    for cyl in scene.cylinders:
        if cyl.z0_m > 2.0:  # canopies: people walk under them
            continue
        if np.hypot(x - cyl.centre_xy[0], y - cyl.centre_xy[1]) < cyl.radius_m + clearance_m:
            return False
    return True


def place_people(
    layout: StreetLayout, rng: np.random.Generator, sensor_xy: tuple[float, float], options: StreetOptions | None = None
) -> tuple[list[PersonPose], F64]:
    """Pose a random population on the street: ``(poses for the renderer, (M, 7) site-frame boxes)``.

    People stand 2-45 m from the sensor, at least 0.6 m apart and clear of solids, mostly on the sidewalks.
    """
    opt = options or StreetOptions()
    road, walk = layout.road_half_width_m, layout.sidewalk_width_m
    n_target = int(rng.integers(opt.people[0], opt.people[1] + 1))
    xy: list[F64] = []
    tries = 0
    while len(xy) < n_target and tries < 40 * n_target:
        tries += 1
        side = 1.0 if rng.random() < 0.5 else -1.0
        if rng.random() < opt.road_person_probability:
            y = float(rng.uniform(-road + 0.3, road - 0.3))
        else:
            y = side * float(rng.uniform(road + 0.35, road + walk + 2.5))
        p = np.array([float(rng.uniform(-45.0, 45.0)), y])
        group = [p]
        if rng.random() < opt.group_probability:
            ang = float(rng.uniform(0, 2 * np.pi))
            group.append(p + float(rng.uniform(0.6, 0.85)) * np.array([np.cos(ang), np.sin(ang)]))
        for q in group:
            d = float(np.hypot(q[0] - sensor_xy[0], q[1] - sensor_xy[1]))
            if not 2.0 <= d <= 45.0 or not _clearance_ok(layout.scene, q, _PERSON_CLEARANCE_M, layout.blobs):
                continue
            if any(np.hypot(*(q - o)) < 0.6 for o in xy):
                continue
            xy.append(q)
    if not xy:
        return [], np.zeros((0, 7))
    pos = np.asarray(xy)
    n = len(pos)
    bodies = BodyArrays.of([random_body(rng, (1.0, 1.5)) for _ in range(n)])
    yaw = rng.uniform(-np.pi, np.pi, n)
    walking = rng.random(n) < 0.6
    swing = np.where(walking, rng.uniform(0.5, 1.0, n), 0.0)
    phase = rng.uniform(0, 2 * np.pi, n)
    posed = pose_bodies(bodies, pos[:, 0], pos[:, 1], yaw, phase, swing)
    poses = [
        PersonPose(i, pos[i], float(bodies.height_m[i]), posed.centres[i], posed.scale_rot[i], posed.reflectivity[i])
        for i in range(n)
    ]
    return poses, posed_boxes(posed, yaw)


def render_street(
    seed: int, n_frames: int, options: StreetOptions | None = None, noise: NoiseOptions | None = None
) -> list[StreetFrame]:
    """Render ``n_frames`` frames of one random street (new people each frame) from one sensor pose.

    The layout, sensor pose, people and measurement noise are all drawn from ``seed``.
    """
    opt = options or StreetOptions()
    rng = np.random.default_rng(seed)
    layout = build_street(rng, opt)
    road = layout.road_half_width_m
    height = _u(rng, opt.sensor_height_m)
    sy = float(rng.uniform(-road + 1.0, road - 1.0))
    roll, pitch = (float(v) for v in rng.uniform(-opt.tilt_deg, opt.tilt_deg, 2))
    sensor = SensorSpec("hdl64", (0.0, sy, height), (roll, pitch, 0.0))
    schedule = spinning_schedule(HDL64E_ELEVATIONS_DEG, HDL64E_AZIMUTH_STEP_DEG, 10)
    renderer = SensorRenderer(
        layout.scene, sensor, schedule, dual=False, noise=noise or NoiseOptions(range_sigma_m=opt.range_sigma_m)
    )
    rot = renderer.rotation
    frames: list[StreetFrame] = []
    for _ in range(n_frames):
        poses, boxes = place_people(layout, rng, (0.0, sy), opt)
        n_people = len(poses)
        statics = [
            PersonPose(n_people + i, b.xy, b.top_m, b.centres, b.scale_rot, b.reflectivity)
            for i, b in enumerate(layout.blobs)
        ]
        rendered = renderer.render(poses + statics, rng)
        r = rendered.range_m[-1].astype(np.float64)
        valid = r > 0
        site = renderer.origin + renderer.dirs[valid] * r[valid, None]
        local = (site - renderer.origin) @ rot  # sensor frame: R^T (p - o)
        inten = rendered.intensity[-1][valid].astype(np.float32)
        b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7).copy()
        b[:, :3] -= renderer.origin  # gravity-aligned boxes; the small tilt is left out
        hits = rendered.person_hits(n_people + len(statics))[:n_people]
        frames.append(
            StreetFrame(
                points=np.column_stack([local, inten]).astype(np.float32),
                boxes=b.astype(np.float32),
                hits=np.asarray(hits, dtype=np.int64),
                sensor_height_m=height,
            )
        )
    return frames
