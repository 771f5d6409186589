"""Per-model packet layouts and timing for the supported Hesai sensors.

All three share the 12-byte header ``EE FF <major> <minor> rsv rsv laser_num block_num rsv dis_unit return_num
flags`` followed by ``block_num`` blocks of ``u16 azimuth (0.01 deg) + laser_num units`` and a tail.

* PandarQT128 (QT128C2X), protocol 3.2: 2 blocks x 128 channels, optional parts chosen by the header flags
  (functional safety, UDP sequence, signature, unit size), three CRC-32/MPEG-2 checksums, two firing
  sequences chosen by the tail's mode flag; firing times from the firetime file.
* PandarXT32, protocol 6.1: 8 blocks x 32 channels, 1080-byte packets.
* PandarQT64, protocol 3.1: 4 blocks x 64 channels, 1072-byte packets.

Timing constants: QT128 per the Hesai SDK (9 us + 111.11 us per single-return block + the channel's firing
delay); XT32 and QT64 per the public nebula driver's per-block and per-channel offsets.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from shared.hesai import MODELS


@dataclass(frozen=True)
class Layout:
    """Byte offsets (from the start of the UDP payload) of one packet variant.

    Attributes:
        size: total payload length in bytes.
        unit_size: bytes per channel unit (distance u16, reflectivity u8, optional confidence u8).
        body_offset: offset of block 0's azimuth.
        return_mode: offset of the return mode byte.
        motor_speed: offset of the u16 motor speed (rpm).
        date_time: offset of the 6 date/time bytes (year - 1900, month, day, hour, minute, second).
        timestamp_us: offset of the u32 microseconds within the second.
        mode_flag: offset of the firing-sequence flag, or -1.
        udp_sequence: offset of the u32 UDP sequence, or -1.
        functional_safety: offset of the functional-safety block (its version byte), or -1.
        crcs: (start, stop, stored_at) triples: CRC-32/MPEG-2 of bytes [start, stop) stored LE at stored_at.
    """

    size: int
    unit_size: int
    body_offset: int
    return_mode: int
    motor_speed: int
    date_time: int
    timestamp_us: int
    mode_flag: int = -1
    udp_sequence: int = -1
    functional_safety: int = -1
    crcs: tuple[tuple[int, int, int], ...] = ()


@dataclass(frozen=True)
class ModelSpec:
    """Fixed facts about one sensor model.

    Attributes:
        name: model key ("qt128", "xt32", "qt64").
        protocol: (major, minor) in bytes 2-3.
        n_channels: channels (rings) per block.
        n_blocks: blocks per packet.
        min_range_m: the sensor's own minimum valid range in metres.
        max_range_m: the sensor's own maximum valid range in metres.
        n_loops: number of firing sequences (1 unless the model alternates them).
        layout: layout for a header flags byte, or None if that variant is not supported.
        block_time_ns: (block index array, n_returns) -> time offset of each block from the packet time, ns.
        channel_time_ns: (n_loops, n_channels) int64 time offset of each channel within its block, ns
            (for QT128 it comes from the firetime table instead).
        angle_file: the nominal angle correction CSV shipped in ``shared/hesai/calib/``.
        reverse_first_last: the sensor sends first/last dual returns in the opposite block order.
        firetime_file: the nominal firetime CSV there, or None when the model has no firetime table (its
            ``channel_time_ns`` is then fixed).
    """

    name: str
    protocol: tuple[int, int]
    n_channels: int
    n_blocks: int
    min_range_m: float
    max_range_m: float
    n_loops: int
    layout: Callable[[int], Layout | None]
    block_time_ns: Callable[[npt.NDArray[np.int64], int], npt.NDArray[np.int64]]
    channel_time_ns: npt.NDArray[np.int64]
    angle_file: str
    reverse_first_last: bool = False
    firetime_file: str | None = None


def _qt128_layout(flags: int) -> Layout | None:
    if flags & 0x40:  # channel customisation: slot -> channel mapping not supported
        return None
    has_seq, has_fs, has_sig, has_conf = bool(flags & 0x01), bool(flags & 0x04), bool(flags & 0x08), bool(flags & 0x10)
    unit = 4 if has_conf else 3
    crc1_at = 12 + 2 * (2 + 128 * unit)
    fs_at = crc1_at + 4 if has_fs else -1
    tail = crc1_at + 4 + (17 if has_fs else 0)
    seq_at = tail + 26 if has_seq else -1
    crc3_at = tail + 26 + (4 if has_seq else 0)
    size = crc3_at + 4 + (32 if has_sig else 0)
    crcs = [(12, crc1_at, crc1_at)]
    if has_fs:
        crcs.append((fs_at + 1, fs_at + 13, fs_at + 13))
    crcs.append((tail, crc3_at, crc3_at))
    return Layout(
        size=size,
        unit_size=unit,
        body_offset=12,
        return_mode=tail + 12,
        motor_speed=tail + 13,
        date_time=tail + 15,
        timestamp_us=tail + 21,
        mode_flag=tail + 5,
        udp_sequence=seq_at,
        functional_safety=fs_at,
        crcs=tuple(crcs),
    )


_XT32_LAYOUT = Layout(
    size=1080, unit_size=4, body_offset=12, return_mode=1062, motor_speed=1063, date_time=1065,
    timestamp_us=1071, udp_sequence=1076,
)  # fmt: skip
_QT64_LAYOUT = Layout(
    size=1072, unit_size=4, body_offset=12, return_mode=1060, motor_speed=1054, date_time=1062,
    timestamp_us=1056, udp_sequence=1068,
)  # fmt: skip


def _qt128_block_time(block: npt.NDArray[np.int64], n_returns: int) -> npt.NDArray[np.int64]:
    return 9_000 + 111_110 * (block // n_returns)


def _xt32_block_time(block: npt.NDArray[np.int64], n_returns: int) -> npt.NDArray[np.int64]:
    return 5_632 - 50_000 * ((8 - block - 1) // n_returns)


def _qt64_block_time(block: npt.NDArray[np.int64], n_returns: int) -> npt.NDArray[np.int64]:
    return 25_710 + (500_000 * (block // n_returns)) // 3


# QT64 per-channel firing offsets (ns): eight groups of eight channels, about 2.06 us apart.
_QT64_CHANNEL_NS = np.array(
    [
        12310, 14370, 16430, 18490, 20540, 22600, 24660, 26710,
        29160, 31220, 33280, 35340, 37390, 39450, 41500, 43560,
        46610, 48670, 50730, 52780, 54840, 56900, 58950, 61010,
        63450, 65520, 67580, 69630, 71690, 73740, 75800, 77860,
        80900, 82970, 85020, 87080, 89140, 91190, 93250, 95300,
        97750, 99820, 101870, 103930, 105980, 108040, 110100, 112150,
        115200, 117260, 119320, 121380, 123430, 125490, 127540, 129600,
        132050, 134110, 136170, 138220, 140280, 142340, 144390, 146450,
    ],
    np.int64,
)[None, :]  # fmt: skip

QT128 = ModelSpec(
    name="qt128",
    protocol=(3, 2),
    n_channels=128,
    n_blocks=2,
    min_range_m=0.05,
    max_range_m=50.0,
    n_loops=2,
    layout=_qt128_layout,
    block_time_ns=_qt128_block_time,
    channel_time_ns=np.zeros((2, 128), np.int64),
    angle_file="qt128_angle_correction.csv",
    firetime_file="qt128_firetime_correction.csv",
)
XT32 = ModelSpec(
    name="xt32",
    protocol=(6, 1),
    n_channels=32,
    n_blocks=8,
    min_range_m=0.05,
    max_range_m=120.0,
    n_loops=1,
    layout=lambda flags: _XT32_LAYOUT,
    block_time_ns=_xt32_block_time,
    channel_time_ns=(368 + 1512 * np.arange(32, dtype=np.int64))[None, :],
    reverse_first_last=True,
    angle_file="xt32_angle_correction.csv",
)
QT64 = ModelSpec(
    name="qt64",
    protocol=(3, 1),
    n_channels=64,
    n_blocks=4,
    min_range_m=0.1,
    max_range_m=60.0,
    n_loops=1,
    layout=lambda flags: _QT64_LAYOUT,
    block_time_ns=_qt64_block_time,
    channel_time_ns=_QT64_CHANNEL_NS,
    angle_file="qt64_angle_correction.csv",
)


def get_model(name: str) -> ModelSpec:
    """The spec of a registered model by key; raises ValueError listing the valid keys."""
    return MODELS.get(name)


@functools.cache
def _protocol_models() -> dict[tuple[int, int], str]:
    """Protocol (major, minor) -> model key of every registered model."""
    return {MODELS.get(key).protocol: key for key in MODELS}


def detect_model(payload: bytes) -> str | None:
    """The model key for a packet's protocol bytes, or None if it is not a supported Hesai packet."""
    if len(payload) < 12 or payload[0] != 0xEE or payload[1] != 0xFF:
        return None
    return _protocol_models().get((payload[2], payload[3]))
