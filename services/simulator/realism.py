"""How real the simulated QT128 looks: one real rotation against a generated room seen from the same pose.

Both scans go through the same decoder (every fired slot, both echoes, no range limits or dual-return filter), so
the figures compare the sensor models, not two code paths:

* **per-channel return fraction**: the share of a channel's fired slots with a (strongest) return;
* **missing returns**: the share of all fired slots without one;
* **range noise on fitted planes**: the largest planes of the scan (RANSAC, 3 cm inlier band, then a least-squares
  refit) and the robust spread (1.4826 x median absolute deviation) of their points' distances to the plane
  measured along each beam (the plane distance over the cosine of the incidence, for beams within 60 deg of the
  normal): the range noise itself, whatever the incidence;
* **intensity distribution**: percentiles of the strongest echoes' reflectivity (0-255), and its robust spread on
  each fitted plane (a uniform surface: what the reflectivity noise alone gives in the simulator);
* **dual-return separation**: the share of slots whose last and strongest echoes are more than 0.1 m apart (the
  decoder's near-duplicate threshold), and the percentiles of that separation.

The generated room (:func:`fit_room`) is an empty box fitted to the real scan: the lowest large level plane below
the sensor (the floor, or the desk it stands on) gives the sensor's height and tilt, the highest one above it the
ceiling, the largest wall its heading, and robust extents of the levelled points the walls' positions; its
floor, wall and ceiling reflectivities are the medians measured on the real planes. A real room has furniture,
openings and glass, so geometry differences remain: the return fractions of beams towards those differ for reasons
no noise model can fix, and the report says which figures a noise model can explain.

Pure numpy; no Zenoh.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from services.simulator.qt128_encoder import Qt128PacketEncoder
from shared.geometry import rotation_to_rpy_rad
from shared.hesai.decoder import DecodedBatch, DecoderConfig, HesaiDecoder, ReturnKind
from shared.hesai.pcap import PcapReader
from shared.sim.beams import SEQ1_CHANNELS, SEQ2_CHANNELS, Qt128Calibration, rotation_schedule
from shared.sim.render import NoiseOptions, SensorRenderer
from shared.sim.scenes import Scene, SensorSpec

F64 = npt.NDArray[np.float64]

N_CHANNELS = 128
#: Echoes further apart than this are two returns (the decoder's dual-return near-duplicate threshold), metres.
DUAL_SEPARATION_M = 0.1
#: Inlier band of the plane fit, metres.
PLANE_BAND_M = 0.03
#: Points a plane needs to count.
MIN_PLANE_POINTS = 2000


@dataclass
class ScanSlots:
    """The fired slots of one rotation (S slots).

    Attributes:
        channel: (S,) 0-based channel.
        azimuth_deg: (S,) corrected azimuth of the slot, degrees.
        strongest_m, last_m: (S,) range of each echo, 0 = none.
        strongest_i, last_i: (S,) reflectivity of each echo (0-255).
        strongest_xyz: (S, 3) point of the strongest echo in the sensor frame (x forward, y left, z up).
    """

    channel: npt.NDArray[np.int64]
    azimuth_deg: F64
    strongest_m: F64
    last_m: F64
    strongest_i: F64
    last_i: F64
    strongest_xyz: F64


def _decoder() -> HesaiDecoder:
    return HesaiDecoder(DecoderConfig(emit_zero_slots=True, dual_return_filter=False, sensor_range_limits=False))


def slots_of(batch: DecodedBatch) -> ScanSlots:
    """The fired slots of a decoded dual-return batch (slots of channels a round does not fire are left out).

    A packet's firing sequence is told by its returns: channels 1-32 fire only in sequence 2 and 33-64 only in
    sequence 1; each azimuth-term row of the batch (one per sequence) takes the majority of its packets.
    """
    n_pk = batch.packets.count
    if n_pk == 0:
        raise ValueError("no packets decoded")
    per = batch.n_points // n_pk
    if per != 2 * N_CHANNELS:
        raise ValueError(f"expected dual-return QT128 packets ({2 * N_CHANNELS} slots each), got {per}")
    rng_m = np.linalg.norm(batch.xyz.astype(np.float64), axis=1)
    key = batch.packet.astype(np.int64) * N_CHANNELS + batch.ring.astype(np.int64)
    last = batch.return_id == ReturnKind.LAST
    strong = batch.return_id == ReturnKind.STRONGEST
    s_r = np.zeros(n_pk * N_CHANNELS)
    l_r = np.zeros(n_pk * N_CHANNELS)
    s_i = np.zeros(n_pk * N_CHANNELS)
    l_i = np.zeros(n_pk * N_CHANNELS)
    xyz = np.zeros((n_pk * N_CHANNELS, 3))
    s_r[key[strong]] = rng_m[strong]
    s_i[key[strong]] = batch.intensity[strong]
    xyz[key[strong]] = batch.xyz[strong]
    l_r[key[last]] = rng_m[last]
    l_i[key[last]] = batch.intensity[last]
    has = (s_r > 0).reshape(n_pk, N_CHANNELS)
    seq2_votes = has[:, :32].sum(axis=1) > has[:, 32:64].sum(axis=1)
    terms = batch.term_index[:, 0]
    seq2 = np.zeros(n_pk, dtype=bool)
    for t in np.unique(terms):
        seq2[terms == t] = seq2_votes[terms == t].mean() > 0.5
    fired = np.zeros((n_pk, N_CHANNELS), dtype=bool)
    fired[np.ix_(~seq2, SEQ1_CHANNELS)] = True
    fired[np.ix_(seq2, SEQ2_CHANNELS)] = True
    keep = fired.reshape(-1)
    az = batch.firing_azimuth(np.arange(n_pk)).reshape(-1)
    ch = np.tile(np.arange(N_CHANNELS), n_pk)
    return ScanSlots(ch[keep], az[keep], s_r[keep], l_r[keep], s_i[keep], l_i[keep], xyz[keep])


def real_scan(pcap: Path) -> ScanSlots:
    """One full rotation of a dual-return QT128 capture: the packets between its first two azimuth wraps.

    Raises:
        ValueError: the capture holds no full rotation of dual-return QT128 packets.
    """
    payloads = [rec.payload for rec in PcapReader(pcap)]
    batch = _decoder().decode(payloads)
    if batch.packets.count == 0:
        drops = ", ".join(f"{k} {v}" for k, v in sorted(batch.drops.items())) or "none"
        raise ValueError(f"{pcap}: no QT128 packets ({len(payloads)} datagrams; dropped: {drops})")
    az = batch.group_azimuth_deg[:, 0]
    wraps = np.flatnonzero(np.diff(az) < -180.0) + 1
    if len(wraps) < 2:
        raise ValueError(f"{pcap}: no full rotation (azimuth wraps at packets {wraps.tolist()})")
    sub = _decoder().decode(payloads[int(wraps[0]) : int(wraps[1])])
    return slots_of(sub)


# ------------------------------------------------------------------------------------------------ planes


@dataclass(frozen=True)
class Plane:
    """A fitted plane ``normal . p = offset`` (unit normal) and the indices of its points."""

    normal: F64
    offset: float
    inliers: npt.NDArray[np.int64]


def _refit(points: F64) -> tuple[F64, float]:
    c = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - c, full_matrices=False)
    n = vt[2] / np.linalg.norm(vt[2])
    return n, float(n @ c)


def fit_planes(
    xyz: F64,
    max_planes: int = 6,
    band_m: float = PLANE_BAND_M,
    iterations: int = 300,
    min_points: int = MIN_PLANE_POINTS,
    seed: int = 0,
) -> list[Plane]:
    """The largest planes of a point cloud, one after the other (RANSAC, then a least-squares refit on the band)."""
    rng = np.random.default_rng(seed)
    pts = np.asarray(xyz, dtype=np.float64)
    left = np.arange(len(pts))
    planes: list[Plane] = []
    while len(planes) < max_planes and len(left) >= min_points:
        p = pts[left]
        best_n, best_d, best_count = None, 0.0, 0
        sample_from = p if len(p) <= 20000 else p[rng.choice(len(p), 20000, replace=False)]
        for _ in range(iterations):
            a, b, c = p[rng.choice(len(p), 3, replace=False)]
            n = np.cross(b - a, c - a)
            norm = np.linalg.norm(n)
            if norm < 1e-9:
                continue
            n /= norm
            count = int(np.count_nonzero(np.abs(sample_from @ n - n @ a) < band_m))
            if count > best_count:
                best_n, best_d, best_count = n, float(n @ a), count
        if best_n is None:
            break
        inl = np.flatnonzero(np.abs(p @ best_n - best_d) < band_m)
        if len(inl) < min_points:
            break
        n, d = _refit(p[inl])
        inl = np.flatnonzero(np.abs(p @ n - d) < band_m)
        planes.append(Plane(n, d, left[inl]))
        left = np.delete(left, inl)
    return planes


def robust_sigma(x: npt.ArrayLike) -> float:
    """1.4826 x the median absolute deviation (the standard deviation for Gaussian data)."""
    a = np.asarray(x, dtype=np.float64)
    if a.size == 0:
        return float("nan")
    return float(1.4826 * np.median(np.abs(a - np.median(a))))


# ------------------------------------------------------------------------------------------------ the room


@dataclass(frozen=True)
class RoomFit:
    """An empty box room fitted to a real scan, and the sensor's pose in it.

    Attributes:
        size_m: (x, y, z) interior size.
        sensor_position_m, sensor_rotation_deg: the sensor's pose in the room (room spans [0, size]).
        floor_reflectivity, wall_reflectivity, ceiling_reflectivity: medians of the real planes, 0-255 scale.
    """

    size_m: tuple[float, float, float]
    sensor_position_m: tuple[float, float, float]
    sensor_rotation_deg: tuple[float, float, float]
    floor_reflectivity: int
    wall_reflectivity: int
    ceiling_reflectivity: int

    def scene(self) -> Scene:
        """The room as a scene with one sensor (no furniture, doors or people)."""
        sx, sy, sz = self.size_m
        return Scene(
            name="fitted_room",
            room_size_m=(sx, sy),
            ceiling_m=sz,
            bounds_lo=(0.0, 0.0, 0.0),
            bounds_hi=(sx, sy, sz),
            sensors=[SensorSpec("real_pose", self.sensor_position_m, self.sensor_rotation_deg)],
            floor_reflectivity=self.floor_reflectivity,
            wall_reflectivity=self.wall_reflectivity,
            ceiling_reflectivity=self.ceiling_reflectivity,
        )


def _rotation_between(a: F64, b: F64) -> F64:
    """The rotation taking unit vector ``a`` to unit vector ``b``."""
    v = np.cross(a, b)
    c = float(a @ b)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.asarray(np.eye(3) + vx + vx @ vx * (1.0 / (1.0 + c)))


def fit_room(slots: ScanSlots, planes: list[Plane] | None = None) -> RoomFit:
    """Fit an empty box room and the sensor's pose to a real scan (see the module docstring).

    Raises:
        ValueError: no floor plane (a large plane facing up, below the sensor) in the scan.
    """
    ok = slots.strongest_m > 0
    xyz = slots.strongest_xyz[ok]
    inten = slots.strongest_i[ok]
    planes = fit_planes(xyz) if planes is None else planes
    floors = [p for p in planes if abs(p.normal[2]) > 0.9 and p.offset * np.sign(p.normal[2]) < -0.05]
    if not floors:
        raise ValueError("no floor plane found in the scan")
    floor = max(floors, key=lambda p: len(p.inliers))
    up = floor.normal * np.sign(floor.normal[2])
    height = abs(floor.offset)
    level = _rotation_between(up, np.array([0.0, 0.0, 1.0]))
    walls = [p for p in planes if abs(p.normal[2]) < 0.3]
    yaw = 0.0
    if walls:
        n = level @ max(walls, key=lambda p: len(p.inliers)).normal
        yaw = float(np.arctan2(n[1], n[0]))
    cz, sz_ = np.cos(-yaw), np.sin(-yaw)
    rz = np.array([[cz, -sz_, 0.0], [sz_, cz, 0.0], [0.0, 0.0, 1.0]])
    rot = rz @ level  # sensor frame -> levelled, wall-aligned frame
    q = xyz @ rot.T
    z_floor = -height
    band = (q[:, 2] > z_floor + 0.3) & (q[:, 2] < np.percentile(q[:, 2], 99) - 0.3)
    lo = np.percentile(q[band, :2], 1.0, axis=0) if band.sum() > 100 else q[:, :2].min(axis=0)
    hi = np.percentile(q[band, :2], 99.0, axis=0) if band.sum() > 100 else q[:, :2].max(axis=0)
    ceilings = [p for p in planes if abs(p.normal[2]) > 0.9 and p.offset * np.sign(p.normal[2]) > 0.3]
    top = float(np.percentile(q[:, 2], 99.5))
    if ceilings:
        c = max(ceilings, key=lambda p: abs(p.offset))  # the highest: lower ones are shelves or desks
        top = abs(c.offset)
    roll, pitch, yaw_s = rotation_to_rpy_rad(rot)

    def med(p: Plane | None, default: int) -> int:
        if p is None:
            return default
        return int(np.clip(np.median(inten[p.inliers]), 1, 255))

    return RoomFit(
        size_m=(float(hi[0] - lo[0]), float(hi[1] - lo[1]), float(top - z_floor)),
        sensor_position_m=(float(-lo[0]), float(-lo[1]), float(height)),
        sensor_rotation_deg=(float(np.degrees(roll)), float(np.degrees(pitch)), float(np.degrees(yaw_s))),
        floor_reflectivity=med(floor, 25),
        wall_reflectivity=med(max(walls, key=lambda p: len(p.inliers)) if walls else None, 55),
        ceiling_reflectivity=med(max(ceilings, key=lambda p: abs(p.offset)) if ceilings else None, 70),
    )


def simulated_scan(room: RoomFit, noise: NoiseOptions, seed: int = 0, rotation_hz: int = 10) -> ScanSlots:
    """One dual-return rotation of the fitted room from the fitted pose, encoded as QT128 packets and decoded."""
    scene = room.scene()
    schedule = rotation_schedule(Qt128Calibration.load(), rotation_hz, True)
    renderer = SensorRenderer(scene, scene.sensors[0], schedule, True, noise)
    rendered = renderer.render([], np.random.default_rng(seed))
    packets, _ = Qt128PacketEncoder(True, rotation_hz).encode_rotation(
        schedule, rendered.range_m, rendered.intensity, 1_767_225_600_000_000_000
    )
    return slots_of(_decoder().decode([bytes(p) for p in packets]))


# ------------------------------------------------------------------------------------------------ figures


@dataclass
class ScanStats:
    """The realism figures of one scan (see the module docstring)."""

    slots: int
    missing_fraction: float
    channel_return_fraction: F64
    plane_sigma_m: list[float]
    plane_points: list[int]
    plane_intensity_sigma: list[float]
    intensity_percentiles: dict[int, float]
    dual_separated_fraction: float
    dual_separation_percentiles_m: dict[int, float]
    extra: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready figures."""
        crf = self.channel_return_fraction
        return {
            "slots": self.slots,
            "missing_fraction": self.missing_fraction,
            "channel_return_fraction": {
                "mean": float(np.nanmean(crf)),
                "p10": float(np.nanpercentile(crf, 10)),
                "p50": float(np.nanpercentile(crf, 50)),
                "min": float(np.nanmin(crf)),
                "per_channel": [None if np.isnan(v) else round(float(v), 4) for v in crf],
            },
            "plane_sigma_m": self.plane_sigma_m,
            "plane_points": self.plane_points,
            "plane_intensity_sigma": self.plane_intensity_sigma,
            "intensity_percentiles": self.intensity_percentiles,
            "dual_separated_fraction": self.dual_separated_fraction,
            "dual_separation_percentiles_m": self.dual_separation_percentiles_m,
        }


