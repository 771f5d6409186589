"""Training data for the pillar detector: simulated QT128 frames, synthetic frames, augmentation and copy-paste.

A :class:`FrameSample` holds one frame in the site frame (floor at z = 0) with its exact person boxes. Frames come
from the scene simulator (ray-cast QT128 rotations of the indoor scenes, with sensors at varied heights, tilts and
headings) or, for quick tests, from :func:`synthetic_frame` (people as point-sampled ellipsoids on a floor between
walls). Simulated sources are cached as ``.npz`` files so a resumed run does not ray-cast again.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, field_validator

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]


@dataclass(frozen=True)
class FrameSample:
    """One labelled frame.

    Attributes:
        points: ``(N, 4)`` float32 ``x, y, z, intensity`` in the site frame, floor at z = 0.
        sensor_xy: ``(2,)`` the sensor's site position (the BEV grid is centred on it).
        boxes: ``(M, 7)`` float32 person boxes in the site frame.
        hits: ``(M,)`` int64 returns on each person (people with few returns are ignored in evaluation).
        person_ids: ``(M,)`` int64 identity of each person within its source (for re-ID figures).
        source: name of the source (scene, seed, sensor) the frame comes from.
        sensor_z_m: the sensor's height above the floor (NaN when unknown: frames cached before it was kept; the
            beam-pattern augmentation skips them).
    """

    points: F32
    sensor_xy: F64
    boxes: F32
    hits: npt.NDArray[np.int64]
    person_ids: npt.NDArray[np.int64]
    source: str
    sensor_z_m: float = float("nan")


# --------------------------------------------------------------------------------------------------------------- #
# Synthetic frames (no ray casting): for unit tests and quick checks.


def synthetic_frame(
    rng: np.random.Generator, n_people: int = 4, room_m: float = 10.0, source: str = "synthetic"
) -> FrameSample:
    """A room ``room_m`` square with walls, a floor and ``n_people`` people sampled as ellipsoids (no occlusion)."""
    parts: list[F32] = []
    floor = rng.uniform(0.0, room_m, size=(3000, 2))
    parts.append(np.column_stack([floor, rng.normal(0.0, 0.01, 3000), np.full(3000, 30.0)]).astype(np.float32))
    for wall in range(4):
        along = rng.uniform(0.0, room_m, 800)
        z = rng.uniform(0.0, 2.8, 800)
        fixed = np.full(800, 0.0 if wall % 2 == 0 else room_m)
        xy = np.column_stack([along, fixed]) if wall < 2 else np.column_stack([fixed, along])
        parts.append(np.column_stack([xy, z, np.full(800, 60.0)]).astype(np.float32))
    boxes: list[list[float]] = []
    while len(boxes) < n_people:
        x, y = rng.uniform(1.0, room_m - 1.0, 2)
        if any(math.hypot(x - b[0], y - b[1]) < 0.9 for b in boxes):
            continue
        h = float(rng.uniform(1.5, 1.95))
        yaw = float(rng.uniform(-math.pi, math.pi))
        a, b = float(rng.uniform(0.22, 0.3)), float(rng.uniform(0.14, 0.2))
        n = int(rng.integers(60, 200))
        u = rng.normal(size=(n, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        local = u * np.array([b, a, h / 2.0])
        cy, sy = math.cos(yaw), math.sin(yaw)
        px = x + local[:, 0] * cy - local[:, 1] * sy
        py = y + local[:, 0] * sy + local[:, 1] * cy
        pz = local[:, 2] + h / 2.0
        parts.append(np.column_stack([px, py, pz, np.full(n, float(rng.integers(10, 80)))]).astype(np.float32))
        boxes.append([x, y, h / 2.0, 2 * b, 2 * a, h, yaw])
    box_arr = np.asarray(boxes, dtype=np.float32).reshape(-1, 7)
    return FrameSample(
        points=np.concatenate(parts),
        sensor_xy=np.array([room_m / 2.0, room_m / 2.0]),
        boxes=box_arr,
        hits=np.full(len(box_arr), 100, dtype=np.int64),
        person_ids=np.arange(len(box_arr), dtype=np.int64),
        source=source,
    )


# --------------------------------------------------------------------------------------------------------------- #
# Simulated QT128 frames


class SimSource(BaseModel):
    """One simulated recording: a scene, a seed, a population and one sensor pose (jittered from the scene's)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    scene: str = Field(description="Scene name (office, lobby, corridor).")
    seed: int = Field(ge=0, description="Seed of the walkers, the sensor jitter and the measurement noise.")
    n_people: int = Field(12, ge=0, le=200, description="Population kept in the scene.")
    n_frames: int = Field(20, ge=1, le=10000, description="Frames rendered from the recording.")
    frame_spacing_s: float = Field(1.0, gt=0.0, description="Simulated time between rendered frames, s.")
    warmup_s: float = Field(20.0, ge=0.0, description="Simulated time before the first frame (people spread out), s.")
    sensor_index: int = Field(0, ge=0, description="Which of the scene's sensors to start from.")
    height_jitter_m: float = Field(0.6, ge=0.0, description="Sensor height drawn within +- this of the scene's, m.")
    tilt_range_deg: tuple[float, float] = Field((0.0, 20.0), description="Sensor pitch drawn in this range, deg.")
    roll_range_deg: tuple[float, float] = Field((-5.0, 5.0), description="Sensor roll drawn in this range, deg.")
    position_jitter_m: float = Field(2.0, ge=0.0, description="Sensor x, y moved within +- this (kept in the room), m.")
    height_range_m: tuple[float, float] | None = Field(
        None, description="Sensor height drawn uniformly in this range (below the ceiling) instead of the jitter, m."
    )
    fitted_noise: bool = Field(
        False, description="Render with the noise fitted to the real QT128 capture (QT128_FITTED_NOISE)."
    )

    @property
    def key(self) -> str:
        """A stable short name (used for the cache file; options at their defaults that came later are left out,
        so older caches keep their names)."""
        later = {
            k for k in ("height_range_m", "fitted_noise") if getattr(self, k) == type(self).model_fields[k].default
        }
        digest = hashlib.sha1(self.model_dump_json(exclude=later).encode()).hexdigest()[:10]
        return f"{self.scene}_s{self.seed}_p{self.n_people}_{digest}"


def render_source(
    src: SimSource, z_range_m: tuple[float, float] = (-0.3, 2.6), half_extent_m: float = 20.0
) -> list[FrameSample]:
    """Ray-cast the frames of one simulated source (single return, the strongest)."""
    from shared.sim.beams import Qt128Calibration, rotation_schedule
    from shared.sim.people import WalkerSimulation, body_box, body_primitives
    from shared.sim.render import QT128_FITTED_NOISE, NoiseOptions, PersonPose, SensorRenderer
    from shared.sim.scenes import SensorSpec, build_scene

    scene = build_scene(src.scene)
    rng = np.random.default_rng(src.seed)
    base = scene.sensors[src.sensor_index % len(scene.sensors)]
    w, d = scene.room_size_m
    x = float(np.clip(base.position_m[0] + rng.uniform(-1, 1) * src.position_jitter_m, 0.5, w - 0.5))
    y = float(np.clip(base.position_m[1] + rng.uniform(-1, 1) * src.position_jitter_m, 0.5, d - 0.5))
    z = float(np.clip(base.position_m[2] + rng.uniform(-1, 1) * src.height_jitter_m, 1.5, scene.ceiling_m - 0.1))
    if src.height_range_m is not None:
        z = float(min(rng.uniform(*src.height_range_m), scene.ceiling_m - 0.1))
    rot = (float(rng.uniform(*src.roll_range_deg)), float(rng.uniform(*src.tilt_range_deg)),
           float(rng.uniform(-180.0, 180.0)))  # fmt: skip
    sensor = SensorSpec(base.id, (x, y, z), rot)
    schedule = rotation_schedule(Qt128Calibration.load(), 10)
    noise = QT128_FITTED_NOISE if src.fitted_noise else NoiseOptions()
    renderer = SensorRenderer(scene, sensor, schedule, dual=False, noise=noise)
    duration = src.warmup_s + src.n_frames * src.frame_spacing_s + 1.0
    traj = WalkerSimulation(scene, src.n_people, duration, np.random.default_rng(src.seed + 7919)).run()
    frames: list[FrameSample] = []
    for k in range(src.n_frames):
        t_s = src.warmup_s + k * src.frame_spacing_s
        poses: list[PersonPose] = []
        boxes: list[tuple[float, ...]] = []
        pids: list[int] = []
        for p in range(len(traj.ids)):
            present, px, py, yaw, phase, swing = traj.sample(t_s, p)
            if not present:
                continue
            body = traj.bodies[p]
            posed = body_primitives(body, px, py, yaw, phase, swing)
            poses.append(
                PersonPose(
                    p, np.array([px, py]), body.height_m, posed.centres[0], posed.scale_rot[0], posed.reflectivity[0]
                )
            )
            boxes.append(body_box(body, px, py, yaw, phase, swing))
            pids.append(p)
        rendered = renderer.render(poses, rng)
        r = rendered.range_m[-1].astype(np.float64)
        valid = r > 0
        pts_site = renderer.origin + renderer.dirs[valid] * r[valid, None]
        inten = rendered.intensity[-1][valid].astype(np.float32)
        keep = (
            (pts_site[:, 2] >= z_range_m[0])
            & (pts_site[:, 2] < z_range_m[1])
            & (np.abs(pts_site[:, 0] - x) < half_extent_m)
            & (np.abs(pts_site[:, 1] - y) < half_extent_m)
        )
        hits_all = rendered.person_hits(len(traj.ids))
        frames.append(
            FrameSample(
                points=np.column_stack([pts_site[keep], inten[keep]]).astype(np.float32),
                sensor_xy=np.array([x, y]),
                boxes=np.asarray(boxes, dtype=np.float32).reshape(-1, 7),
                hits=np.asarray([hits_all[p] for p in pids], dtype=np.int64),
                person_ids=np.asarray([int(traj.ids[p]) for p in pids], dtype=np.int64),
                source=src.key,
                sensor_z_m=z,
            )
        )
    return frames


def load_or_render(src: SimSource, cache_dir: Path | None) -> list[FrameSample]:
    """The frames of ``src``, from ``cache_dir/<key>.npz`` when present (rendered and saved otherwise)."""
    path = cache_dir / f"{src.key}.npz" if cache_dir is not None else None
    if path is not None and path.is_file():
        return _load_npz(path, src.key)
    frames = render_source(src)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        _save_npz(path, frames)
    return frames


def _save_npz(path: Path, frames: Sequence[FrameSample]) -> None:
    arrays: dict[str, npt.NDArray[np.generic]] = {}
    for i, f in enumerate(frames):
        arrays[f"points_{i}"] = f.points
        arrays[f"sensor_{i}"] = f.sensor_xy
        arrays[f"boxes_{i}"] = f.boxes
        arrays[f"hits_{i}"] = f.hits
        arrays[f"ids_{i}"] = f.person_ids
        arrays[f"sensorz_{i}"] = np.array(f.sensor_z_m)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, n=np.array(len(frames)), **arrays)  # type: ignore[arg-type]
    tmp.replace(path)


