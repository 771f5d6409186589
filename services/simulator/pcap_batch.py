"""Batched pcap writing: many equal-size UDP datagrams per call, headers and checksums built with numpy.

The simulator writes about 4,500 QT128 datagrams per second of recording and sensor; building each record in
Python would cost more than the rendering. This writer produces exactly the records of
:class:`shared.hesai.pcap.PcapWriter` (classic pcap, nanosecond timestamps, Ethernet + IPv4 + UDP, IP ids
counting from 1, UDP checksums filled in), a whole batch per call; a test holds the two byte-identical.
"""

from __future__ import annotations

import ipaddress
import struct
from pathlib import Path
from types import TracebackType
from typing import BinaryIO

import numpy as np
import numpy.typing as npt

_PCAP_MAGIC_NS = 0xA1B23C4D
_LINKTYPE_ETHERNET = 1
_ETH_HEADER = b"\xff\xff\xff\xff\xff\xff" + b"\x00\x11\x22\x33\x44\x55" + b"\x08\x00"
_REC_HDR = 16
_ETH = 14
_IP = 20
_UDP = 8


def _fold16(total: npt.NDArray[np.int64]) -> npt.NDArray[np.int64]:
    while np.any(total >> 16):
        total = (total & 0xFFFF) + (total >> 16)
    return total


def _be16_sum(rows: npt.NDArray[np.uint8]) -> npt.NDArray[np.int64]:
    """Sum of the big-endian 16-bit words of each row (an odd row length is padded with a zero byte)."""
    n, length = rows.shape
    if length % 2:
        padded = np.zeros((n, length + 1), dtype=np.uint8)
        padded[:, :length] = rows
        rows = padded
    words = np.ascontiguousarray(rows).view(">u2")
    return np.asarray(words.sum(axis=1, dtype=np.int64))


def pcap_global_header() -> bytes:
    """The global header of the files written here (nanosecond magic, Ethernet, little-endian)."""
    return struct.pack("<IHHiIII", _PCAP_MAGIC_NS, 2, 4, 0, 0, 65535, _LINKTYPE_ETHERNET)


class BatchPcapWriter:
    """Writes batches of IPv4 UDP datagrams of one source and destination to a classic pcap file.

    Args:
        path: the output file (created or truncated).
        header: write the pcap global header; False writes records only (a piece to append to a file).
        records_before: records that precede this file's in the capture (IP ids continue from them).

    Use as a context manager, or call ``close()``.
    """

    def __init__(self, path: str | Path, header: bool = True, records_before: int = 0) -> None:
        self._fh: BinaryIO = Path(path).open("wb")  # noqa: SIM115 (closed by close() / __exit__)
        if header:
            self._fh.write(pcap_global_header())
        self._ip_id = records_before & 0xFFFF
        self.records = 0

    def write_batch(
        self,
        payloads: npt.NDArray[np.uint8],
        ts_ns: npt.ArrayLike,
        src: tuple[str, int],
        dst: tuple[str, int],
    ) -> None:
        """Append ``P`` datagrams: ``payloads`` (P, L) uint8 captured at ``ts_ns`` (P,) ns since the Unix epoch."""
        pl = np.ascontiguousarray(payloads, dtype=np.uint8)
        if pl.ndim != 2:
            raise ValueError(f"payloads must have shape (P, L), got {pl.shape}")
        n, length = pl.shape
        ts = np.asarray(ts_ns, dtype=np.int64)
        if ts.shape != (n,):
            raise ValueError(f"ts_ns must have shape ({n},), got {ts.shape}")
        if length > 65_000:
            raise ValueError(f"UDP payload of {length} bytes is too large")
        if n == 0:
            return
        src_ip, dst_ip = ipaddress.ip_address(src[0]), ipaddress.ip_address(dst[0])
        if src_ip.version != 4 or dst_ip.version != 4:
            raise ValueError("only IPv4 addresses are supported")
        udp_len = _UDP + length
        frame_len = _ETH + _IP + udp_len
        rec = np.zeros((n, _REC_HDR + frame_len), dtype=np.uint8)
        sec, nsec = np.divmod(ts, 1_000_000_000)
        hdr = np.zeros((n, 4), dtype="<u4")
        hdr[:, 0], hdr[:, 1], hdr[:, 2], hdr[:, 3] = sec, nsec, frame_len, frame_len
        rec[:, :_REC_HDR] = hdr.view(np.uint8).reshape(n, _REC_HDR)
        off = _REC_HDR
        rec[:, off : off + _ETH] = np.frombuffer(_ETH_HEADER, dtype=np.uint8)
        off += _ETH
        ids = ((self._ip_id + 1 + np.arange(n)) & 0xFFFF).astype(np.int64)
        self._ip_id = int(ids[-1])
        ip = np.zeros((n, _IP), dtype=np.uint8)
        ip[:, :] = np.frombuffer(
            struct.pack("!BBHHHBBH4s4s", 0x45, 0, _IP + udp_len, 0, 0x4000, 64, 17, 0, src_ip.packed, dst_ip.packed),
            dtype=np.uint8,
        )
        ip[:, 4] = ids >> 8
        ip[:, 5] = ids & 0xFF
        ip_sum = (~_fold16(_be16_sum(ip))) & 0xFFFF
        ip[:, 10] = ip_sum >> 8
        ip[:, 11] = ip_sum & 0xFF
        rec[:, off : off + _IP] = ip
        off += _IP
        udp_hdr = np.frombuffer(struct.pack("!HHHH", src[1], dst[1], udp_len, 0), dtype=np.uint8)
        rec[:, off : off + _UDP] = udp_hdr
        rec[:, off + _UDP :] = pl
        pseudo = src_ip.packed + dst_ip.packed + struct.pack("!BBH", 0, 17, udp_len)
        pseudo_sum = int(_be16_sum(np.frombuffer(pseudo, dtype=np.uint8)[None])[0])
        udp_sum = (~_fold16(pseudo_sum + _be16_sum(rec[:, off:]))) & 0xFFFF
        udp_sum = np.where(udp_sum == 0, 0xFFFF, udp_sum)
        rec[:, off + 6] = udp_sum >> 8
        rec[:, off + 7] = udp_sum & 0xFF
        self._fh.write(rec.tobytes())
        self.records += n

    def close(self) -> None:
        """Flush and close the file."""
        if not self._fh.closed:
            self._fh.close()

    def __enter__(self) -> BatchPcapWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
