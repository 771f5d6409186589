"""Walking people: body model, itineraries on the scene's walking graph, and their time-stepped simulation.

People move as *units*: a single person or a group of 2-3 walking side by side. A unit walks along the shortest
graph path to its destination (a free standing spot, or a portal where it leaves the scene), stands for a while
at spots, and keeps to the right of its path. Group members keep a lateral offset from the unit's path; where the
free space is narrow (doors, gaps between desks) the offsets shrink and the members fall in behind one another.
A walking unit yields to a person just ahead of it (up to a bounded wait, so that two units never block each
other for good), and people closer than their personal space (0.6 m between centres) are pushed apart, never into
an obstacle, by up to 0.18 m per step: more than a member's formation can pull it in one step, so that two bodies
never overlap (people meeting head-on in a door pass side by side instead of through each other). A unit that
leaves is replaced, after a short delay, by a new unit (new ids) entering at a portal, so that the population stays
near the requested number.

The body of a person is a set of ellipsoids (head, torso, two arms, two legs) posed by a walking gait: legs and
arms swing about the hip and shoulder with a phase driven by the distance walked.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, field_validator
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

from shared.sim.scenes import Scene

FloatArray = npt.NDArray[np.float64]
Sampled = tuple[npt.NDArray[np.bool_], FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]

KEEP_RIGHT_M = 0.3
GROUP_SPACING_M = 0.7
FILE_SPACING_M = 0.8
_ACCEL_MPS2 = 1.5
_HEADING_TAU_S = 0.35
_YIELD_RANGE_M = 1.0
_YIELD_HALF_WIDTH_M = 0.5
_MAX_YIELD_S = 1.5
_IGNORE_AFTER_YIELD_S = 2.0
_CLEARANCE_CELL_M = 0.1
_TRAIL_M = 3.0
_MEMBER_MAX_SPEED_MPS = 1.9
_MIN_GAP_M = 0.6
_MIN_GAP_GROUP_M = 0.55
_MAX_PUSH_M = 0.06
_MIN_WALL_GAP_M = 0.2
_SEPARATION_ITERATIONS = 3
BODY_PRIMITIVES = 6


@dataclass(frozen=True)
class BodyParams:
    """Size, look and pace of one person.

    Attributes:
        height_m: standing height.
        build: width/depth factor (1 = average build).
        shirt_reflectivity, trousers_reflectivity: reflectivity of the upper and lower body, percent.
        speed_mps: preferred walking speed.
    """

    height_m: float
    build: float
    shirt_reflectivity: int
    trousers_reflectivity: int
    speed_mps: float

    @property
    def stride_m(self) -> float:
        """Length of one gait cycle (two steps)."""
        return 0.83 * self.height_m


class WalkerOptions(BaseModel):
    """Behaviour of the walkers."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    dt_s: float = Field(0.05, gt=0.0, le=0.2, description="Simulation step, seconds")
    speed_range_mps: tuple[float, float] = Field(
        (1.0, 1.5), description="Preferred walking speeds are drawn uniformly from this range, m/s"
    )
    stand_range_s: tuple[float, float] = Field(
        (3.0, 20.0), description="Standing times at spots are drawn uniformly from this range, seconds"
    )
    respawn_range_s: tuple[float, float] = Field(
        (1.0, 6.0), description="Delay before a replacement unit enters after one has left, seconds"
    )
    group_fraction: float = Field(
        0.4, ge=0.0, le=1.0, description="Minimum fraction of people who walk in groups of 2 or 3"
    )

    @field_validator("speed_range_mps", "stand_range_s", "respawn_range_s")
    @classmethod
    def _ordered(cls, value: tuple[float, float]) -> tuple[float, float]:
        if not 0.0 <= value[0] <= value[1]:
            raise ValueError("must be (low, high) with 0 <= low <= high")
        return value


def random_body(rng: np.random.Generator, speed_range_mps: tuple[float, float]) -> BodyParams:
    """Draw a person: heights around 1.72 m (1.50-1.98), builds 0.85-1.2, varied clothing."""
    height = float(np.clip(rng.normal(1.72, 0.09), 1.50, 1.98))
    return BodyParams(
        height_m=height,
        build=float(rng.uniform(0.85, 1.2)),
        shirt_reflectivity=int(rng.integers(8, 80)),
        trousers_reflectivity=int(rng.integers(6, 50)),
        speed_mps=float(rng.uniform(*speed_range_mps)),
    )


