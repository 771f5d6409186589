"""QT128 beam geometry: calibration tables, firing schedule and ray directions of one rotation.

The QT128C2X fires 96 of its 128 channels per firing round ("sequence 1": channels 33-128, "sequence 2":
channels 1-32 and 65-128). Rounds follow each other every 111.11 us at a fixed rate, so the azimuth step is
``360 * rotation_hz / 9000`` degrees (0.4 deg at 10 Hz). Round ``r`` of a rotation fires sequence 1 when ``r`` is
even and sequence 2 when it is odd, in both single- and dual-return modes.

A slot's direction, as the decoder computes it (Hesai native frame, azimuth clockwise from +Y):
``phi = block_azimuth/100 + azimuth_offset[ch] (+ firetime[seq][ch] * rpm * 6e-6)``, ``theta = elevation[ch]``.
The same direction in the project's sensor frame (x forward, y left, z up) is
``(cos(theta) cos(phi), -cos(theta) sin(phi), sin(theta))``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from shared.hesai.calibration import load_angle_calibration, load_firetime_table

N_CHANNELS = 128
ROUNDS_PER_S = 9000
ROUND_PERIOD_NS = 1_000_000_000 / ROUNDS_PER_S
# Channels (0-based) fired by each sequence.
SEQ1_CHANNELS = np.arange(32, 128)
SEQ2_CHANNELS = np.concatenate([np.arange(0, 32), np.arange(64, 128)])
SUPPORTED_HZ = (5, 10, 20)


@dataclass(frozen=True)
class Qt128Calibration:
    """Per-channel angles (degrees) and firing delays (microseconds, per sequence)."""

    elevation_deg: npt.NDArray[np.float64]
    azimuth_offset_deg: npt.NDArray[np.float64]
    firetime_us: npt.NDArray[np.float64]

    @classmethod
    def load(cls, angle_csv: Path | None = None, firetime_csv: Path | None = None) -> Qt128Calibration:
        """Load a unit's calibration files; the nominal files shipped with the ingestor for those that are None."""
        angles = load_angle_calibration("qt128", angle_csv)
        fire = load_firetime_table("qt128", N_CHANNELS, firetime_csv)
        if angles.n_channels != N_CHANNELS or fire.firetime_us.shape != (2, N_CHANNELS):
            raise ValueError("QT128 calibration must describe 128 channels and 2 firing sequences")
        return cls(angles.elevation_deg, angles.azimuth_offset_deg, fire.firetime_us)


@dataclass(frozen=True)
class RotationSchedule:
    """The fixed firing pattern of one rotation of a static sensor.

    Attributes:
        rotation_hz: rotations per second (frame rate).
        n_rounds: firing rounds per rotation.
        block_azimuth_cdeg: (n_rounds,) block azimuth of each round, 0.01 deg units.
        round_sequence: (n_rounds,) 0 for sequence 1, 1 for sequence 2.
        ray_round: (R,) round index of each fired ray, R = 96 * n_rounds.
        ray_channel: (R,) 0-based channel of each ray.
        ray_time_ns: (R,) firing time of each ray after the rotation start, ns.
        directions: (R, 3) unit ray directions in the sensor frame (x forward, y left, z up).
    """

    rotation_hz: int
    n_rounds: int
    block_azimuth_cdeg: npt.NDArray[np.int64]
    round_sequence: npt.NDArray[np.int64]
    ray_round: npt.NDArray[np.int64]
    ray_channel: npt.NDArray[np.int64]
    ray_time_ns: npt.NDArray[np.float64]
    directions: npt.NDArray[np.float64]

    @property
    def period_ns(self) -> int:
        """Duration of one rotation, ns."""
        return 1_000_000_000 // self.rotation_hz


def azimuth_step_cdeg(rotation_hz: int) -> int:
    """Azimuth step between firing rounds in 0.01 deg units (40 at 10 Hz)."""
    if rotation_hz not in SUPPORTED_HZ:
        raise ValueError(f"rotation_hz must be one of {SUPPORTED_HZ}, got {rotation_hz}")
    return 36000 * rotation_hz // ROUNDS_PER_S


