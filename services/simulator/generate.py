"""Scene generation: walkers, rendering, QT128 packets in one pcap per sensor, ground truth and site config.

Output folder layout (all paths relative to the output folder)::

    site.yaml                  site config: sensors (pcap source, pose, clock: sensor), zones, counting lines
    pcap/<sensor>.pcap         QT128 UDP packets of one sensor (Ethernet/IPv4/UDP to port 2368, ns timestamps)
    ground_truth/scene.json    what was generated: options, sensors, frame count, first stamp, frame period
    ground_truth/people.json   every person: id, height, build, group and group size
    ground_truth/frames.jsonl  one line per frame: stamp_ns, people (id, box, zones, hits per sensor), occupancy
    ground_truth/crossings.jsonl  one line per counting-line crossing: frame, stamp_ns, line, id, direction

Frame ``k`` starts at ``start_ns + k * period``: every sensor's rotation ``k`` starts at block azimuth 0 at that
time, and the ground truth of frame ``k`` is the state of the people at that instant. Boxes follow the Contracts:
``(x, y, z, l, w, h, yaw)`` in the site frame, z the box centre, yaw the walking heading. A crossing is detected
between consecutive frames from the box centres: from the right of ``a -> b`` to its left is ``in``; it counts once
the centre is ``GT_CROSSING_BAND_M`` (0.2 m) past the line on the far side (its frame is that of the last step over
the segment), so a person rocking on a door's threshold crosses once.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, TextIO

import numpy as np
import numpy.typing as npt
import yaml
from pydantic import BaseModel, ConfigDict, Field, field_validator

from services.simulator.pcap_batch import BatchPcapWriter, pcap_global_header
from services.simulator.qt128_encoder import Qt128PacketEncoder
from shared.config import LineConfig, PcapSource, PoseConfig, SensorConfig, SiteConfig, ZoneConfig
from shared.geometry import points_in_polygon
from shared.messages import NAME_PATTERN
from shared.sim.beams import ROUNDS_PER_S, Qt128Calibration, rotation_schedule
from shared.sim.people import (
    BodyArrays,
    Trajectories,
    WalkerOptions,
    WalkerSimulation,
    pose_bodies,
    posed_boxes,
)
from shared.sim.render import NoiseOptions, PersonPose, SensorRenderer
from shared.sim.scenes import SCENES, CountingLine, Scene, build_scene

FloatArray = npt.NDArray[np.float64]

#: Bumped whenever the output for the same options changes (caches of generated scenes key on it).
GENERATOR_VERSION = 5
DEFAULT_START_NS = 1_767_258_000_000_000_000  # 2026-01-01T09:00:00Z
SENSOR_BASE_IP = "192.168.1."
SENSOR_FIRST_HOST = 201
HOST_ADDRESS = ("192.168.1.100", 2368)
SENSOR_SOURCE_PORT = 10000
#: People within this fraction of a rotation of its seam are posed twice (channel offsets: up to 10 deg, + body).
_SEAM_FRACTION = 0.06


class SimulationOptions(BaseModel):
    """What to generate."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    scene: str = Field("office", description=f"Scene name: one of {sorted(SCENES)}")
    people: int = Field(20, ge=0, le=500, description="Number of people kept in the scene")
    duration_s: float = Field(60.0, gt=0.0, le=3600.0, description="Length of the recording, seconds")
    seed: int = Field(0, ge=0, description="Random seed: the same seed gives byte-identical output")
    rotation_hz: Literal[5, 10, 20] = Field(10, description="Sensor rotation rate = frame rate, Hz")
    dual: bool = Field(False, description="Dual-return packets (last + strongest) instead of single (strongest)")
    start_ns: int = Field(DEFAULT_START_NS, ge=0, description="Time of the first frame, ns since the Unix epoch")
    sweep_motion: bool = Field(
        True, description="Pose each person at the moment the beams sweep past it (not at the frame start)"
    )
    firetime_correction: bool = Field(
        True, description="Beam azimuths include the per-channel firing delay (as the decoder assumes by default)"
    )
    site: str | None = Field(
        None, pattern=NAME_PATTERN, description="Site id in the generated config; the scene name if unset"
    )
    noise: NoiseOptions = Field(default_factory=NoiseOptions, description="Measurement effects")
    walkers: WalkerOptions = Field(default_factory=WalkerOptions, description="Walker behaviour")
    noise_chunk_frames: int = Field(
        50,
        ge=1,
        le=100_000,
        description="Frames per seeded noise stream of a sensor; the unit of work shared among processes "
        "(the output depends on it, never on the number of processes)",
    )

    @field_validator("scene")
    @classmethod
    def _known_scene(cls, value: str) -> str:
        if value not in SCENES:
            raise ValueError(f"unknown scene {value!r}; valid: {sorted(SCENES)}")
        return value