@dataclass(frozen=True)
class BodyArrays:
    """Body parameters of many people as arrays (P,), for posing them all at once."""

    height_m: FloatArray
    build: FloatArray
    shirt_reflectivity: npt.NDArray[np.int64]
    trousers_reflectivity: npt.NDArray[np.int64]

    @classmethod
    def of(cls, bodies: list[BodyParams]) -> BodyArrays:
        """Stack a list of bodies."""
        return cls(
            np.array([b.height_m for b in bodies], dtype=np.float64),
            np.array([b.build for b in bodies], dtype=np.float64),
            np.array([b.shirt_reflectivity for b in bodies], dtype=np.int64),
            np.array([b.trousers_reflectivity for b in bodies], dtype=np.int64),
        )

    def take(self, index: npt.NDArray[np.int64]) -> BodyArrays:
        """The bodies at ``index``."""
        return BodyArrays(
            self.height_m[index], self.build[index], self.shirt_reflectivity[index], self.trousers_reflectivity[index]
        )


@dataclass
class PosedBodies:
    """Posed ellipsoids of P people, 6 each (head, torso, left leg, right leg, left arm, right arm).

    Attributes:
        centres: (P, 6, 3) ellipsoid centres, site frame.
        scale_rot: (P, 6, 3, 3) ``M = diag(1/semi_axes) @ R.T`` (R: ellipsoid axes -> site frame).
        axes_rot: (P, 6, 3, 3) ``R @ diag(semi_axes)`` (for extents).
        reflectivity: (P, 6) percent.
    """

    centres: FloatArray
    scale_rot: FloatArray
    axes_rot: FloatArray
    reflectivity: npt.NDArray[np.int64]


def pose_bodies(
    bodies: BodyArrays, x_m: FloatArray, y_m: FloatArray, yaw_rad: FloatArray, phase_rad: FloatArray, swing: FloatArray
) -> PosedBodies:
    """Pose P people at once.

    Args:
        bodies: the people (P,).
        x_m, y_m: (P,) floor position of each body axis.
        yaw_rad: (P,) heading (body x axis), counter-clockwise from site +x.
        phase_rad: (P,) gait phase.
        swing: (P,) gait amplitude in [0, 1] (0 standing, 1 full stride).
    """
    h = np.asarray(bodies.height_m, dtype=np.float64)
    b = np.asarray(bodies.build, dtype=np.float64)
    n = h.shape[0]
    zeros, ones = np.zeros(n), np.ones(n)
    hip_z = 0.47 * h
    shoulder_z = 0.81 * h
    sin_phase = np.sin(phase_rad)
    leg = np.deg2rad(24.0) * swing * sin_phase
    arm = np.deg2rad(16.0) * swing * sin_phase
    torso_half = (shoulder_z - hip_z) / 2.0 + 0.05
    # A swung leg is stretched by 1/cos(angle), so that both feet stay on the floor.
    leg_half = hip_z / 2.0 / np.cos(leg)
    arm_half = 0.17 * h
    # Swing angle per primitive (rotation about the body's lateral axis; + swings the lower end forward).
    swing_ang = np.stack([zeros, zeros, leg, -leg, -arm, arm], axis=1)  # (P, 6)
    # Pivot (hip/shoulder; centre for head and torso) and the offset from pivot to centre before swinging.
    pivot = np.stack(
        [
            np.stack([zeros, zeros, h - 0.115], axis=1),
            np.stack([zeros, zeros, hip_z + torso_half - 0.05], axis=1),
            np.stack([zeros, 0.095 * b, hip_z], axis=1),
            np.stack([zeros, -0.095 * b, hip_z], axis=1),
            np.stack([zeros, 0.2 * b + 0.045, shoulder_z - 0.03], axis=1),
            np.stack([zeros, -(0.2 * b + 0.045), shoulder_z - 0.03], axis=1),
        ],
        axis=1,
    )  # (P, 6, 3)
    hang = np.stack([zeros, zeros, -leg_half, -leg_half, -arm_half, -arm_half], axis=1)  # (P, 6) along -z
    semi = np.stack(
        [
            np.stack([0.10 * ones, 0.085 * ones, 0.115 * ones], axis=1),
            np.stack([0.12 * b, 0.2 * b, torso_half], axis=1),
            np.stack([0.075 * b, 0.075 * b, leg_half], axis=1),
            np.stack([0.075 * b, 0.075 * b, leg_half], axis=1),
            np.stack([0.045 * ones, 0.045 * ones, arm_half], axis=1),
            np.stack([0.045 * ones, 0.045 * ones, arm_half], axis=1),
        ],
        axis=1,
    )  # (P, 6, 3)
    # Body rotation about y by -angle: R_y(-a) = [[c, 0, -s], [0, 1, 0], [s, 0, c]] with c = cos a, s = sin a.
    ca, sa = np.cos(swing_ang), np.sin(swing_ang)
    cy, sy = np.cos(yaw_rad)[:, None], np.sin(yaw_rad)[:, None]
    # R = Rz(yaw) @ Ry(-a), written out: columns are the ellipsoid axes in the site frame.
    r = np.zeros((n, BODY_PRIMITIVES, 3, 3))
    r[..., 0, 0] = cy * ca
    r[..., 0, 1] = -sy
    r[..., 0, 2] = -cy * sa
    r[..., 1, 0] = sy * ca
    r[..., 1, 1] = cy
    r[..., 1, 2] = -sy * sa
    r[..., 2, 0] = sa
    r[..., 2, 2] = ca
    # Centre in the body frame: pivot + Ry(-a) @ (0, 0, hang) = pivot + hang * (-sin a, 0, cos a).
    c_body = pivot.copy()
    c_body[..., 0] += -hang * sa
    c_body[..., 2] += hang * ca
    cx = cy * c_body[..., 0] - sy * c_body[..., 1]
    cyy = sy * c_body[..., 0] + cy * c_body[..., 1]
    centres = np.stack([cx + x_m[:, None], cyy + y_m[:, None], c_body[..., 2]], axis=2)
    scale_rot = np.swapaxes(r, 2, 3) / semi[..., :, None]
    axes_rot = r * semi[..., None, :]
    shirt = np.asarray(bodies.shirt_reflectivity)
    trousers = np.asarray(bodies.trousers_reflectivity)
    refl = np.stack([np.full(n, 30), shirt, trousers, trousers, shirt, shirt], axis=1).astype(np.int64)
    return PosedBodies(centres, scale_rot, axes_rot, refl)


