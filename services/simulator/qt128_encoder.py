"""QT128C2X UDP packet encoder (protocol 3.2, 1127-byte packets, header flags 0x1D).

Builds whole rotations of packets at once with numpy: every packet carries the pre-header ``EE FF 03 02``, the
header (128 lasers, 2 blocks, 4 mm distance unit, return count, flags: UDP sequence, functional safety, signature,
4-byte units), two blocks of 128 four-byte units (u16 distance in 4 mm, u8 reflectivity, u8 confidence), CRC 1,
the functional-safety block with CRC 2, the tail (mode flag, return mode, motor speed, UTC date and microseconds,
UDP sequence) with CRC 3, and a zero signature. All CRCs are CRC-32/MPEG-2 stored little-endian.

Single return (mode 0x37 strongest): a packet holds two consecutive rounds, block 0 = sequence 1, block 1 =
sequence 2, mode flag 1. Dual return (mode 0x39 last + strongest): a packet holds both returns of one round,
block 0 = last, block 1 = strongest; the mode flag is 1 for sequence 1 and 0 for sequence 2.
"""

from __future__ import annotations

import datetime as dt

import numpy as np
import numpy.typing as npt

from shared.hesai.crc import crc32_mpeg2_rows
from shared.sim.beams import N_CHANNELS, ROUND_PERIOD_NS, RotationSchedule

PACKET_SIZE = 1127
DIS_UNIT_MM = 4
FLAGS = 0x1D
RETURN_MODE_STRONGEST = 0x37
RETURN_MODE_LAST_STRONGEST = 0x39
FACTORY_INFO = 0x42
MAX_RAW_DISTANCE = 0xFFFF

_OFF_BLOCK0 = 12
_OFF_BLOCK1 = 526
_OFF_CRC1 = 1040
_OFF_FS = 1044
_OFF_CRC2 = 1057
_OFF_TAIL = 1061
_OFF_MODE_FLAG = 1066
_OFF_RETURN_MODE = 1073
_OFF_RPM = 1074
_OFF_DATE = 1076
_OFF_USEC = 1082
_OFF_FACTORY = 1086
_OFF_SEQ = 1087
_OFF_CRC3 = 1091


def _crc_rows(packets: npt.NDArray[np.uint8], start: int, stop: int, out_offset: int) -> None:
    """Write the CRC-32/MPEG-2 of ``packets[:, start:stop]`` at ``out_offset`` (little-endian), row by row."""
    crcs = crc32_mpeg2_rows(packets[:, start:stop]).astype("<u4")
    packets[:, out_offset : out_offset + 4] = crcs.view(np.uint8).reshape(-1, 4)