@dataclass
class GenerationReport:
    """Figures of one generation run."""

    out_dir: Path
    n_frames: int
    n_sensors: int
    n_persons: int
    n_crossings: int
    wall_s: float
    walkers_s: float
    render_s: float

    @property
    def frames_per_s(self) -> float:
        """Scene frames (all sensors) generated per wall-clock second, walker simulation included."""
        return self.n_frames / self.wall_s if self.wall_s > 0 else float("inf")


def site_config(scene: Scene, site_id: str, pcap_paths: dict[str, str]) -> SiteConfig:
    """The site config of a generated scene (pcap paths relative to the config's folder)."""
    sensors = [
        SensorConfig(
            id=s.id,
            model="qt128",
            source=PcapSource(path=Path(pcap_paths[s.id]), udp_port=HOST_ADDRESS[1]),
            pose=PoseConfig(position_m=s.position_m, rotation_deg=s.rotation_deg),
            clock="sensor",
        )
        for s in scene.sensors
    ]
    zones = [ZoneConfig(id=z.id, polygon=list(z.polygon), limit=z.limit) for z in scene.zones]
    lines = [LineConfig(id=ln.id, a=ln.a, b=ln.b) for ln in scene.lines]
    return SiteConfig(site=site_id, sensors=sensors, zones=zones, lines=lines)


def line_side(line: CountingLine, xy: FloatArray) -> FloatArray:
    """Signed side of points relative to ``a -> b``: > 0 left, < 0 right."""
    a, b = np.asarray(line.a), np.asarray(line.b)
    d = b - a
    rel = np.asarray(xy, dtype=np.float64).reshape(-1, 2) - a
    return np.asarray(d[0] * rel[:, 1] - d[1] * rel[:, 0])


def crossing_direction(line: CountingLine, p0: FloatArray, p1: FloatArray) -> str | None:
    """``in``/``out`` when the step ``p0 -> p1`` crosses the line segment, else None."""
    s0, s1 = float(line_side(line, p0)[0]), float(line_side(line, p1)[0])
    if (s0 < 0.0) == (s1 < 0.0):
        return None
    a, b = np.asarray(line.a), np.asarray(line.b)
    # Where the step meets the line's supporting line, as a fraction along a -> b.
    w = s0 / (s0 - s1)
    hit = np.asarray(p0) + w * (np.asarray(p1) - np.asarray(p0))
    d = b - a
    u = float(np.dot(hit - a, d) / np.dot(d, d))
    if not 0.0 <= u <= 1.0:
        return None
    return "in" if s0 < 0.0 else "out"


#: Ground truth: a person's centre must get this far past a counting line (metres) for the crossing to count, so that
#: someone rocking on the threshold while waiting in a door crosses once, not at every step over the line.
GT_CROSSING_BAND_M = 0.2


@dataclass
class _LineState:
    side: int = 0  # side the person last stood on, at least the band away: +1 left, -1 right, 0 not yet
    pending: tuple[int, int, str] | None = None  # (frame, stamp_ns, direction) of the last step over the segment


def crossing_update(
    state: _LineState, line: CountingLine, p0: FloatArray, p1: FloatArray, frame: int, stamp_ns: int
) -> tuple[int, int, str] | None:
    """One step of a person against a line; returns ``(frame, stamp_ns, direction)`` of a completed crossing.

    A crossing is the person's last step over the segment before reaching ``GT_CROSSING_BAND_M`` past the line on the
    side opposite the one it came from (the frame of that step is the crossing's frame).
    """
    direction = crossing_direction(line, p0, p1)
    if direction is not None:
        state.pending = (frame, stamp_ns, direction)
    length = float(np.hypot(line.b[0] - line.a[0], line.b[1] - line.a[1]))
    d_m = float(line_side(line, p1)[0]) / max(length, 1e-12)
    if abs(d_m) < GT_CROSSING_BAND_M:
        return None
    side = 1 if d_m > 0 else -1
    done = None
    pending = state.pending
    if state.side not in (0, side) and pending is not None and pending[2] == ("in" if side > 0 else "out"):
        done = pending
    state.side = side
    state.pending = None
    return done