def posed_boxes(posed: PosedBodies, yaw_rad: FloatArray) -> FloatArray:
    """Tight gravity-aligned boxes (P, 7) ``(x, y, z, l, w, h, yaw)`` of posed bodies, along their headings."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    n = len(c)
    frame = np.zeros((n, 3, 3))  # rows: heading, left, up
    frame[:, 0, 0], frame[:, 0, 1] = c, s
    frame[:, 1, 0], frame[:, 1, 1] = -s, c
    frame[:, 2, 2] = 1.0
    # Half-extent of an ellipsoid along a unit vector e: |(R diag(semi))^T e|.
    half = np.linalg.norm(np.einsum("nka,npab->npkb", frame, posed.axes_rot), axis=3)  # (P, 6, 3)
    local = np.einsum("nka,npa->npk", frame, posed.centres)
    lo = (local - half).min(axis=1)
    hi = (local + half).max(axis=1)
    mid = (lo + hi) / 2.0
    centre = np.einsum("nka,nk->na", frame, mid)
    size = hi - lo
    yaw = np.arctan2(s, c)
    yaw = np.where(yaw <= -np.pi, yaw + 2.0 * np.pi, yaw)
    return np.column_stack([centre, size, yaw])


def body_primitives(
    body: BodyParams, x_m: float, y_m: float, yaw_rad: float, phase_rad: float, swing: float
) -> PosedBodies:
    """The posed ellipsoids of one person (P = 1), see :func:`pose_bodies`."""
    one = np.ones(1)
    return pose_bodies(BodyArrays.of([body]), one * x_m, one * y_m, one * yaw_rad, one * phase_rad, one * swing)


def body_box(
    body: BodyParams, x_m: float, y_m: float, yaw_rad: float, phase_rad: float, swing: float
) -> tuple[float, float, float, float, float, float, float]:
    """The tight gravity-aligned box ``(x, y, z, l, w, h, yaw)`` of one posed body, oriented along the heading."""
    box = posed_boxes(body_primitives(body, x_m, y_m, yaw_rad, phase_rad, swing), np.array([yaw_rad]))[0]
    return (
        float(box[0]),
        float(box[1]),
        float(box[2]),
        float(box[3]),
        float(box[4]),
        float(box[5]),
        float(box[6]),
    )


@dataclass
class Trajectories:
    """The simulated motion of every person, sampled every ``dt_s``.

    Attributes:
        dt_s: sample spacing.
        ids: (P,) person ids (unique, never reused).
        bodies: body of each person.
        group: (P,) unit id of each person (members of one group share it).
        group_size: (P,) size of the person's unit.
        present: (T, P) the person is in the scene at sample t.
        xy: (T, P, 2) position, metres.
        yaw: (T, P) heading, radians.
        phase: (T, P) gait phase, radians (unwrapped).
        swing: (T, P) gait amplitude in [0, 1].
        standing: (T, P) the person's unit is standing at a spot.
    """

    dt_s: float
    ids: npt.NDArray[np.int64]
    bodies: list[BodyParams]
    group: npt.NDArray[np.int64]
    group_size: npt.NDArray[np.int64]
    present: npt.NDArray[np.bool_]
    xy: FloatArray
    yaw: FloatArray
    phase: FloatArray
    swing: FloatArray
    standing: npt.NDArray[np.bool_]

    @property
    def n_steps(self) -> int:
        """Number of samples."""
        return int(self.present.shape[0])

    def sample_many(self, t_s: npt.ArrayLike, persons: npt.ArrayLike) -> Sampled:
        """Vectorised :meth:`sample`: states of ``persons`` (K,) at times ``t_s`` (K,) or one time.

        Returns ``(present, x, y, yaw, phase, swing)`` arrays of K.
        """
        p = np.asarray(persons, dtype=np.int64)
        f = np.broadcast_to(np.asarray(t_s, dtype=np.float64), p.shape) / self.dt_s
        i0 = np.clip(np.floor(f).astype(np.int64), 0, self.n_steps - 1)
        i1 = np.minimum(i0 + 1, self.n_steps - 1)
        w = np.clip(f - i0, 0.0, 1.0)
        both = self.present[i0, p] & self.present[i1, p]
        # Where the person appears or vanishes between the samples, take the nearer sample as is.
        near = np.where(w < 0.5, i0, i1)
        w = np.where(both, w, 0.0)
        i0 = np.where(both, i0, near)
        i1 = np.where(both, i1, near)
        xy = (1.0 - w)[:, None] * self.xy[i0, p] + w[:, None] * self.xy[i1, p]
        y0, y1 = self.yaw[i0, p], self.yaw[i1, p]
        dyaw = np.arctan2(np.sin(y1 - y0), np.cos(y1 - y0))
        return (
            self.present[i0, p],
            xy[:, 0],
            xy[:, 1],
            y0 + w * dyaw,
            (1.0 - w) * self.phase[i0, p] + w * self.phase[i1, p],
            (1.0 - w) * self.swing[i0, p] + w * self.swing[i1, p],
        )

    def sample(self, t_s: float, person: int) -> tuple[bool, float, float, float, float, float]:
        """State of one person at time ``t_s`` (linear interpolation): ``(present, x, y, yaw, phase, swing)``."""
        present, x, y, yaw, phase, swing = self.sample_many(t_s, np.array([person]))
        return bool(present[0]), float(x[0]), float(y[0]), float(yaw[0]), float(phase[0]), float(swing[0])


class _Graph:
    """All-pairs shortest paths on the scene's walking graph."""

    def __init__(self, scene: Scene) -> None:
        self.names = list(scene.nodes)
        self.index = {n: i for i, n in enumerate(self.names)}
        self.xy = np.array([scene.nodes[n] for n in self.names], dtype=np.float64)
        rows, cols, weights = [], [], []
        for a, b in scene.edges:
            i, j = self.index[a], self.index[b]
            w = float(np.linalg.norm(self.xy[i] - self.xy[j])) + 1e-6
            rows += [i, j]
            cols += [j, i]
            weights += [w, w]
        m = csr_matrix((weights, (rows, cols)), shape=(len(self.names), len(self.names)))
        self.dist, self.pred = shortest_path(m, directed=False, return_predecessors=True)

    def path(self, start: str, goal: str) -> FloatArray:
        """Polyline (K, 2) from ``start`` to ``goal`` with repeated points removed."""
        i, j = self.index[start], self.index[goal]
        seq = [j]
        while seq[-1] != i:
            p = int(self.pred[i, seq[-1]])
            if p < 0:
                raise ValueError(f"no path from {start} to {goal}")
            seq.append(p)
        pts = self.xy[seq[::-1]]
        keep = np.ones(len(pts), dtype=bool)
        keep[1:] = np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6
        return np.asarray(pts[keep])


