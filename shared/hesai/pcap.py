"""Classic libpcap files: a reader of UDP datagrams and a writer.

Reader: both byte orders, microsecond and nanosecond magics, link types Ethernet (with 802.1Q / 802.1ad VLAN
tags), raw IP and BSD loopback; IPv4 with options (fragments other than complete datagrams are skipped) and
IPv6 (with hop-by-hop, routing and destination-option extension headers). Packets can be picked by UDP
destination port and source address. Records that cannot be used are counted by reason in
``PcapReader.skipped``; a truncated file ends the iteration (counted as ``truncated``) instead of raising.
pcapng is not supported (a clear ``PcapError``).

Writer: ``PcapWriter(path).write_udp(payload, ts_ns, src=(ip, port), dst=(ip, port))`` writes Ethernet + IPv4
(or IPv6 when the addresses are) + UDP records with a nanosecond-resolution header.
"""

from __future__ import annotations

import ipaddress
import socket
import struct
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import BinaryIO

import numpy as np
import numpy.typing as npt

LINKTYPE_NULL = 0
LINKTYPE_ETHERNET = 1
LINKTYPE_RAW = 101

_MAGICS: dict[bytes, tuple[str, int]] = {
    b"\xd4\xc3\xb2\xa1": ("<", 1000),  # microseconds, little-endian
    b"\xa1\xb2\xc3\xd4": (">", 1000),
    b"\x4d\x3c\xb2\xa1": ("<", 1),  # nanoseconds
    b"\xa1\xb2\x3c\x4d": (">", 1),
}
_PCAPNG_MAGIC = b"\x0a\x0d\x0d\x0a"
_MAX_RECORD = 262_144
_FIRST_BLOCK_BYTES = 1 << 16  # the first read: a replay's first datagrams, a file's first record time, come at once
_MIN_RUN = 16  # records of one length taken together by the vectorised scan (fewer: the record loop)
_RUN_RETRY = 64  # records the loop parses one by one after a failed run before it looks for a run again
_BLOCK_BYTES = 1 << 18  # later reads: about 220 QT128 records, whose payloads stay in cache until read (measured
# 2.0 us a datagram against 2.5-3.7 with 1-4 MiB); a record straddling two reads is joined (it is at most 256 KiB)


class PcapError(ValueError):
    """The file is not a classic pcap file this reader understands."""


@dataclass(frozen=True)
class UdpRecord:
    """One UDP datagram from a capture.

    Attributes:
        ts_ns: capture time, ns since the Unix epoch.
        payload: the UDP payload.
        src: (source address, source port).
        dst: (destination address, destination port).
    """

    ts_ns: int
    payload: bytes
    src: tuple[str, int]
    dst: tuple[str, int]