def _load_npz(path: Path, source: str) -> list[FrameSample]:
    with np.load(path) as z:
        n = int(z["n"])
        return [
            FrameSample(
                z[f"points_{i}"],
                z[f"sensor_{i}"],
                z[f"boxes_{i}"],
                z[f"hits_{i}"],
                z[f"ids_{i}"],
                source,
                float(z[f"sensorz_{i}"]) if f"sensorz_{i}" in z.files else float("nan"),
            )
            for i in range(n)
        ]


def default_sources(
    seeds: Iterable[int],
    n_frames: int,
    scenes: Sequence[str] = ("office", "lobby", "corridor"),
    domain_randomise: bool = False,
) -> list[SimSource]:
    """One source per (scene, seed): populations and sensors vary with the seed.

    With ``domain_randomise`` each source also draws its sensor height in 1.5-4 m (below the ceiling), its pitch in
    0-30 deg and roll in +-8 deg, and every other source renders with the noise fitted to the real QT128 capture.
    """
    out: list[SimSource] = []
    for seed in seeds:
        for si, scene in enumerate(scenes):
            rng = np.random.default_rng(10_000 + seed * 31 + si)
            base = {"office": 14, "lobby": 30, "corridor": 8}.get(scene, 12)
            n_people = int(rng.integers(max(2, base // 2), base * 2))
            extra: dict[str, object] = {}
            if domain_randomise:
                extra = {"height_range_m": (1.5, 4.0), "tilt_range_deg": (0.0, 30.0), "roll_range_deg": (-8.0, 8.0),
                         "fitted_noise": bool((seed + si) % 2)}  # fmt: skip
            out.append(SimSource(scene=scene, seed=seed * 100 + si, n_people=n_people, n_frames=n_frames,
                                 sensor_index=int(rng.integers(0, 3)), **extra))  # fmt: skip
    return out


# --------------------------------------------------------------------------------------------------------------- #
# Augmentation


class AugmentConfig(BaseModel):
    """Training augmentation (each applied per frame, about the sensor's position)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    rotate: bool = Field(True, description="Rotate the frame about the sensor by a uniform angle.")
    flip_probability: float = Field(0.5, ge=0.0, le=1.0, description="Chance of mirroring the frame (y -> -y).")
    scale_range: tuple[float, float] = Field((0.95, 1.05), description="Uniform scale of all coordinates.")
    dropout_range: tuple[float, float] = Field((0.0, 0.3), description="Fraction of points dropped at random.")
    paste_max: int = Field(4, ge=0, le=32, description="Most people copied in from other frames.")
    paste_min_gap_m: float = Field(0.8, ge=0.0, description="Least BEV distance between a pasted and any person, m.")
    beam_patterns: tuple[str, ...] = Field(
        (),
        description="Other sensors' beam patterns to thin frames to (hdl64, xt32, qt64: BEAM_PATTERNS_DEG)",
    )
    beam_pattern_probability: float = Field(
        0.0, ge=0.0, le=1.0, description="Chance that a frame (with a known sensor height) is thinned to a pattern."
    )
    intensity_scale_range: tuple[float, float] = Field(
        (1.0, 1.0), description="Intensity multiplied by a uniform factor in this range (clipped to 0-255)."
    )
    intensity_shift_range: tuple[float, float] = Field(
        (0.0, 0.0), description="Then shifted by a uniform offset in this range (0-255 scale)."
    )
    clutter_max: int = Field(
        0, ge=0, le=64, description="Most unlabelled distractors (poles, plants, bicycles, furniture) added."
    )

    @field_validator("beam_patterns")
    @classmethod
    def _known_patterns(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        unknown = [v for v in value if v not in BEAM_PATTERNS_DEG]
        if unknown:
            raise ValueError(f"unknown beam patterns {unknown}; valid: {', '.join(sorted(BEAM_PATTERNS_DEG))}")
        return value


@dataclass(frozen=True)
class PersonPatch:
    """A person cut from a frame: points relative to the sensor's position, and its box (same offset)."""

    points: F32
    box: F32
    hits: int


def person_bank(frames: Iterable[FrameSample], min_hits: int = 20, max_size: int = 2000) -> list[PersonPatch]:
    """People with at least ``min_hits`` returns, cut out of ``frames`` (points inside the box, above the floor)."""
    bank: list[PersonPatch] = []
    for f in frames:
        for box, hits in zip(f.boxes, f.hits, strict=True):
            if hits < min_hits or len(bank) >= max_size:
                continue
            inside = _in_box_xy(f.points, box, margin_m=0.05) & (f.points[:, 2] > 0.05)
            pts = f.points[inside].copy()
            pts[:, :2] -= f.sensor_xy.astype(np.float32)
            b = box.copy()
            b[:2] -= f.sensor_xy.astype(np.float32)
            bank.append(PersonPatch(pts, b, int(hits)))
    return bank


def _in_box_xy(points: F32, box: npt.NDArray[np.floating], margin_m: float = 0.0) -> npt.NDArray[np.bool_]:
    c, s = math.cos(float(box[6])), math.sin(float(box[6]))
    dx = points[:, 0] - box[0]
    dy = points[:, 1] - box[1]
    u = dx * c + dy * s
    v = -dx * s + dy * c
    return (np.abs(u) <= box[3] / 2 + margin_m) & (np.abs(v) <= box[4] / 2 + margin_m)


def _rotate_about(xy: npt.NDArray[np.floating], centre: F64, angle: float) -> npt.NDArray[np.float64]:
    c, s = math.cos(angle), math.sin(angle)
    rel = xy - centre
    return np.column_stack([rel[:, 0] * c - rel[:, 1] * s, rel[:, 0] * s + rel[:, 1] * c]) + centre


def augment(
    frame: FrameSample, rng: np.random.Generator, cfg: AugmentConfig, bank: Sequence[PersonPatch] = ()
) -> FrameSample:
    """A randomly transformed copy of ``frame`` (paste first, then rotation, flip, scale and dropout)."""
    pts = frame.points.astype(np.float32, copy=True)
    boxes = frame.boxes.astype(np.float32, copy=True)
    hits = frame.hits.copy()
    ids = frame.person_ids.copy()
    centre = frame.sensor_xy
    if bank and cfg.paste_max > 0:
        for _ in range(int(rng.integers(0, cfg.paste_max + 1))):
            patch = bank[int(rng.integers(len(bank)))]
            ang = float(rng.uniform(-math.pi, math.pi))
            b = patch.box.copy()
            b[:2] = _rotate_about(b[None, :2].astype(np.float64), np.zeros(2), ang)[0] + centre
            b[6] = _wrap(float(b[6]) + ang)
            if len(boxes) and np.min(np.hypot(boxes[:, 0] - b[0], boxes[:, 1] - b[1])) < cfg.paste_min_gap_m:
                continue
            foot = _in_box_xy(pts, b, margin_m=0.1)
            # Only onto free floor: the footprint must hold floor returns and nothing solid above knee height.
            if (foot & (pts[:, 2] > 0.3)).sum() > 3 or (foot & (np.abs(pts[:, 2]) < 0.1)).sum() < 1:
                continue
            pp = patch.points.copy()
            pp[:, :2] = _rotate_about(pp[:, :2].astype(np.float64), np.zeros(2), ang) + centre
            pts = np.concatenate([pts[~(foot & (pts[:, 2] > 0.05))], pp.astype(np.float32)])
            boxes = np.concatenate([boxes, b[None]])
            hits = np.append(hits, patch.hits)
            ids = np.append(ids, -1 - len(ids))
    if cfg.clutter_max > 0:
        pts = add_clutter(pts, boxes, centre, rng, int(rng.integers(0, cfg.clutter_max + 1)))
    if cfg.beam_patterns and math.isfinite(frame.sensor_z_m) and rng.random() < cfg.beam_pattern_probability:
        name = cfg.beam_patterns[int(rng.integers(len(cfg.beam_patterns)))]
        pts = thin_to_beams(pts, centre, frame.sensor_z_m, BEAM_PATTERNS_DEG[name])
    if cfg.rotate:
        ang = float(rng.uniform(-math.pi, math.pi))
        pts[:, :2] = _rotate_about(pts[:, :2].astype(np.float64), centre, ang)
        if len(boxes):
            boxes[:, :2] = _rotate_about(boxes[:, :2].astype(np.float64), centre, ang)
            boxes[:, 6] = _wrap_arr(boxes[:, 6] + ang)
    if rng.random() < cfg.flip_probability:
        pts[:, 1] = 2 * centre[1] - pts[:, 1]
        if len(boxes):
            boxes[:, 1] = 2 * centre[1] - boxes[:, 1]
            boxes[:, 6] = _wrap_arr(-boxes[:, 6])
    scale = float(rng.uniform(*cfg.scale_range))
    if scale != 1.0:
        pts[:, :2] = (pts[:, :2] - centre) * scale + centre
        pts[:, 2] *= scale
        if len(boxes):
            boxes[:, :2] = (boxes[:, :2] - centre) * scale + centre
            boxes[:, 2:6] *= scale
    drop = float(rng.uniform(*cfg.dropout_range))
    if drop > 0:
        pts = pts[rng.random(len(pts)) >= drop]
    gain, shift = float(rng.uniform(*cfg.intensity_scale_range)), float(rng.uniform(*cfg.intensity_shift_range))
    if gain != 1.0 or shift != 0.0:
        pts[:, 3] = np.clip(pts[:, 3] * gain + shift, 0.0, 255.0)
    return replace(frame, points=pts, boxes=boxes, hits=hits, person_ids=ids)


#: Beam elevations (degrees, level frame) of other sensors: Velodyne HDL-64E (KITTI: 32 beams +2 .. -8.33 deg and 32
#: beams -8.83 .. -24.33 deg), Hesai XT32 (-16 .. +15 deg, 1 deg apart), Hesai QT64 (64 beams over -52.1 .. +52.1 deg,
#: evenly spread here).
BEAM_PATTERNS_DEG: dict[str, F64] = {
    "hdl64": np.r_[np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.33, 32)],
    "xt32": np.arange(-16.0, 16.0, 1.0),
    "qt64": np.linspace(-52.1, 52.1, 64),
}
#: Half width of a beam when thinning to a pattern, degrees.
BEAM_HALF_WIDTH_DEG = 0.2


def thin_to_beams(
    points: F32, sensor_xy: F64, sensor_z_m: float, elevations_deg: F64, half_width_deg: float = BEAM_HALF_WIDTH_DEG
) -> F32:
    """Keep the points within ``half_width_deg`` of one of a sensor's beam elevations (seen from the sensor).

    The QT128's channels are about 0.8 deg apart on average: a denser pattern (the HDL-64E's 0.33-0.5 deg) keeps
    every channel inside its field of view, so the thinning mostly cuts the vertical field (what a KITTI car's
    sensor never sees: the floor within 4 m, anything above +2 deg); sparser patterns (XT32, QT64) also thin it.
    """
    if len(points) == 0:
        return points
    horiz = np.hypot(points[:, 0] - sensor_xy[0], points[:, 1] - sensor_xy[1])
    elev = np.degrees(np.arctan2(points[:, 2] - sensor_z_m, horiz))
    beams = np.sort(np.asarray(elevations_deg, dtype=np.float64))
    i = np.clip(np.searchsorted(beams, elev), 1, len(beams) - 1)
    nearest = np.minimum(np.abs(elev - beams[i - 1]), np.abs(elev - beams[i]))
    return points[nearest <= half_width_deg]


def _surface_points(kind: str, rng: np.random.Generator, n: int) -> F64:
    """``(n, 3)`` points on a distractor's surface, its foot at the origin (z up)."""
    if kind == "pole":
        r, h = rng.uniform(0.04, 0.15), rng.uniform(2.0, 4.0)
        a = rng.uniform(0, 2 * np.pi, n)
        return np.column_stack([r * np.cos(a), r * np.sin(a), rng.uniform(0, h, n)])
    if kind == "plant":
        radii = rng.uniform(0.2, 0.5, 3)
        u = rng.normal(size=(n, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        return u * radii * rng.uniform(0.6, 1.0, (n, 1)) + np.array([0.0, 0.0, radii[2] + rng.uniform(0.0, 0.8)])
    if kind == "bicycle":
        half = n // 2
        a = rng.uniform(0, 2 * np.pi, half)
        wheels = np.column_stack([0.33 * np.cos(a) + np.where(rng.random(half) < 0.5, -0.55, 0.55),
                                  rng.normal(0, 0.02, half), 0.33 + 0.33 * np.sin(a)])  # fmt: skip
        t = rng.uniform(0, 1, n - half)
        frame = np.column_stack([-0.55 + 1.1 * t, rng.normal(0, 0.03, n - half), 0.35 + 0.6 * t * (1 - t) * 2])
        return np.concatenate([wheels, frame])
    size = rng.uniform([0.4, 0.4, 0.4], [1.2, 1.2, 1.2])  # furniture: a box
    face = rng.integers(0, 5, n)  # four sides and the top
    q = rng.uniform(-0.5, 0.5, (n, 3)) * size
    q[:, 2] += size[2] / 2
    for ax, sign, f in ((0, -1, 0), (0, 1, 1), (1, -1, 2), (1, 1, 3)):
        q[face == f, ax] = sign * size[ax] / 2
    q[face == 4, 2] = size[2]
    return q


def add_clutter(points: F32, boxes: F32, sensor_xy: F64, rng: np.random.Generator, n: int) -> F32:
    """Add ``n`` unlabelled distractors (poles, plants, bicycles, furniture) on free floor away from people.

    Each stands where the floor has returns and nothing solid rises above 0.3 m, at least 0.6 m from every person's
    box centre; its surface gets fewer points the farther it is (about 2,000 / range^2, 5 .. 400), only on the side
    facing the sensor.
    """
    out = [points]
    floor = points[np.abs(points[:, 2]) < 0.1]
    if n <= 0 or len(floor) == 0:
        return points
    for _ in range(n):
        spot = floor[int(rng.integers(len(floor)))]
        x, y = float(spot[0]), float(spot[1])
        if len(boxes) and np.min(np.hypot(boxes[:, 0] - x, boxes[:, 1] - y)) < 0.6:
            continue
        near = (np.abs(points[:, 0] - x) < 0.3) & (np.abs(points[:, 1] - y) < 0.3) & (points[:, 2] > 0.3)
        if near.sum() > 3:
            continue
        rng_m = max(float(np.hypot(x - sensor_xy[0], y - sensor_xy[1])), 0.5)
        k = int(np.clip(2000.0 / rng_m**2, 5, 400))
        kind = ("pole", "plant", "bicycle", "furniture")[int(rng.integers(4))]
        q = _surface_points(kind, rng, 2 * k)
        ang = float(rng.uniform(-math.pi, math.pi))
        q[:, :2] = _rotate_about(q[:, :2], np.zeros(2), ang) + np.array([x, y])
        to_sensor = np.array([sensor_xy[0] - x, sensor_xy[1] - y]) / rng_m
        facing = (q[:, 0] - x) * to_sensor[0] + (q[:, 1] - y) * to_sensor[1] >= 0.0
        q = q[facing][:k]
        inten = np.full((len(q), 1), rng.uniform(5.0, 120.0))
        out.append(np.column_stack([q, inten]).astype(np.float32))
    return np.concatenate(out)


def _wrap(a: float) -> float:
    a = math.atan2(math.sin(a), math.cos(a))
    return a + 2 * math.pi if a <= -math.pi else a


def _wrap_arr(a: F32) -> F32:
    out = np.arctan2(np.sin(a), np.cos(a))
    return np.where(out <= -np.pi, out + 2 * np.pi, out).astype(np.float32)


def crop(frame: FrameSample, centre_xy: F64, half_m: float) -> tuple[F32, F32]:
    """Points and boxes within ``half_m`` (square) of ``centre_xy`` (boxes by their centre)."""
    pm = (np.abs(frame.points[:, 0] - centre_xy[0]) < half_m) & (np.abs(frame.points[:, 1] - centre_xy[1]) < half_m)
    bm = (np.abs(frame.boxes[:, 0] - centre_xy[0]) < half_m) & (np.abs(frame.boxes[:, 1] - centre_xy[1]) < half_m)
    return frame.points[pm], frame.boxes[bm]