class _Clearance:
    """Distance from any floor point to the nearest obstacle or wall, from a 0.1 m grid."""

    def __init__(self, scene: Scene) -> None:
        lo = np.asarray(scene.bounds_lo[:2], dtype=np.float64)
        hi = np.asarray(scene.bounds_hi[:2], dtype=np.float64)
        self.lo = lo
        shape = np.ceil((hi - lo) / _CLEARANCE_CELL_M).astype(int) + 1
        gx = lo[0] + np.arange(shape[0]) * _CLEARANCE_CELL_M
        gy = lo[1] + np.arange(shape[1]) * _CLEARANCE_CELL_M
        xx, yy = np.meshgrid(gx, gy, indexing="ij")
        free = np.ones(shape, dtype=bool)
        free[0, :] = free[-1, :] = free[:, 0] = free[:, -1] = False
        for box in scene.boxes:
            if box.hi[2] < 0.2:
                continue
            free &= ~((xx >= box.lo[0]) & (xx <= box.hi[0]) & (yy >= box.lo[1]) & (yy <= box.hi[1]))
        for cyl in scene.cylinders:
            free &= np.hypot(xx - cyl.centre_xy[0], yy - cyl.centre_xy[1]) > cyl.radius_m
        self.dist = ndimage.distance_transform_edt(free) * _CLEARANCE_CELL_M

    def at(self, xy: FloatArray) -> float:
        """Clearance at one point, metres."""
        return float(self.many(np.asarray(xy)[None])[0])

    def many(self, xy: FloatArray) -> FloatArray:
        """Clearance at (N, 2) points, metres."""
        idx = np.rint((np.asarray(xy) - self.lo) / _CLEARANCE_CELL_M).astype(int)
        idx = np.clip(idx, 0, np.asarray(self.dist.shape) - 1)
        return np.asarray(self.dist[idx[:, 0], idx[:, 1]])