class PcapReader:
    """Iterates the UDP datagrams of a classic pcap file.

    Args:
        path: the capture.
        udp_port: keep only datagrams to this destination port (None keeps all).
        src_addr: keep only datagrams from this source address (None keeps all).

    Raises:
        PcapError: on opening, when the global header is not a supported pcap header.
    """

    def __init__(self, path: str | Path, udp_port: int | None = None, src_addr: str | None = None) -> None:
        self.path = Path(path)
        self.udp_port = udp_port
        self.src_addr = str(ipaddress.ip_address(src_addr)) if src_addr else None
        # the source filter of the IPv4 short path, on the packed address (an IPv6 filter never matches there)
        self._src_packed = ipaddress.ip_address(src_addr).packed if src_addr else None
        self.skipped: Counter[str] = Counter()
        self.records = 0
        with self.path.open("rb") as fh:
            header = fh.read(24)
        try:
            self._endian, self._ts_scale, self.linktype = self._parse_header(header)
        except PcapError as exc:
            raise PcapError(f"{self.path}: {exc}") from exc
        self._rec_hdr = struct.Struct(self._endian + "IIII")

    @staticmethod
    def _parse_header(header: bytes) -> tuple[str, int, int]:
        if len(header) < 24:
            raise PcapError("file shorter than a pcap global header")
        magic = header[:4]
        if magic == _PCAPNG_MAGIC:
            raise PcapError("pcapng files are not supported; convert with `editcap -F pcap`")
        if magic not in _MAGICS:
            raise PcapError(f"not a pcap file (magic {magic.hex()})")
        endian, scale = _MAGICS[magic]
        linktype = struct.unpack(endian + "I", header[20:24])[0] & 0x0FFFFFFF
        if linktype not in (LINKTYPE_ETHERNET, LINKTYPE_RAW, LINKTYPE_NULL):
            raise PcapError(f"unsupported link type {linktype} (Ethernet, raw IP and loopback are)")
        return endian, scale, linktype

    def __iter__(self) -> Iterator[UdpRecord]:
        for stamps, payloads, addresses in self.blocks(addresses=True):
            assert addresses is not None
            for ts_ns, payload, (src, dst) in zip(stamps, payloads, addresses, strict=True):
                yield UdpRecord(ts_ns, payload, src, dst)

    def blocks(
        self, addresses: bool = False
    ) -> Iterator[tuple[list[int], list[bytes], list[tuple[tuple[str, int], tuple[str, int]]] | None]]:
        """The kept datagrams block by block, as the file is read: (capture times ns, payloads, addresses).

        Reads the file in large blocks (64 KiB first, so the first record comes at once, then 256 KiB) and
        parses each record's headers straight from the block, with no object per datagram; the common
        Ethernet / IPv4 / UDP record takes a short path. ``addresses`` adds ((src, sport), (dst, dport)) per
        datagram (None otherwise: building the address strings costs as much as the rest of the parsing).
        Skips and truncation are counted as for the iteration.
        """
        size = _FIRST_BLOCK_BYTES
        with self.path.open("rb") as fh:
            fh.seek(24)
            tail = b""
            while True:
                chunk = fh.read(size)
                size = min(size * 4, _BLOCK_BYTES)
                buf = tail + chunk if tail else chunk
                stamps: list[int] = []
                payloads: list[bytes] = []
                addrs: list[tuple[tuple[str, int], tuple[str, int]]] | None = [] if addresses else None
                pos, corrupt = self._scan(buf, stamps, payloads, addrs)
                if stamps:
                    yield stamps, payloads, addrs
                if corrupt:
                    return
                tail = buf[pos:]
                if not chunk:
                    if tail:  # the file ends inside a record
                        self.skipped["truncated"] += 1
                    return

    def _scan(
        self,
        buf: bytes,
        stamps: list[int],
        payloads: list[bytes],
        addrs: list[tuple[tuple[str, int], tuple[str, int]]] | None,
    ) -> tuple[int, bool]:
        """Parse the whole records at the start of ``buf`` into the lists; returns (the offset after the last whole
        record, whether a corrupt record length ends the file)."""
        unpack = self._rec_hdr.unpack_from
        scale = self._ts_scale
        ethernet = self.linktype == LINKTYPE_ETHERNET
        port = self.udp_port
        src_filter = self._src_packed
        skipped = self.skipped
        n = len(buf)
        pos = 0
        records = 0
        corrupt = False
        runs = ethernet and addrs is None  # a sensor recording: records of one length, one after the other
        retry = 0
        while pos + 16 <= n:
            if runs and retry <= 0:
                taken, pos_after = self._scan_run(buf, pos, stamps, payloads)
                if taken:
                    records += taken
                    pos = pos_after
                    continue
                retry = _RUN_RETRY
            retry -= 1
            ts_s, ts_frac, incl_len, _orig_len = unpack(buf, pos)
            if incl_len > _MAX_RECORD:
                skipped["truncated"] += 1  # corrupt length: nothing after it can be trusted
                corrupt = True
                break
            start = pos + 16
            stop = start + incl_len
            if stop > n:
                break
            pos = stop
            records += 1
            ts_ns = ts_s * 1_000_000_000 + ts_frac * scale
            ip = start + 14
            # Ethernet II, IPv4 without options (IHL 5), not a fragment (flags MF and offset 0), UDP
            if (
                ethernet
                and incl_len >= 34
                and buf[start + 12] == 0x08
                and buf[start + 13] == 0x00
                and buf[ip] == 0x45
                and buf[ip + 9] == 17
                and not (buf[ip + 6] & 0x3F or buf[ip + 7])
            ):
                total = (buf[ip + 2] << 8) | buf[ip + 3]
                end = min(stop, ip + total) if total >= 20 else stop
                udp = ip + 20
                if end < udp + 8:
                    skipped["short_udp"] += 1
                    continue
                dport = (buf[udp + 2] << 8) | buf[udp + 3]
                if port is not None and dport != port:
                    skipped["port_filtered"] += 1
                    continue
                if src_filter is not None and buf[ip + 12 : ip + 16] != src_filter:
                    skipped["source_filtered"] += 1
                    continue
                length = (buf[udp + 4] << 8) | buf[udp + 5]
                room = end - udp
                if length > room:
                    skipped["udp_truncated"] += 1
                stamps.append(ts_ns)
                payloads.append(buf[udp + 8 : udp + length if 8 <= length <= room else end])
                if addrs is not None:
                    sport = (buf[udp] << 8) | buf[udp + 1]
                    src = socket.inet_ntoa(buf[ip + 12 : ip + 16])
                    addrs.append(((src, sport), (socket.inet_ntoa(buf[ip + 16 : ip + 20]), dport)))
                continue
            rec = self._parse_frame(buf[start:stop], ts_ns)
            if rec is not None:
                stamps.append(rec.ts_ns)
                payloads.append(rec.payload)
                if addrs is not None:
                    addrs.append((rec.src, rec.dst))
        self.records += records
        return pos, corrupt

    def _scan_run(self, buf: bytes, pos: int, stamps: list[int], payloads: list[bytes]) -> tuple[int, int]:
        """The records from ``pos`` on that share the first one's length and are plain Ethernet / IPv4 / UDP, at
        once with numpy: the same datagrams, times and skip counts as the record loop gives them one by one.

        Returns (records taken, offset after them); (0, pos) when fewer than ``_MIN_RUN`` qualify.
        """
        incl = self._rec_hdr.unpack_from(buf, pos)[2]
        size = 16 + incl
        k = (len(buf) - pos) // size
        if k < _MIN_RUN or incl < 42 or incl > _MAX_RECORD:
            return 0, pos
        rec = np.frombuffer(buf, np.uint8, count=k * size, offset=pos).reshape(k, size)
        hdr = np.ascontiguousarray(rec[:, :16]).view(self._endian + "u4").astype(np.int64)
        ip = 16 + 14  # the IPv4 header in a record (after the record header and the Ethernet header)
        plain = (
            (hdr[:, 2] == incl)
            & (rec[:, 16 + 12] == 0x08)
            & (rec[:, 16 + 13] == 0x00)
            & (rec[:, ip] == 0x45)
            & (rec[:, ip + 9] == 17)
            & ((rec[:, ip + 6] & 0x3F) == 0)
            & (rec[:, ip + 7] == 0)
        )
        if not plain.all():  # the run ends at the first other record; the loop takes that one
            k = int(np.argmin(plain))
            if k < _MIN_RUN:
                return 0, pos
            rec, hdr = rec[:k], hdr[:k]
        udp = ip + 20

        def u16(col: int) -> npt.NDArray[np.int64]:  # a big-endian 16-bit field of every record
            return (rec[:, col].astype(np.int64) << 8) | rec[:, col + 1]

        total = u16(ip + 2)
        end = np.where(total >= 20, np.minimum(16 + incl, ip + total), 16 + incl)  # offsets within a record
        keep = end >= udp + 8
        counts = {"short_udp": k - int(np.count_nonzero(keep))}
        if self.udp_port is not None:
            to_port = u16(udp + 2) == self.udp_port
            counts["port_filtered"] = int(np.count_nonzero(keep & ~to_port))
            keep &= to_port
        if self._src_packed is not None:
            from_src = (rec[:, ip + 12 : ip + 16] == np.frombuffer(self._src_packed, np.uint8)).all(axis=1)
            counts["source_filtered"] = int(np.count_nonzero(keep & ~from_src))
            keep &= from_src
        length = u16(udp + 4)
        room = end - udp
        counts["udp_truncated"] = int(np.count_nonzero(keep & (length > room)))
        for reason, count in counts.items():
            if count:  # a reason appears only once it happened, as with the loop
                self.skipped[reason] += count
        stop = np.where((length >= 8) & (length <= room), udp + length, end)
        rows = np.flatnonzero(keep)
        base = pos + rows * size
        starts = (base + udp + 8).tolist()
        stops = (base + stop[rows]).tolist()
        stamps.extend((hdr[rows, 0] * 1_000_000_000 + hdr[rows, 1] * self._ts_scale).tolist())
        payloads.extend([buf[a:b] for a, b in zip(starts, stops, strict=True)])
        return k, pos + k * size

    def _parse_frame(self, data: bytes, ts_ns: int) -> UdpRecord | None:
        off = 0
        if self.linktype == LINKTYPE_ETHERNET:
            if len(data) < 14:
                self.skipped["short_link"] += 1
                return None
            ethertype = (data[12] << 8) | data[13]
            off = 14
            while ethertype in (0x8100, 0x88A8, 0x9100):
                if len(data) < off + 4:
                    self.skipped["short_link"] += 1
                    return None
                ethertype = int.from_bytes(data[off + 2 : off + 4], "big")
                off += 4
            if ethertype == 0x0800:
                return self._parse_ipv4(data, off, ts_ns)
            if ethertype == 0x86DD:
                return self._parse_ipv6(data, off, ts_ns)
            self.skipped["not_ip"] += 1
            return None
        if self.linktype == LINKTYPE_NULL:
            off = 4
        if len(data) <= off:
            self.skipped["short_link"] += 1
            return None
        version = data[off] >> 4
        if version == 4:
            return self._parse_ipv4(data, off, ts_ns)
        if version == 6:
            return self._parse_ipv6(data, off, ts_ns)
        self.skipped["not_ip"] += 1
        return None

    def _parse_ipv4(self, data: bytes, off: int, ts_ns: int) -> UdpRecord | None:
        if len(data) < off + 20:
            self.skipped["short_ip"] += 1
            return None
        ihl = (data[off] & 0x0F) * 4
        total = (data[off + 2] << 8) | data[off + 3]
        if ihl < 20 or len(data) < off + ihl:
            self.skipped["short_ip"] += 1
            return None
        frag = (data[off + 6] << 8) | data[off + 7]
        if frag & 0x3FFF:  # more-fragments flag or non-zero offset
            self.skipped["ip_fragment"] += 1
            return None
        if data[off + 9] != 17:
            self.skipped["not_udp"] += 1
            return None
        src = socket.inet_ntoa(data[off + 12 : off + 16])
        dst = socket.inet_ntoa(data[off + 16 : off + 20])
        end = min(len(data), off + total) if total >= ihl else len(data)
        return self._parse_udp(data, off + ihl, end, src, dst, ts_ns)

    def _parse_ipv6(self, data: bytes, off: int, ts_ns: int) -> UdpRecord | None:
        if len(data) < off + 40:
            self.skipped["short_ip"] += 1
            return None
        payload_len = int.from_bytes(data[off + 4 : off + 6], "big")
        nxt = data[off + 6]
        src = str(ipaddress.IPv6Address(data[off + 8 : off + 24]))  # compressed form, as the filter expects
        dst = str(ipaddress.IPv6Address(data[off + 24 : off + 40]))
        end = min(len(data), off + 40 + payload_len)
        pos = off + 40
        for _ in range(8):  # bounded walk over extension headers
            if nxt in (0, 43, 60):
                if len(data) < pos + 2:
                    self.skipped["short_ip"] += 1
                    return None
                nxt, pos = data[pos], pos + (data[pos + 1] + 1) * 8
            elif nxt == 44:
                self.skipped["ip_fragment"] += 1
                return None
            else:
                break
        if nxt != 17:
            self.skipped["not_udp"] += 1
            return None
        return self._parse_udp(data, pos, end, src, dst, ts_ns)

    def _parse_udp(self, data: bytes, off: int, end: int, src: str, dst: str, ts_ns: int) -> UdpRecord | None:
        if end < off + 8:
            self.skipped["short_udp"] += 1
            return None
        sport = (data[off] << 8) | data[off + 1]
        dport = (data[off + 2] << 8) | data[off + 3]
        length = (data[off + 4] << 8) | data[off + 5]
        if self.udp_port is not None and dport != self.udp_port:
            self.skipped["port_filtered"] += 1
            return None
        if self.src_addr is not None and src != self.src_addr:
            self.skipped["source_filtered"] += 1
            return None
        stop = off + length if 8 <= length <= end - off else end
        if length > end - off:
            self.skipped["udp_truncated"] += 1
        return UdpRecord(ts_ns, bytes(data[off + 8 : stop]), (src, sport), (dst, dport))