def _box_json(box: npt.NDArray[np.float64]) -> list[float]:
    """A box rounded for JSON: 0.1 mm, yaw to 1e-6 rad kept inside (-pi, pi]."""
    yaw = min(max(round(float(box[6]), 6), -3.141592), 3.141592)
    return [*(round(float(v), 4) for v in box[:6]), yaw]


class _Progress:
    """A one-line progress bar on a terminal, a few plain lines otherwise."""

    def __init__(self, total: int, stream: TextIO | None, label: str) -> None:
        self.total = max(total, 1)
        self.stream = stream
        self.label = label
        self.t0 = time.perf_counter()
        self.tty = bool(stream is not None and stream.isatty())
        self._last_decile = -1

    def update(self, done: int) -> None:
        if self.stream is None:
            return
        elapsed = time.perf_counter() - self.t0
        fps = done / elapsed if elapsed > 0 else 0.0
        frac = done / self.total
        if self.tty:
            bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
            self.stream.write(f"\r{self.label} [{bar}] {done}/{self.total} frames {fps:6.1f} fps")
            if done >= self.total:
                self.stream.write("\n")
            self.stream.flush()
        else:
            decile = int(10 * frac)
            if decile > self._last_decile:
                self._last_decile = decile
                self.stream.write(f"{self.label}: {done}/{self.total} frames, {fps:.1f} fps\n")
                self.stream.flush()


@dataclass(frozen=True)
class _SensorJob:
    """Frames ``first_frame .. first_frame + n_frames - 1`` of one sensor, written to one piece of its pcap."""

    options: SimulationOptions
    sensor_index: int
    traj: Trajectories
    part_path: Path
    first_frame: int
    n_frames: int
    slot: int


# Set in each worker process by the pool initializer: a shared array of frames done, one slot per job.
_WORKER_PROGRESS: Any = None


def _init_worker(progress: Any) -> None:
    global _WORKER_PROGRESS
    _WORKER_PROGRESS = progress