@dataclass
class _Unit:
    members: list[int]
    lateral_m: FloatArray  # per member, right of the path
    lag_rank: FloatArray  # per member, place in single file
    speed_mps: float
    node: str
    path: FloatArray = field(default_factory=lambda: np.zeros((1, 2)))
    cum: FloatArray = field(default_factory=lambda: np.zeros(1))
    cum_list: list[float] = field(default_factory=lambda: [0.0])
    s_m: float = 0.0
    v_mps: float = 0.0
    mode: str = "stand"  # stand | walk | gone
    timer_s: float = 0.0
    goal: str = ""
    heading: FloatArray = field(default_factory=lambda: np.array([1.0, 0.0]))
    actual: dict[int, FloatArray] = field(default_factory=dict)
    yield_s: float = 0.0
    ignore_s: float = 0.0
    entry_portal: str = ""

    def point_at(self, s_m: float) -> FloatArray:
        """The point at arc length ``s_m`` along the path (clamped to its ends)."""
        cum = self.cum_list
        if len(cum) == 1:
            return np.asarray(self.path[0])
        s = min(max(s_m, 0.0), cum[-1])
        k = min(bisect.bisect_right(cum, s) - 1, len(cum) - 2)
        seg = cum[k + 1] - cum[k]
        w = 0.0 if seg <= 0 else (s - cum[k]) / seg
        p0 = self.path[k]
        return np.asarray(p0 + w * (self.path[k + 1] - p0))

    def set_path(self, path: FloatArray, keep_trail: bool = True) -> None:
        """Follow ``path`` from its start; the last few metres already walked stay behind it as a trail."""
        trail = np.zeros((0, 2))
        if keep_trail and self.cum[-1] > 0.0:
            lo = max(0.0, self.s_m - _TRAIL_M)
            inner = (self.cum > lo) & (self.cum < self.s_m)
            trail = np.vstack([self.point_at(lo)[None], self.path[inner], self.point_at(self.s_m)[None]])
        full = np.vstack([trail, path])
        keep = np.ones(len(full), dtype=bool)
        keep[1:] = np.linalg.norm(np.diff(full, axis=0), axis=1) > 1e-6
        full = full[keep]
        self.path = full
        seg = np.linalg.norm(np.diff(full, axis=0), axis=1) if len(full) > 1 else np.zeros(0)
        self.cum = np.concatenate([[0.0], np.cumsum(seg)])
        self.cum_list = [float(c) for c in self.cum]
        trail_len = float(np.sum(np.linalg.norm(np.diff(trail, axis=0), axis=1))) if len(trail) > 1 else 0.0
        self.s_m = trail_len


