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