class Qt128PacketEncoder:
    """Encodes rotations of ranges and intensities into QT128 UDP payloads.

    The encoder keeps the UDP sequence counter (the functional-safety rolling counter follows it), so one instance
    is used per sensor and piece of a recording.

    Args:
        dual: dual-return mode (0x39, 900 packets per rotation at 10 Hz) instead of single (0x37, 450).
        rotation_hz: rotations per second; the motor speed field is ``60 * rotation_hz`` rpm.
        first_sequence: UDP sequence number of the first packet.
    """

    def __init__(self, dual: bool, rotation_hz: int, first_sequence: int = 0) -> None:
        self.dual = dual
        self.rotation_hz = rotation_hz
        self.next_sequence = first_sequence & 0xFFFFFFFF

    @property
    def n_returns(self) -> int:
        """Returns per firing: 2 in dual mode, 1 in single mode."""
        return 2 if self.dual else 1

    def encode_rotation(
        self,
        schedule: RotationSchedule,
        range_m: npt.NDArray[np.floating],
        intensity: npt.NDArray[np.uint8],
        rotation_start_ns: int,
    ) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.int64]]:
        """Encode one rotation.

        Args:
            schedule: the rotation's rays (the same object for every rotation of a sensor).
            range_m: (n_returns, R) range per ray and return, metres; 0 or non-finite = no return. In dual mode
                row 0 is the last return and row 1 the strongest.
            intensity: (n_returns, R) reflectivity per ray and return, 0-255.
            rotation_start_ns: time of the first firing round, ns since the Unix epoch.

        Returns:
            ``(packets, packet_time_ns)``: (P, 1127) uint8 payloads and (P,) int64 packet times.
        """
        n_ret = self.n_returns
        rng = np.asarray(range_m, dtype=np.float64).reshape(n_ret, -1)
        inten = np.asarray(intensity, dtype=np.uint8).reshape(n_ret, -1)
        if rng.shape[1] != len(schedule.ray_round) or inten.shape != rng.shape:
            raise ValueError(
                f"range_m and intensity must have shape ({n_ret}, {len(schedule.ray_round)}), "
                f"got {rng.shape} and {inten.shape}"
            )
        valid = np.isfinite(rng) & (rng > 0.0)
        raw = np.where(valid, np.rint(np.where(valid, rng, 0.0) * (1000.0 / DIS_UNIT_MM)), 0.0)
        raw = np.clip(raw, 0, MAX_RAW_DISTANCE).astype(np.uint16)
        inten = np.where(raw > 0, inten, 0).astype(np.uint8)

        n_rounds = schedule.n_rounds
        # One little-endian u32 per slot: distance (bytes 0-1), reflectivity (byte 2), confidence 0 (byte 3).
        slot = schedule.ray_round * N_CHANNELS + schedule.ray_channel
        words = np.zeros((n_ret, n_rounds * N_CHANNELS), dtype="<u4")
        words[:, slot] = raw.astype(np.uint32) | (inten.astype(np.uint32) << 16)
        units = words.view(np.uint8).reshape(n_ret, n_rounds, N_CHANNELS, 4)

        az = schedule.block_azimuth_cdeg.astype("<u2")
        az_bytes = az.view(np.uint8).reshape(-1, 2)
        if self.dual:
            n_packets = n_rounds
            block0_units, block1_units = units[0], units[1]
            block0_az = block1_az = az_bytes
            mode_flag = np.where(schedule.round_sequence == 0, 1, 0).astype(np.uint8)
            packet_round = np.arange(n_rounds)
            return_mode = RETURN_MODE_LAST_STRONGEST
        else:
            n_packets = n_rounds // 2
            block0_units, block1_units = units[0, 0::2], units[0, 1::2]
            block0_az, block1_az = az_bytes[0::2], az_bytes[1::2]
            mode_flag = np.ones(n_packets, dtype=np.uint8)
            packet_round = np.arange(0, n_rounds, 2)
            return_mode = RETURN_MODE_STRONGEST

        pk = np.zeros((n_packets, PACKET_SIZE), dtype=np.uint8)
        pk[:, 0:6] = (0xEE, 0xFF, 0x03, 0x02, 0x03, 0x00)
        pk[:, 6:12] = (N_CHANNELS, 2, 1 if self.dual else 0, DIS_UNIT_MM, n_ret, FLAGS)
        pk[:, _OFF_BLOCK0 : _OFF_BLOCK0 + 2] = block0_az
        pk[:, _OFF_BLOCK0 + 2 : _OFF_BLOCK1] = block0_units.reshape(n_packets, -1)
        pk[:, _OFF_BLOCK1 : _OFF_BLOCK1 + 2] = block1_az
        pk[:, _OFF_BLOCK1 + 2 : _OFF_CRC1] = block1_units.reshape(n_packets, -1)
        _crc_rows(pk, _OFF_BLOCK0, _OFF_CRC1, _OFF_CRC1)

        # Functional safety: version 1, state "normal" (1 << 5) with a 3-bit rolling counter, no faults.
        # The rolling counter follows the UDP sequence, so a recording can be encoded in independent pieces.
        counters = (self.next_sequence + np.arange(n_packets)) % 8
        pk[:, _OFF_FS] = 1
        pk[:, _OFF_FS + 1] = (1 << 5) | counters
        _crc_rows(pk, _OFF_FS + 1, _OFF_CRC2, _OFF_CRC2)

        times_ns = np.int64(rotation_start_ns) + np.rint(packet_round * ROUND_PERIOD_NS).astype(np.int64)
        pk[:, _OFF_MODE_FLAG] = mode_flag
        pk[:, _OFF_RETURN_MODE] = return_mode
        rpm = np.array([60 * self.rotation_hz], dtype="<u2").view(np.uint8)
        pk[:, _OFF_RPM : _OFF_RPM + 2] = rpm
        seconds = times_ns // 1_000_000_000
        usec = ((times_ns % 1_000_000_000) // 1000).astype("<u4")
        for sec in np.unique(seconds):
            t = dt.datetime.fromtimestamp(int(sec), tz=dt.UTC)
            if not 1900 < t.year < 1900 + 256:
                raise ValueError(f"packet time {t.isoformat()} cannot be encoded (year must be 1901..2155)")
            pk[seconds == sec, _OFF_DATE : _OFF_DATE + 6] = (
                t.year - 1900,
                t.month,
                t.day,
                t.hour,
                t.minute,
                t.second,
            )
        pk[:, _OFF_USEC : _OFF_USEC + 4] = usec.view(np.uint8).reshape(-1, 4)
        pk[:, _OFF_FACTORY] = FACTORY_INFO
        seq = ((self.next_sequence + np.arange(n_packets, dtype=np.int64)) & 0xFFFFFFFF).astype("<u4")
        self.next_sequence = int((self.next_sequence + n_packets) & 0xFFFFFFFF)
        pk[:, _OFF_SEQ : _OFF_SEQ + 4] = seq.view(np.uint8).reshape(-1, 4)
        _crc_rows(pk, _OFF_TAIL, _OFF_CRC3, _OFF_CRC3)
        return pk, times_ns