def scan_stats(slots: ScanSlots, planes: list[Plane] | None = None) -> ScanStats:
    """The realism figures of a scan (``planes`` fitted on its strongest returns when not given)."""
    ok = slots.strongest_m > 0
    per_ch = np.full(N_CHANNELS, np.nan)
    for c in range(N_CHANNELS):
        m = slots.channel == c
        if m.any():
            per_ch[c] = float(ok[m].mean())
    xyz = slots.strongest_xyz[ok]
    inten = slots.strongest_i[ok]
    planes = fit_planes(xyz) if planes is None else planes
    sig, npts, isig = [], [], []
    for p in planes:
        pts = xyz[p.inliers]
        cos = np.abs(pts @ p.normal) / np.maximum(np.linalg.norm(pts, axis=1), 1e-9)
        steep = cos > 0.5
        sig.append(robust_sigma((pts[steep] @ p.normal - p.offset) / cos[steep]))
        npts.append(len(p.inliers))
        isig.append(robust_sigma(inten[p.inliers]))
    both = ok & (slots.last_m > 0)
    sep = np.abs(slots.last_m[both] - slots.strongest_m[both])
    distinct = sep > DUAL_SEPARATION_M
    return ScanStats(
        slots=len(slots.channel),
        missing_fraction=float(1.0 - ok.mean()),
        channel_return_fraction=per_ch,
        plane_sigma_m=[round(v, 5) for v in sig],
        plane_points=npts,
        plane_intensity_sigma=[round(v, 2) for v in isig],
        intensity_percentiles={q: float(np.percentile(inten, q)) for q in (5, 25, 50, 75, 95)} if len(inten) else {},
        dual_separated_fraction=float(distinct.sum() / max(len(slots.channel), 1)),
        dual_separation_percentiles_m=(
            {q: float(np.percentile(sep[distinct], q)) for q in (50, 90)} if distinct.any() else {}
        ),
    )