class WalkerSimulation:
    """Time-stepped simulation of the people of a scene.

    Args:
        scene: the scene (its walking graph, spots and portals).
        n_people: population to keep in the scene.
        duration_s: simulated time.
        rng: random generator (the whole simulation is a function of its state).
        options: behaviour options.
    """

    def __init__(
        self,
        scene: Scene,
        n_people: int,
        duration_s: float,
        rng: np.random.Generator,
        options: WalkerOptions | None = None,
    ) -> None:
        if n_people < 0:
            raise ValueError(f"n_people must be >= 0, got {n_people}")
        if duration_s <= 0:
            raise ValueError(f"duration_s must be > 0, got {duration_s}")
        self.scene = scene
        self.n_people = n_people
        self.duration_s = duration_s
        self.rng = rng
        self.opt = options or WalkerOptions()
        self.graph = _Graph(scene)
        self.clearance = _Clearance(scene)
        self.bodies: list[BodyParams] = []
        self.person_unit: list[int] = []
        self.units: list[_Unit] = []
        self.reserved: dict[str, int] = {}

    # ---- itinerary -------------------------------------------------------------------------------------------
    def _group_sizes(self) -> list[int]:
        n = self.n_people
        grouped_target = int(np.ceil(self.opt.group_fraction * n))
        sizes: list[int] = []
        grouped = 0
        while grouped < grouped_target and n - sum(sizes) >= 2:
            size = 3 if (self.rng.random() < 0.3 and n - sum(sizes) >= 3) else 2
            sizes.append(size)
            grouped += size
        sizes += [1] * (n - sum(sizes))
        order = self.rng.permutation(len(sizes))
        return [sizes[i] for i in order]

    def _new_unit(self, size: int, node: str) -> int:
        members = []
        for _ in range(size):
            self.bodies.append(random_body(self.rng, self.opt.speed_range_mps))
            self.person_unit.append(len(self.units))
            members.append(len(self.bodies) - 1)
        jitter = float(self.rng.uniform(-0.12, 0.12))
        spread = (np.arange(size) - (size - 1) / 2.0) * GROUP_SPACING_M
        lateral = np.asarray(KEEP_RIGHT_M + jitter + spread, dtype=np.float64)
        unit = _Unit(
            members=members,
            lateral_m=lateral,
            lag_rank=np.arange(size, dtype=np.float64),
            speed_mps=min(self.bodies[m].speed_mps for m in members),
            node=node,
        )
        unit.set_path(self.graph.xy[[self.graph.index[node]]])
        self.units.append(unit)
        return len(self.units) - 1

    def _free_spots(self) -> list[str]:
        return [s for s in self.scene.spots if s not in self.reserved]

    def _choose_goal(self, uid: int, allow_exit: bool = True) -> str:
        unit = self.units[uid]
        free = [s for s in self._free_spots() if s != unit.node]
        exits = [p for p in self.scene.portals if p != unit.entry_portal] or list(self.scene.portals)
        if allow_exit and (not free or self.rng.random() < self.scene.exit_probability):
            return str(exits[int(self.rng.integers(len(exits)))])
        if not free:
            return str(exits[int(self.rng.integers(len(exits)))])
        return str(free[int(self.rng.integers(len(free)))])

    def _start_walk(self, uid: int, goal: str) -> None:
        unit = self.units[uid]
        self.reserved = {k: v for k, v in self.reserved.items() if v != uid}
        if goal in self.scene.spots:
            self.reserved[goal] = uid
        unit.goal = goal
        unit.set_path(self.graph.path(unit.node, goal))
        unit.mode = "walk"
        if len(unit.members) > 1 and unit.actual:
            # Members keep their side: the one furthest right of the new direction takes the rightmost place.
            ahead = unit.point_at(unit.s_m + 1.0) - unit.point_at(unit.s_m)
            norm = float(np.linalg.norm(ahead))
            if norm > 1e-6:
                right = np.array([ahead[1], -ahead[0]]) / norm
                proj = [float(unit.actual.get(m, np.zeros(2)) @ right) for m in unit.members]
                order = np.argsort(proj)
                slots = np.sort(unit.lateral_m)
                lateral = np.empty_like(slots)
                lateral[order] = slots
                unit.lateral_m = lateral

    # ---- simulation ------------------------------------------------------------------------------------------
    def run(self) -> Trajectories:
        """Simulate and return the sampled trajectories."""
        dt = self.opt.dt_s
        n_steps = int(np.ceil(self.duration_s / dt)) + 2
        sizes = self._group_sizes()
        inner_nodes = [
            n for n in self.scene.nodes if n not in self.scene.portals and not n.endswith(("_out", "_portal"))
        ]
        start_nodes = list(self.rng.permutation(inner_nodes))
        for size in sizes:
            if start_nodes:
                uid = self._new_unit(size, str(start_nodes.pop()))
                self._start_walk(uid, self._choose_goal(uid, allow_exit=self.rng.random() < 0.3))
                # Start somewhere along the first leg, so the scene does not begin on the graph's nodes.
                unit = self.units[uid]
                lag = FILE_SPACING_M * (size - 1)
                unit.s_m = min(float(unit.cum[-1]), lag + float(self.rng.uniform(0.0, 0.6)) * float(unit.cum[-1]))
                unit.v_mps = unit.speed_mps
                ahead = unit.point_at(unit.s_m + 0.8) - unit.point_at(unit.s_m - 0.2)
                if float(np.linalg.norm(ahead)) > 1e-6:
                    unit.heading = ahead / float(np.linalg.norm(ahead))
            else:
                portal = str(self.scene.portals[int(self.rng.integers(len(self.scene.portals)))])
                uid = self._new_unit(size, portal)
                unit = self.units[uid]
                unit.mode = "spawn"
                unit.entry_portal = portal
                unit.timer_s = float(self.rng.uniform(0.0, 20.0))

        records: list[dict[int, tuple[float, float, float, float, float, bool]]] = []
        phase: dict[int, float] = {}
        swing: dict[int, float] = {}
        yaw: dict[int, float] = {}
        last_xy: dict[int, FloatArray] = {}
        positions: dict[int, FloatArray] = {}
        for _ in range(n_steps):
            self._step_units(dt, positions)
            positions = self._limit_speed(self._separate(self._member_positions(dt)), positions, dt)
            rec: dict[int, tuple[float, float, float, float, float, bool]] = {}
            for pid, xy in positions.items():
                unit = self.units[self.person_unit[pid]]
                prev = last_xy.get(pid)
                step = 0.0 if prev is None else float(np.linalg.norm(xy - prev))
                if prev is not None and step > 1e-4:
                    move_yaw = float(np.arctan2(xy[1] - prev[1], xy[0] - prev[0]))
                    alpha = min(1.0, dt / _HEADING_TAU_S) if step / dt > 0.2 else 0.0
                    old = yaw.get(pid, move_yaw)
                    yaw[pid] = old + alpha * float(np.arctan2(np.sin(move_yaw - old), np.cos(move_yaw - old)))
                elif pid not in yaw:
                    yaw[pid] = float(np.arctan2(unit.heading[1], unit.heading[0]))
                phase[pid] = phase.get(pid, float(self.rng.uniform(0, 2 * np.pi))) + (
                    2.0 * np.pi * step / self.bodies[pid].stride_m
                )
                target_swing = min(max((step / dt) / 1.3, 0.0), 1.0)
                swing[pid] = swing.get(pid, target_swing) + min(1.0, dt / 0.3) * (
                    target_swing - swing.get(pid, target_swing)
                )
                last_xy[pid] = xy
                rec[pid] = (float(xy[0]), float(xy[1]), yaw[pid], phase[pid], swing[pid], unit.mode == "stand")
            for pid in list(last_xy):
                if pid not in positions:
                    del last_xy[pid]
            records.append(rec)
        return self._pack(records, dt)

    def _member_positions(self, dt: float) -> dict[int, FloatArray]:
        """Move every member towards its place in its unit (speed-limited, so that formation changes are smooth)."""
        out: dict[int, FloatArray] = {}
        for unit in self.units:
            if unit.mode not in ("walk", "stand"):
                unit.actual.clear()
                continue
            centre = unit.point_at(unit.s_m)
            right = np.array([unit.heading[1], -unit.heading[0]])
            extent = float(np.max(np.abs(unit.lateral_m))) + 0.3
            f = min(max((self.clearance.at(centre) - 0.3) / extent, 0.0), 1.0)
            cap = _MEMBER_MAX_SPEED_MPS * dt
            for k, pid in enumerate(unit.members):
                lag = unit.lag_rank[k] * FILE_SPACING_M * (1.0 - f)
                want = unit.point_at(unit.s_m - lag) + right * unit.lateral_m[k] * f
                prev = unit.actual.get(pid)
                if prev is not None:
                    step = want - prev
                    dist = float(np.linalg.norm(step))
                    if dist > cap:
                        want = prev + step * (cap / dist)
                unit.actual[pid] = want
                out[pid] = want
        return out

    def _separate(self, positions: dict[int, FloatArray]) -> dict[int, FloatArray]:
        """Push apart people closer than their personal space (a few cm per step, never into obstacles)."""
        if len(positions) < 2:
            return positions
        pids = list(positions)
        xy = np.array([positions[p] for p in pids])
        units = np.array([self.person_unit[p] for p in pids])
        min_d = np.where(units[:, None] == units[None, :], _MIN_GAP_GROUP_M, _MIN_GAP_M)
        for _ in range(_SEPARATION_ITERATIONS):
            rel = xy[:, None, :] - xy[None, :, :]
            dist = np.linalg.norm(rel, axis=2)
            np.fill_diagonal(dist, np.inf)
            overlap = np.clip(min_d - dist, 0.0, None)
            if not overlap.any():
                break
            # Coincident people are split along x (any fixed direction keeps the run deterministic).
            unit_rel = np.where(dist[..., None] > 1e-9, rel / np.maximum(dist, 1e-9)[..., None], [1.0, 0.0])
            push = (0.5 * overlap[..., None] * unit_rel).sum(axis=1)
            norm = np.linalg.norm(push, axis=1, keepdims=True)
            push *= np.minimum(1.0, _MAX_PUSH_M / np.maximum(norm, 1e-12))
            moved = xy + push
            ok = self.clearance.many(moved) >= _MIN_WALL_GAP_M
            xy = np.where(ok[:, None], moved, xy)
        out = {p: xy[i] for i, p in enumerate(pids)}
        for p, q in out.items():
            unit = self.units[self.person_unit[p]]
            if p in unit.actual:
                unit.actual[p] = q
        return out

    def _limit_speed(
        self, positions: dict[int, FloatArray], previous: dict[int, FloatArray], dt: float
    ) -> dict[int, FloatArray]:
        """Cap every person's step at the walking speed limit (after the separation pushes)."""
        cap = _MEMBER_MAX_SPEED_MPS * dt
        for p, q in positions.items():
            prev = previous.get(p)
            if prev is None:
                continue
            step = q - prev
            dist = float(np.linalg.norm(step))
            if dist > cap:
                q = prev + step * (cap / dist)
                positions[p] = q
                unit = self.units[self.person_unit[p]]
                if p in unit.actual:
                    unit.actual[p] = q
        return positions

    def _blockers(self, uid: int, positions: dict[int, FloatArray]) -> set[int]:
        """Units with a member just ahead of unit ``uid`` (within 1 m, inside its walking width)."""
        unit = self.units[uid]
        if unit.ignore_s > 0.0 or not positions:
            return set()
        right = np.array([unit.heading[1], -unit.heading[0]])
        lead = unit.point_at(unit.s_m) + right * float(np.mean(unit.lateral_m))
        others = [p for p in positions if self.person_unit[p] != uid]
        if not others:
            return set()
        rel = np.array([positions[p] for p in others]) - lead
        ahead = rel @ unit.heading
        side = np.abs(rel @ right)
        half_width = _YIELD_HALF_WIDTH_M + GROUP_SPACING_M * (len(unit.members) - 1) / 2.0
        hit = (ahead > 0.2) & (ahead < _YIELD_RANGE_M) & (side < half_width)
        return {self.person_unit[others[i]] for i in np.flatnonzero(hit)}

    def _must_yield(self, blockers: dict[int, set[int]]) -> set[int]:
        """Walking units that stop this step: two units blocking each other do not both stop (lower id goes)."""
        stop = set()
        for uid, blocked_by in blockers.items():
            for other in blocked_by:
                mutual = self.units[other].mode == "walk" and uid in blockers.get(other, set())
                if not mutual or uid > other:
                    stop.add(uid)
                    break
        return stop

    def _step_units(self, dt: float, positions: dict[int, FloatArray]) -> None:
        blockers = {uid: self._blockers(uid, positions) for uid, unit in enumerate(self.units) if unit.mode == "walk"}
        stopping = self._must_yield(blockers)
        for uid, unit in enumerate(self.units):
            if unit.mode == "gone":
                continue
            if unit.mode == "spawn":
                unit.timer_s -= dt
                if unit.timer_s <= 0.0:
                    unit.mode = "stand"
                    self._start_walk(uid, self._choose_goal(uid, allow_exit=False))
                continue
            if unit.mode == "stand":
                unit.timer_s -= dt
                if unit.timer_s <= 0.0:
                    self._start_walk(uid, self._choose_goal(uid))
                continue
            # Walking.
            unit.ignore_s = max(0.0, unit.ignore_s - dt)
            remaining = float(unit.cum[-1] - unit.s_m)
            v_target = min(unit.speed_mps, float(np.sqrt(2.0 * _ACCEL_MPS2 * max(remaining, 0.0))) + 0.2)
            if uid in stopping:
                unit.yield_s += dt
                v_target = 0.0
                if unit.yield_s > _MAX_YIELD_S:
                    unit.ignore_s = _IGNORE_AFTER_YIELD_S
                    unit.yield_s = 0.0
            else:
                unit.yield_s = 0.0
            dv = min(max(v_target - unit.v_mps, -2.0 * _ACCEL_MPS2 * dt), _ACCEL_MPS2 * dt)
            unit.v_mps = float(max(0.0, unit.v_mps + dv))
            unit.s_m = min(float(unit.cum[-1]), unit.s_m + unit.v_mps * dt)
            ahead = unit.point_at(unit.s_m + 0.8) - unit.point_at(unit.s_m)
            norm = float(np.linalg.norm(ahead))
            if norm > 1e-6:
                target = ahead / norm
                alpha = min(1.0, dt / _HEADING_TAU_S)
                h = unit.heading + alpha * (target - unit.heading)
                unit.heading = h / max(float(np.linalg.norm(h)), 1e-9)
            if unit.s_m >= unit.cum[-1] - 1e-6:
                unit.node = unit.goal
                if unit.goal in self.scene.portals:
                    unit.mode = "gone"
                    self.reserved = {k: v for k, v in self.reserved.items() if v != uid}
                    self._respawn(len(unit.members))
                else:
                    unit.mode = "stand"
                    unit.v_mps = 0.0
                    unit.timer_s = float(self.rng.uniform(*self.opt.stand_range_s))

    def _respawn(self, size: int) -> None:
        portal = str(self.scene.portals[int(self.rng.integers(len(self.scene.portals)))])
        uid = self._new_unit(size, portal)
        unit = self.units[uid]
        unit.mode = "spawn"
        unit.entry_portal = portal
        unit.timer_s = float(self.rng.uniform(*self.opt.respawn_range_s))

    def _pack(
        self, records: list[dict[int, tuple[float, float, float, float, float, bool]]], dt: float
    ) -> Trajectories:
        n_t, n_p = len(records), len(self.bodies)
        present = np.zeros((n_t, n_p), dtype=bool)
        xy = np.zeros((n_t, n_p, 2))
        yaw = np.zeros((n_t, n_p))
        ph = np.zeros((n_t, n_p))
        sw = np.zeros((n_t, n_p))
        standing = np.zeros((n_t, n_p), dtype=bool)
        for t, rec in enumerate(records):
            for pid, (x, y, a, p, s, st) in rec.items():
                present[t, pid] = True
                xy[t, pid] = (x, y)
                yaw[t, pid] = a
                ph[t, pid] = p
                sw[t, pid] = s
                standing[t, pid] = st
        group = np.asarray(self.person_unit, dtype=np.int64)
        sizes = np.array([len(self.units[g].members) for g in group], dtype=np.int64)
        return Trajectories(
            dt_s=dt,
            ids=np.arange(1, n_p + 1, dtype=np.int64),
            bodies=list(self.bodies),
            group=group,
            group_size=sizes,
            present=present,
            xy=xy,
            yaw=yaw,
            phase=ph,
            swing=sw,
            standing=standing,
        )
