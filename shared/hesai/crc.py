"""CRC-32/MPEG-2 (poly 0x04C11DB7, init 0xFFFFFFFF, not reflected, no final XOR), for one payload or many rows.

Hesai protocol 3.2 packets carry three of these checksums; the decoder checks them and the simulator's encoder
writes them. CRC-32/MPEG-2 equals the bit-reversed zlib CRC-32 (reflected, init and final XOR all ones) of the
bit-reversed bytes with the final XOR undone, so the byte-serial work runs in zlib's C loop.
"""

from __future__ import annotations

import zlib

import numpy as np
import numpy.typing as npt

# Bit reversal of every byte value.
_BITREV8 = np.array([int(f"{i:08b}"[::-1], 2) for i in range(256)], dtype=np.uint8)
_BIT = np.arange(32, dtype=np.uint64)


def _reverse32(values: npt.NDArray[np.uint64]) -> npt.NDArray[np.uint32]:
    bits = (values[:, None] >> _BIT) & np.uint64(1)
    return (bits << (np.uint64(31) - _BIT)).sum(axis=1).astype(np.uint32)


def crc32_mpeg2(data: bytes) -> int:
    """CRC-32/MPEG-2 of one byte string."""
    return int(crc32_mpeg2_rows(np.frombuffer(data, dtype=np.uint8)[None, :])[0])


def crc32_mpeg2_rows(rows: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint32]:
    """CRC-32/MPEG-2 of every row of a (P, L) uint8 array; returns uint32 (P,)."""
    if rows.ndim != 2:
        raise ValueError(f"rows must be 2-D (packets, bytes), got shape {rows.shape}")
    rev = np.ascontiguousarray(_BITREV8[rows])
    raw = np.fromiter((zlib.crc32(row) ^ 0xFFFFFFFF for row in rev), dtype=np.uint64, count=rev.shape[0])
    return _reverse32(raw)