def read_udp_payloads(
    path: str | Path, udp_port: int | None = None, src_addr: str | None = None
) -> tuple[list[bytes], list[int]]:
    """All UDP payloads of a capture with their capture times (ns)."""
    payloads: list[bytes] = []
    stamps: list[int] = []
    for block_stamps, block_payloads, _ in PcapReader(path, udp_port, src_addr).blocks():
        payloads += block_payloads
        stamps += block_stamps
    return payloads, stamps


def _checksum16(data: bytes) -> int:
    if len(data) % 2:
        data += b"\0"
    total = sum(struct.unpack(f"!{len(data) // 2}H", data))
    while total >> 16:
        total = (total & 0xFFFF) + (total >> 16)
    return ~total & 0xFFFF


class PcapWriter:
    """Writes UDP datagrams to a classic pcap file (nanosecond timestamps, little-endian).

    Args:
        path: the output file (created or truncated).
        linktype: ``LINKTYPE_ETHERNET`` (default) or ``LINKTYPE_RAW``.

    Use as a context manager, or call ``close()``.
    """

    def __init__(self, path: str | Path, linktype: int = LINKTYPE_ETHERNET) -> None:
        if linktype not in (LINKTYPE_ETHERNET, LINKTYPE_RAW):
            raise ValueError(f"linktype must be {LINKTYPE_ETHERNET} (Ethernet) or {LINKTYPE_RAW} (raw IP)")
        self.linktype = linktype
        self._fh: BinaryIO = Path(path).open("wb")  # noqa: SIM115 (closed by close() / __exit__)
        self._fh.write(struct.pack("<IHHiIII", 0xA1B23C4D, 2, 4, 0, 0, 65535, linktype))
        self._ip_id = 0
        self.records = 0

    def write_udp(
        self,
        payload: bytes,
        ts_ns: int,
        src: tuple[str, int] = ("192.168.1.201", 10000),
        dst: tuple[str, int] = ("192.168.1.100", 2368),
    ) -> None:
        """Append one UDP datagram captured at ``ts_ns`` (ns since the Unix epoch)."""
        if len(payload) > 65_000:
            raise ValueError(f"UDP payload of {len(payload)} bytes is too large")
        src_ip, dst_ip = ipaddress.ip_address(src[0]), ipaddress.ip_address(dst[0])
        if src_ip.version != dst_ip.version:
            raise ValueError("source and destination must both be IPv4 or both IPv6")
        udp_len = 8 + len(payload)
        if src_ip.version == 4:
            pseudo = src_ip.packed + dst_ip.packed + struct.pack("!BBH", 0, 17, udp_len)
        else:
            pseudo = src_ip.packed + dst_ip.packed + struct.pack("!IxxxB", udp_len, 17)
        udp = struct.pack("!HHHH", src[1], dst[1], udp_len, 0) + payload
        checksum = _checksum16(pseudo + udp) or 0xFFFF
        udp = udp[:6] + struct.pack("!H", checksum) + udp[8:]
        if src_ip.version == 4:
            self._ip_id = (self._ip_id + 1) & 0xFFFF
            ip = struct.pack("!BBHHHBBH4s4s", 0x45, 0, 20 + udp_len, self._ip_id, 0x4000, 64, 17, 0,
                             src_ip.packed, dst_ip.packed)  # fmt: skip
            ip = ip[:10] + struct.pack("!H", _checksum16(ip)) + ip[12:]
            ethertype = 0x0800
        else:
            ip = struct.pack("!IHBB16s16s", 6 << 28, udp_len, 17, 64, src_ip.packed, dst_ip.packed)
            ethertype = 0x86DD
        frame = ip + udp
        if self.linktype == LINKTYPE_ETHERNET:
            frame = b"\xff\xff\xff\xff\xff\xff" + b"\x00\x11\x22\x33\x44\x55" + struct.pack("!H", ethertype) + frame
        sec, nsec = divmod(int(ts_ns), 1_000_000_000)
        self._fh.write(struct.pack("<IIII", sec, nsec, len(frame), len(frame)))
        self._fh.write(frame)
        self.records += 1

    def close(self) -> None:
        """Flush and close the file."""
        if not self._fh.closed:
            self._fh.close()

    def __enter__(self) -> PcapWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
