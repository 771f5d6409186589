"""CRC-32/MPEG-2 (poly 0x04C11DB7, init 0xFFFFFFFF, not reflected, no final XOR), vectorised over rows.

Hesai protocol 3.2 packets carry three of these checksums. Computing them is a byte-serial recurrence, so
the vectorisation runs across packets: one numpy step per byte position for a whole batch of packets.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

_POLY = 0x04C11DB7


def _make_table() -> npt.NDArray[np.uint32]:
    table = np.zeros(256, np.uint32)
    for byte in range(256):
        crc = byte << 24
        for _ in range(8):
            crc = ((crc << 1) ^ _POLY) & 0xFFFFFFFF if crc & 0x80000000 else (crc << 1) & 0xFFFFFFFF
        table[byte] = crc
    return table


_TABLE = _make_table()


def crc32_mpeg2(data: bytes) -> int:
    """CRC-32/MPEG-2 of one byte string (reference implementation, for tests and writers)."""
    crc = 0xFFFFFFFF
    table = _TABLE
    for byte in data:
        crc = ((crc << 8) & 0xFFFFFFFF) ^ int(table[((crc >> 24) ^ byte) & 0xFF])
    return crc


def crc32_mpeg2_rows(rows: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint32]:
    """CRC-32/MPEG-2 of every row of a (P, L) uint8 array; returns uint32 (P,)."""
    if rows.ndim != 2:
        raise ValueError(f"rows must be 2-D (packets, bytes), got shape {rows.shape}")
    crc = np.full(rows.shape[0], 0xFFFFFFFF, np.uint32)
    columns = np.ascontiguousarray(rows.T)
    table = _TABLE
    for col in columns:
        idx = ((crc >> np.uint32(24)) ^ col).astype(np.uint8)
        crc = (crc << np.uint32(8)) ^ table[idx]
    return crc