def _weighted(values: list[float], weights: list[int], default: float) -> float:
    v = np.asarray(values, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    ok = np.isfinite(v)
    return float(np.average(v[ok], weights=w[ok])) if ok.any() and w[ok].sum() > 0 else default


def fit_noise(real: ScanStats, sim_clean: ScanStats, base: NoiseOptions) -> NoiseOptions:
    """Noise options fitted to a real scan: the range sigma from its planes (along the beam, averaged over the
    planes weighted by their points), the reflectivity sigma from its planes' robust reflectivity spread, and the random
    dropout from the missing returns the noise-free simulation does not explain (clipped to [0, 0.2]); the dark
    and grazing dropout terms and the dual-return edge threshold are kept from ``base``."""
    range_sigma = _weighted(real.plane_sigma_m, real.plane_points, base.range_sigma_m)
    # The simulator's reflectivity noise is uniform: its robust spread (1.4826 MAD) is 1.4826 * sqrt(3) / 2 times
    # its standard deviation, so that factor is taken out to give the real planes' robust spread.
    inten_sigma = _weighted(real.plane_intensity_sigma, real.plane_points, base.intensity_sigma) / (
        1.4826 * np.sqrt(3.0) / 2.0
    )
    dropout = float(np.clip(real.missing_fraction - sim_clean.missing_fraction, 0.0, 0.2))
    return base.model_copy(
        update={
            "range_sigma_m": round(min(range_sigma, 0.5), 4),
            "intensity_sigma": round(min(inten_sigma, 50.0), 2),
            "dropout_probability": round(dropout, 4),
        }
    )


@dataclass
class RealismReport:
    """Real scan, the generated room before (given noise) and after (fitted noise)."""

    room: RoomFit
    real: ScanStats
    before: ScanStats
    after: ScanStats
    noise_before: NoiseOptions
    noise_after: NoiseOptions

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready report."""
        return {
            "room": self.room.__dict__,
            "real": self.real.as_dict(),
            "before": self.before.as_dict(),
            "after": self.after.as_dict(),
            "noise_before": self.noise_before.model_dump(),
            "noise_after": self.noise_after.model_dump(),
        }


def compare_real(pcap: Path, noise: NoiseOptions | None = None, seed: int = 0) -> RealismReport:
    """The realism report of a real dual-return QT128 capture (see the module docstring).

    Raises:
        ValueError: the capture holds no full dual-return rotation, or no floor plane.
    """
    base = noise or NoiseOptions()
    real = real_scan(pcap)
    ok = real.strongest_m > 0
    planes = fit_planes(real.strongest_xyz[ok], seed=seed)
    room = fit_room(real, planes)
    real_stats = scan_stats(real, planes)
    before = scan_stats(simulated_scan(room, base, seed))
    clean = base.model_copy(update={"range_sigma_m": 0.0, "dropout_probability": 0.0, "intensity_sigma": 0.0})
    fitted = fit_noise(real_stats, scan_stats(simulated_scan(room, clean, seed)), base)
    after = scan_stats(simulated_scan(room, fitted, seed))
    return RealismReport(room, real_stats, before, after, base, fitted)


def _pct(d: dict[int, float]) -> str:
    return " / ".join(f"{v:.0f}" for v in d.values()) if d else "-"


def _channel_mean_p10(s: ScanStats) -> str:
    crf = s.channel_return_fraction
    return f"{np.nanmean(crf):.3f} / {np.nanpercentile(crf, 10):.3f}"


def format_report(rep: RealismReport) -> str:
    """A table of the realism figures: real, generated before and after the fit."""
    r = rep.room

    def row(name: str, f: Any) -> str:
        return f"  {name:<44} " + "  ".join(f"{f(s):>16}" for s in (rep.real, rep.before, rep.after))

    def corr(s: ScanStats) -> str:
        a, b = rep.real.channel_return_fraction, s.channel_return_fraction
        ok = np.isfinite(a) & np.isfinite(b)
        return f"{float(np.mean(np.abs(a[ok] - b[ok]))):.3f}"

    def planes(s: ScanStats) -> str:
        return f"{_weighted(s.plane_sigma_m, s.plane_points, float('nan')) * 1000:.1f}"

    def dual(s: ScanStats) -> str:
        sep = s.dual_separation_percentiles_m
        tail = f" ({sep[50]:.2f}/{sep[90]:.2f} m)" if sep else ""
        return f"{100 * s.dual_separated_fraction:.2f} %{tail}"

    lines = [
        f"fitted room {r.size_m[0]:.2f} x {r.size_m[1]:.2f} x {r.size_m[2]:.2f} m, sensor at "
        f"({r.sensor_position_m[0]:.2f}, {r.sensor_position_m[1]:.2f}, {r.sensor_position_m[2]:.2f}) m, roll/pitch "
        f"{r.sensor_rotation_deg[0]:.1f}/{r.sensor_rotation_deg[1]:.1f} deg; reflectivity floor "
        f"{r.floor_reflectivity}, walls {r.wall_reflectivity}, ceiling {r.ceiling_reflectivity}",
        f"  {'':<44} " + "  ".join(f"{h:>16}" for h in ("real", "generated before", "generated after")),
        row("missing returns (of fired slots)", lambda s: f"{100 * s.missing_fraction:.2f} %"),
        row("per-channel return fraction mean / p10", _channel_mean_p10),
        row("per-channel return fraction |diff| to real", corr),
        row("range noise on planes (along beam), mm", planes),
        row("reflectivity p5/p25/p50/p75/p95", lambda s: _pct(s.intensity_percentiles)),
        row("reflectivity spread on planes (median)", lambda s: f"{np.nanmedian(s.plane_intensity_sigma):.1f}"),
        row("dual: echoes > 0.1 m apart (p50/p90)", dual),
        f"  noise before: range sigma {rep.noise_before.range_sigma_m} m, dropout "
        f"{rep.noise_before.dropout_probability}, reflectivity sigma {rep.noise_before.intensity_sigma}",
        f"  noise after:  range sigma {rep.noise_after.range_sigma_m} m, dropout "
        f"{rep.noise_after.dropout_probability}, reflectivity sigma {rep.noise_after.intensity_sigma}",
    ]
    return "\n".join(lines)