def _chunk_rng(seed: int, sensor_index: int, chunk: int) -> np.random.Generator:
    """The noise stream of one sensor for frames ``chunk * noise_chunk_frames ...``."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(1 + sensor_index, chunk)))


def packets_per_rotation(rotation_hz: int, dual: bool) -> int:
    """Packets of one rotation: one firing round per packet in dual mode, two in single mode."""
    rounds = ROUNDS_PER_S // rotation_hz
    return rounds if dual else rounds // 2


def _render_sensor(job: _SensorJob, progress: Any = None) -> npt.NDArray[np.int64]:
    """Render the job's rotations into its pcap piece; returns the returns per person, (n_frames, P)."""
    progress = progress if progress is not None else _WORKER_PROGRESS
    options, traj = job.options, job.traj
    scene = build_scene(options.scene)
    sensor = scene.sensors[job.sensor_index]
    schedule = rotation_schedule(Qt128Calibration.load(), options.rotation_hz, options.firetime_correction)
    renderer = SensorRenderer(scene, sensor, schedule, options.dual, options.noise)
    before = job.first_frame * packets_per_rotation(options.rotation_hz, options.dual)
    encoder = Qt128PacketEncoder(options.dual, options.rotation_hz, first_sequence=before)
    period_ns = schedule.period_ns
    period_s = period_ns / 1e9
    n_persons = len(traj.ids)
    bodies = BodyArrays.of(traj.bodies)
    everyone = np.arange(n_persons)
    hits = np.zeros((job.n_frames, n_persons), dtype=np.int64)
    src = (f"{SENSOR_BASE_IP}{SENSOR_FIRST_HOST + job.sensor_index}", SENSOR_SOURCE_PORT)
    chunk = options.noise_chunk_frames
    rng = _chunk_rng(options.seed, job.sensor_index, job.first_frame // chunk)
    with BatchPcapWriter(job.part_path, header=False, records_before=before) as writer:
        for i in range(job.n_frames):
            k = job.first_frame + i
            if k % chunk == 0:
                rng = _chunk_rng(options.seed, job.sensor_index, k // chunk)
            t_k = k * period_s
            now = traj.sample_many(t_k, everyone)
            present = everyone[now[0]]
            state = [a[present] for a in now[1:]]
            body_now = bodies.take(present)
            who = present
            rays: list[Literal["early", "late"] | None] = [None] * len(present)
            if options.sweep_motion and len(present):
                frac = renderer.azimuth_fractions(state[0], state[1], body_now.height_m)
                swept = traj.sample_many(t_k + frac * period_s, present)
                at_start = state
                state = [np.where(swept[0], a, b) for a, b in zip(swept[1:], state, strict=True)]
                # At the rotation's seam a person is hit by rays fired at its start and at its end (channel
                # azimuth offsets): posed at the start for the first, a period later for the others.
                seam = (frac < _SEAM_FRACTION) | (frac > 1.0 - _SEAM_FRACTION)
                if seam.any():
                    late = traj.sample_many(t_k + period_s, present[seam])
                    late_state = [np.where(late[0], a, b[seam]) for a, b in zip(late[1:], at_start, strict=True)]
                    keep = ~seam
                    state = [
                        np.concatenate([a[keep], b[seam], c])
                        for a, b, c in zip(state, at_start, late_state, strict=True)
                    ]
                    who = np.concatenate([present[keep], present[seam], present[seam]])
                    n_seam = int(seam.sum())
                    early: list[Literal["early", "late"] | None] = ["early"] * n_seam
                    late_rays: list[Literal["early", "late"] | None] = ["late"] * n_seam
                    rays = [None] * int(keep.sum()) + early + late_rays
                    body_now = bodies.take(who)
            posed = pose_bodies(body_now, *state)
            poses = [
                PersonPose(
                    int(p),
                    np.array([state[0][n], state[1][n]]),
                    float(body_now.height_m[n]),
                    posed.centres[n],
                    posed.scale_rot[n],
                    posed.reflectivity[n],
                    rays[n],
                )
                for n, p in enumerate(who)
            ]
            rendered = renderer.render(poses, rng)
            hits[i] = rendered.person_hits(n_persons)
            stamp_ns = options.start_ns + k * period_ns
            packets, times_ns = encoder.encode_rotation(schedule, rendered.range_m, rendered.intensity, stamp_ns)
            writer.write_batch(packets, times_ns, src=src, dst=HOST_ADDRESS)
            if progress is not None:
                progress[job.slot] = i + 1
    return hits


class _Ticks:
    """Frames done per job, in-process; updates the progress bar."""

    def __init__(self, n: int, n_sensors: int, bar: _Progress) -> None:
        self.done = [0] * n
        self.n_sensors = max(n_sensors, 1)
        self.bar = bar

    def __setitem__(self, index: int, value: int) -> None:
        self.done[index] = value
        self.bar.update(sum(self.done) // self.n_sensors)


def _split_jobs(
    options: SimulationOptions, traj: Trajectories, pcaps: list[Path], n_frames: int, workers: int
) -> list[_SensorJob]:
    """Cut every sensor's frames into pieces (whole noise chunks) so that ``workers`` processes share the work."""
    n_sensors = len(pcaps)
    pieces = 1 if workers <= 1 else workers // math.gcd(workers, n_sensors)
    chunk = options.noise_chunk_frames
    n_chunks = -(-n_frames // chunk)
    pieces = max(1, min(pieces, n_chunks))
    jobs: list[_SensorJob] = []
    for j, pcap in enumerate(pcaps):
        bounds = [round(n_chunks * q / pieces) * chunk for q in range(pieces + 1)]
        for q in range(pieces):
            first, last = bounds[q], min(bounds[q + 1], n_frames)
            if last > first:
                part = pcap.with_name(f"{pcap.name}.part{q:03d}")
                jobs.append(_SensorJob(options, j, traj, part, first, last - first, len(jobs)))
    return jobs


def _render_all(jobs: list[_SensorJob], n_sensors: int, workers: int, bar: _Progress) -> list[npt.NDArray[np.int64]]:
    """Run the jobs, in parallel processes when ``workers`` > 1; returns each job's hits."""
    if workers <= 1 or len(jobs) <= 1:
        ticks = _Ticks(len(jobs), n_sensors, bar)
        return [_render_sensor(job, ticks) for job in jobs]
    ctx = mp.get_context("spawn")
    shared = ctx.Array("i", len(jobs))
    with ProcessPoolExecutor(
        max_workers=min(workers, len(jobs)), mp_context=ctx, initializer=_init_worker, initargs=(shared,)
    ) as pool:
        futures = [pool.submit(_render_sensor, job) for job in jobs]
        while not all(f.done() for f in futures):
            time.sleep(0.2)
            bar.update(sum(shared[:]) // max(n_sensors, 1))
        results = [f.result() for f in futures]
    bar.update(bar.total)
    return results


def _join_pieces(pcap: Path, parts: list[Path]) -> None:
    """Write ``pcap`` from its pieces (records only) behind one global header, and remove the pieces."""
    with pcap.open("wb") as out:
        out.write(pcap_global_header())
        for part in parts:
            with part.open("rb") as src:
                shutil.copyfileobj(src, out, 1 << 22)
            part.unlink()


def default_workers(n_sensors: int) -> int:
    """One process per core (at most two per sensor)."""
    return max(1, min(2 * n_sensors, os.cpu_count() or 1))


def generate(
    options: SimulationOptions,
    out_dir: Path,
    progress: TextIO | None = sys.stderr,
    workers: int | None = None,
) -> GenerationReport:
    """Generate a scene into ``out_dir`` (created; existing generated files are overwritten).

    The output does not depend on ``workers``: each sensor draws its noise from seeded streams of
    ``options.noise_chunk_frames`` frames, which the workers share out.

    Args:
        options: what to generate.
        out_dir: output folder (see the module docstring for its layout).
        progress: stream for the progress bar, None for silence.
        workers: processes rendering in parallel; one per core (at most two per sensor) if None.
    """
    t_start = time.perf_counter()
    scene = build_scene(options.scene)
    site_id = options.site or scene.name
    out_dir = Path(out_dir)
    (out_dir / "pcap").mkdir(parents=True, exist_ok=True)
    (out_dir / "ground_truth").mkdir(parents=True, exist_ok=True)

    walker_rng = np.random.default_rng(np.random.SeedSequence(options.seed, spawn_key=(0,)))
    traj = WalkerSimulation(scene, options.people, options.duration_s + 1.0, walker_rng, options.walkers).run()
    t_walkers = time.perf_counter() - t_start

    pcap_paths = {s.id: f"pcap/{s.id}.pcap" for s in scene.sensors}
    site = site_config(scene, site_id, pcap_paths)
    period_ns = 1_000_000_000 // options.rotation_hz
    period_s = period_ns / 1e9
    n_frames = max(1, round(options.duration_s * options.rotation_hz))
    n_workers = default_workers(len(scene.sensors)) if workers is None else workers
    pcaps = [out_dir / pcap_paths[s.id] for s in scene.sensors]
    jobs = _split_jobs(options, traj, pcaps, n_frames, n_workers)
    bar = _Progress(n_frames, progress, f"simulate {scene.name}")
    t_render0 = time.perf_counter()
    try:
        job_hits = _render_all(jobs, len(scene.sensors), n_workers, bar)
    except BaseException:
        # Interrupted or failed: leave no pieces behind (the pcaps themselves are written only at the end).
        for job in jobs:
            job.part_path.unlink(missing_ok=True)
        raise
    hits = [np.zeros((n_frames, len(traj.ids)), dtype=np.int64) for _ in scene.sensors]
    for job, h in zip(jobs, job_hits, strict=True):
        hits[job.sensor_index][job.first_frame : job.first_frame + job.n_frames] = h
    for j, pcap in enumerate(pcaps):
        _join_pieces(pcap, [job.part_path for job in jobs if job.sensor_index == j])
    t_render = time.perf_counter() - t_render0

    n_persons = len(traj.ids)
    body_arrays = BodyArrays.of(traj.bodies)
    everyone = np.arange(n_persons)
    prev_centre: dict[int, FloatArray] = {}
    line_states: dict[tuple[int, str], _LineState] = {}
    n_crossings = 0
    with (
        (out_dir / "ground_truth" / "frames.jsonl").open("w", encoding="utf-8") as frames_fh,
        (out_dir / "ground_truth" / "crossings.jsonl").open("w", encoding="utf-8") as crossings_fh,
    ):
        for k in range(n_frames):
            t_k = k * period_s
            stamp_ns = options.start_ns + k * period_ns
            now = traj.sample_many(t_k, everyone)
            present = everyone[now[0]]
            state = [a[present] for a in now[1:]]
            if len(present):
                boxes = posed_boxes(pose_bodies(body_arrays.take(present), *state), state[2])
            else:
                boxes = np.zeros((0, 7))
            zone_members: dict[str, set[int]] = {}
            for zone in scene.zones:
                inside = points_in_polygon(boxes[:, :2], np.asarray(zone.polygon))
                zone_members[zone.id] = {int(traj.ids[present[i]]) for i in np.flatnonzero(inside)}
            step = min(round(t_k / traj.dt_s), traj.n_steps - 1)
            records = []
            centres: dict[int, FloatArray] = {}
            for i, p in enumerate(present):
                pid = int(traj.ids[p])
                centres[int(p)] = boxes[i, :2].copy()
                records.append(
                    {
                        "id": pid,
                        "box": _box_json(boxes[i]),
                        "zones": [z for z, ids in zone_members.items() if pid in ids],
                        "hits": {s.id: int(hits[j][k, p]) for j, s in enumerate(scene.sensors)},
                        "standing": bool(traj.standing[step, p]),
                    }
                )
            frame = {
                "frame": k,
                "stamp_ns": stamp_ns,
                "people": records,
                "occupancy": {z: len(ids) for z, ids in zone_members.items()},
            }
            frames_fh.write(json.dumps(frame, separators=(",", ":")) + "\n")
            for p, c in centres.items():
                before = prev_centre.get(p)
                if before is None:
                    continue
                for line in scene.lines:
                    st = line_states.setdefault((p, line.id), _LineState())
                    done = crossing_update(st, line, before, c, k, stamp_ns)
                    if done is not None:
                        n_crossings += 1
                        event = {
                            "frame": done[0],
                            "stamp_ns": done[1],
                            "line": line.id,
                            "id": int(traj.ids[p]),
                            "direction": done[2],
                        }
                        crossings_fh.write(json.dumps(event, separators=(",", ":")) + "\n")
            line_states = {key: v for key, v in line_states.items() if key[0] in centres}
            prev_centre = centres

    with (out_dir / "site.yaml").open("w", encoding="utf-8") as fh:
        yaml.safe_dump(site.model_dump(mode="json"), fh, sort_keys=False)
    people_meta = [
        {
            "id": int(traj.ids[p]),
            "height_m": round(b.height_m, 4),
            "build": round(b.build, 4),
            "speed_mps": round(b.speed_mps, 4),
            "group": int(traj.group[p]),
            "group_size": int(traj.group_size[p]),
        }
        for p, b in enumerate(traj.bodies)
    ]
    (out_dir / "ground_truth" / "people.json").write_text(json.dumps(people_meta, indent=1), encoding="utf-8")
    meta = {
        "generator_version": GENERATOR_VERSION,
        "options": options.model_dump(mode="json"),
        "site": site_id,
        "sensors": [s.id for s in scene.sensors],
        "lines": [ln.id for ln in scene.lines],
        "zones": [z.id for z in scene.zones],
        "pcaps": pcap_paths,
        "n_frames": n_frames,
        "rotation_hz": options.rotation_hz,
        "first_stamp_ns": options.start_ns,
        "period_ns": period_ns,
        "n_persons": n_persons,
        "n_crossings": n_crossings,
        "box_convention": "x y z l w h yaw; site frame; z = box centre; yaw = heading, rad in (-pi, pi]",
    }
    (out_dir / "ground_truth" / "scene.json").write_text(json.dumps(meta, indent=1), encoding="utf-8")
    return GenerationReport(
        out_dir=out_dir,
        n_frames=n_frames,
        n_sensors=len(scene.sensors),
        n_persons=n_persons,
        n_crossings=n_crossings,
        wall_s=time.perf_counter() - t_start,
        walkers_s=t_walkers,
        render_s=t_render,
    )