def slot_directions(
    calib: Qt128Calibration,
    block_azimuth_cdeg: npt.ArrayLike,
    channel: npt.ArrayLike,
    sequence: npt.ArrayLike,
    rotation_hz: int,
    firetime_correction: bool,
) -> npt.NDArray[np.float64]:
    """Unit directions (N, 3) in the sensor frame of slots given their block azimuth, channel and sequence."""
    az = np.asarray(block_azimuth_cdeg, dtype=np.float64) / 100.0
    ch = np.asarray(channel, dtype=np.int64)
    phi = az + calib.azimuth_offset_deg[ch]
    if firetime_correction:
        rpm = rotation_hz * 60.0
        phi = phi + calib.firetime_us[np.asarray(sequence, dtype=np.int64), ch] * rpm * 6e-6
    phi_rad = np.deg2rad(np.mod(phi, 360.0))
    theta = np.deg2rad(calib.elevation_deg[ch])
    ct = np.cos(theta)
    return np.stack([ct * np.cos(phi_rad), -ct * np.sin(phi_rad), np.sin(theta)], axis=1)


def rotation_schedule(
    calib: Qt128Calibration, rotation_hz: int = 10, firetime_correction: bool = True
) -> RotationSchedule:
    """The rays of one rotation, starting at block azimuth 0."""
    step = azimuth_step_cdeg(rotation_hz)
    n_rounds = ROUNDS_PER_S // rotation_hz
    rounds = np.arange(n_rounds, dtype=np.int64)
    block_az = rounds * step
    seq = rounds % 2
    per_round = [SEQ1_CHANNELS, SEQ2_CHANNELS]
    ray_round = np.repeat(rounds, 96)
    ray_channel = np.concatenate([per_round[s] for s in seq])
    ray_seq = seq[ray_round]
    fire_us = calib.firetime_us[ray_seq, ray_channel]
    ray_time_ns = ray_round * ROUND_PERIOD_NS + 9_000.0 + fire_us * 1000.0
    dirs = slot_directions(calib, block_az[ray_round], ray_channel, ray_seq, rotation_hz, firetime_correction)
    return RotationSchedule(
        rotation_hz=rotation_hz,
        n_rounds=n_rounds,
        block_azimuth_cdeg=block_az,
        round_sequence=seq,
        ray_round=ray_round,
        ray_channel=ray_channel,
        ray_time_ns=ray_time_ns,
        directions=dirs,
    )


#: Beam elevations of a Velodyne HDL-64E (the KITTI car's sensor), degrees: an upper block of 32 beams from +2 to
#: -8.33 deg and a lower block of 32 from -8.83 to -24.33 deg (nominal figures; the real beams are unevenly spaced).
HDL64E_ELEVATIONS_DEG = np.r_[np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.33, 32)]
#: Azimuth step of an HDL-64E at 10 Hz, degrees.
HDL64E_AZIMUTH_STEP_DEG = 0.17


def spinning_schedule(
    elevations_deg: npt.ArrayLike, azimuth_step_deg: float, rotation_hz: int = 10
) -> RotationSchedule:
    """The rays of one rotation of a generic spinning sensor: every beam fires at every azimuth step.

    The channels of one azimuth step fire together (one round); the directions follow the same convention as the
    QT128 schedule (azimuth clockwise from the sensor's +Y, seen as ``(cos t cos p, -cos t sin p, sin t)``).

    Raises:
        ValueError: an empty elevation list, or an azimuth step outside (0, 10] degrees.
    """
    elev = np.asarray(elevations_deg, dtype=np.float64).reshape(-1)
    if len(elev) == 0:
        raise ValueError("elevations_deg must name at least one beam")
    if not 0.0 < azimuth_step_deg <= 10.0:
        raise ValueError(f"azimuth_step_deg must be in (0, 10], got {azimuth_step_deg}")
    if rotation_hz <= 0:
        raise ValueError(f"rotation_hz must be > 0, got {rotation_hz}")
    n_rounds = round(360.0 / azimuth_step_deg)
    period_ns = 1e9 / rotation_hz
    rounds = np.arange(n_rounds, dtype=np.int64)
    block_az = np.round(rounds * (36000.0 / n_rounds)).astype(np.int64)
    n_ch = len(elev)
    ray_round = np.repeat(rounds, n_ch)
    ray_channel = np.tile(np.arange(n_ch, dtype=np.int64), n_rounds)
    phi = np.deg2rad(block_az[ray_round] / 100.0)
    theta = np.deg2rad(elev[ray_channel])
    ct = np.cos(theta)
    dirs = np.stack([ct * np.cos(phi), -ct * np.sin(phi), np.sin(theta)], axis=1)
    return RotationSchedule(
        rotation_hz=rotation_hz,
        n_rounds=n_rounds,
        block_azimuth_cdeg=block_az,
        round_sequence=np.zeros(n_rounds, dtype=np.int64),
        ray_round=ray_round,
        ray_channel=ray_channel,
        ray_time_ns=(ray_round * (period_ns / n_rounds)).astype(np.float64),
        directions=dirs,
    )
