"""pcap reading (byte orders, resolutions, link layers, VLAN, IPv4 options, IPv6, filters) and writing."""

from __future__ import annotations

import ipaddress
import struct
from pathlib import Path

import pytest

from shared.hesai.pcap import (
    LINKTYPE_ETHERNET,
    LINKTYPE_RAW,
    PcapError,
    PcapReader,
    PcapWriter,
    read_udp_payloads,
)

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "hesai"


def _udp(sport: int, dport: int, payload: bytes) -> bytes:
    return struct.pack("!HHHH", sport, dport, 8 + len(payload), 0) + payload


def _ipv4(src: str, dst: str, body: bytes, options: bytes = b"", flags_frag: int = 0x4000) -> bytes:
    ihl = 5 + len(options) // 4
    head = struct.pack(
        "!BBHHHBBH4s4s", 0x40 | ihl, 0, ihl * 4 + len(body), 1, flags_frag, 64, 17, 0,
        ipaddress.IPv4Address(src).packed, ipaddress.IPv4Address(dst).packed,
    )  # fmt: skip
    return head + options + body


def _ipv6(src: str, dst: str, body: bytes, hop_by_hop: bool = False) -> bytes:
    ext = b""
    nxt = 17
    if hop_by_hop:
        ext = bytes([17, 0]) + b"\x01\x04\x00\x00\x00\x00"  # next=UDP, len 0 (8 bytes), PadN
        nxt = 0
    head = struct.pack(
        "!IHBB16s16s", 6 << 28, len(ext) + len(body), nxt, 64,
        ipaddress.IPv6Address(src).packed, ipaddress.IPv6Address(dst).packed,
    )  # fmt: skip
    return head + ext + body


def _eth(ip: bytes, ethertype: int, vlan: int | None = None) -> bytes:
    mac = b"\x00\x01\x02\x03\x04\x05\x06\x07\x08\x09\x0a\x0b"
    if vlan is not None:
        return mac + struct.pack("!HHH", 0x8100, vlan, ethertype) + ip
    return mac + struct.pack("!H", ethertype) + ip


def _write_pcap(path: Path, frames: list[tuple[int, bytes]], endian: str, nanos: bool, linktype: int = 1) -> None:
    magic = 0xA1B23C4D if nanos else 0xA1B2C3D4
    out = [struct.pack(endian + "IHHiIII", magic, 2, 4, 0, 0, 65535, linktype)]
    for ts_ns, frame in frames:
        sec, rem = divmod(ts_ns, 1_000_000_000)
        frac = rem if nanos else rem // 1000
        out.append(struct.pack(endian + "IIII", sec, frac, len(frame), len(frame)) + frame)
    path.write_bytes(b"".join(out))


@pytest.mark.parametrize("endian", ["<", ">"])
@pytest.mark.parametrize("nanos", [False, True])
def test_reader_handles_byte_orders_resolutions_and_link_layers(tmp_path: Path, endian: str, nanos: bool) -> None:
    ts = 1_600_000_000_123_456_789
    frames = [
        (ts, _eth(_ipv4("10.0.0.2", "10.0.0.1", _udp(10000, 2368, b"plain")), 0x0800)),
        (ts + 1000, _eth(_ipv4("10.0.0.2", "10.0.0.1", _udp(10000, 2368, b"vlan")), 0x0800, vlan=7)),
        (
            ts + 2000,
            _eth(_ipv4("10.0.0.2", "10.0.0.1", _udp(10000, 2368, b"opts"), options=b"\x01\x01\x01\x00"), 0x0800),
        ),
        (ts + 3000, _eth(_ipv6("fe80::2", "fe80::1", _udp(10000, 2368, b"v6"), hop_by_hop=True), 0x86DD)),
        (ts + 4000, _eth(_ipv4("10.0.0.2", "10.0.0.1", _udp(10000, 9999, b"other port")), 0x0800)),
        (ts + 5000, _eth(_ipv4("10.0.0.9", "10.0.0.1", _udp(10000, 2368, b"other source")), 0x0800)),
        (ts + 6000, _eth(b"\x00" * 30, 0x0806)),  # ARP
        (ts + 7000, _eth(_ipv4("10.0.0.2", "10.0.0.1", _udp(1, 2368, b"frag"), flags_frag=0x2000), 0x0800)),
    ]
    path = tmp_path / "c.pcap"
    _write_pcap(path, frames, endian, nanos)
    reader = PcapReader(path)
    recs = list(reader)
    assert [r.payload for r in recs] == [b"plain", b"vlan", b"opts", b"v6", b"other port", b"other source"]
    expected_ts = ts if nanos else ts // 1000 * 1000
    assert recs[0].ts_ns == expected_ts
    assert recs[3].src == ("fe80::2", 10000)
    assert reader.skipped == {"not_ip": 1, "ip_fragment": 1}
    filtered = PcapReader(path, udp_port=2368, src_addr="10.0.0.2")
    assert [r.payload for r in filtered] == [b"plain", b"vlan", b"opts"]
    assert filtered.skipped["port_filtered"] == 1
    assert filtered.skipped["source_filtered"] == 2  # 10.0.0.9 and the IPv6 sender


def test_raw_ip_link_type(tmp_path: Path) -> None:
    path = tmp_path / "raw.pcap"
    _write_pcap(path, [(10**18, _ipv4("1.2.3.4", "5.6.7.8", _udp(1, 2, b"x")))], "<", False, linktype=101)
    assert [r.payload for r in PcapReader(path)] == [b"x"]


def test_truncated_file_stops_cleanly(tmp_path: Path) -> None:
    data = (FIX / "qt128" / "qt128_dual_2scans.pcap").read_bytes()
    path = tmp_path / "cut.pcap"
    path.write_bytes(data[: 24 + 10 * 1185 + 600])  # ten whole records and half of the eleventh
    reader = PcapReader(path)
    assert len(list(reader)) == 10
    assert reader.skipped == {"truncated": 1}


def test_rejects_non_pcap_and_pcapng(tmp_path: Path) -> None:
    bad = tmp_path / "x.pcap"
    bad.write_bytes(b"\x0a\x0d\x0d\x0a" + b"\0" * 40)
    with pytest.raises(PcapError, match="pcapng"):
        PcapReader(bad)
    bad.write_bytes(b"hello world, not a capture at all")
    with pytest.raises(PcapError, match="not a pcap"):
        PcapReader(bad)
    bad.write_bytes(b"\xd4\xc3")
    with pytest.raises(PcapError):
        PcapReader(bad)


@pytest.mark.parametrize("linktype", [LINKTYPE_ETHERNET, LINKTYPE_RAW])
def test_writer_round_trips_the_real_capture(tmp_path: Path, linktype: int) -> None:
    payloads, stamps = read_udp_payloads(FIX / "qt128" / "qt128_dual_2scans.pcap")
    out = tmp_path / "w.pcap"
    with PcapWriter(out, linktype) as w:
        for p, t in zip(payloads, stamps, strict=True):
            w.write_udp(p, t)
        w.write_udp(b"v6", 5, src=("::1", 1), dst=("::2", 2368))
    recs = list(PcapReader(out, udp_port=2368))
    assert [r.payload for r in recs[:-1]] == payloads
    assert [r.ts_ns for r in recs[:-1]] == stamps
    assert recs[0].src == ("192.168.1.201", 10000) and recs[0].dst == ("192.168.1.100", 2368)
    assert recs[-1].src == ("::1", 1)


def test_writer_rejects_mixed_address_families(tmp_path: Path) -> None:
    with PcapWriter(tmp_path / "x.pcap") as w, pytest.raises(ValueError, match="IPv4 or both IPv6"):
        w.write_udp(b"x", 0, src=("::1", 1), dst=("1.2.3.4", 2))


def test_records_are_the_same_whatever_the_read_block_size(monkeypatch: pytest.MonkeyPatch) -> None:
    """Records straddling the reads are joined: tiny blocks give the same records and counts as the defaults."""
    import shared.hesai.pcap as pcap

    path = FIX / "qt128" / "qt128_dual_2scans.pcap"
    whole = [(r.ts_ns, r.payload, r.src, r.dst) for r in PcapReader(path)]
    monkeypatch.setattr(pcap, "_FIRST_BLOCK_BYTES", 100)  # smaller than one record
    monkeypatch.setattr(pcap, "_BLOCK_BYTES", 1500)  # about one record
    reader = PcapReader(path)
    assert [(r.ts_ns, r.payload, r.src, r.dst) for r in reader] == whole
    assert reader.records == len(whole) == 1800 and not reader.skipped
    blocks = list(PcapReader(path).blocks())
    assert len(blocks) > 100
    assert [p for _, payloads, _ in blocks for p in payloads] == [w[1] for w in whole]
    assert all(addrs is None for _, _, addrs in blocks)


def _edge_case_frames(ts: int) -> list[tuple[int, bytes]]:
    """IPv4/UDP records on the short path's edges: lengths that disagree, short headers, filters."""
    good = _ipv4("10.0.0.2", "10.0.0.1", _udp(10000, 2368, b"payload"))
    udp_long = bytearray(good)
    udp_long[24:26] = struct.pack("!H", 8 + 50)  # the UDP length claims more than the frame holds
    udp_tiny = bytearray(good)
    udp_tiny[24:26] = struct.pack("!H", 3)  # a UDP length below its own header: the rest of the frame is kept
    ip_short = bytearray(good)
    ip_short[2:4] = struct.pack("!H", 20 + 8 + 3)  # the IP total length ends inside the payload
    ip_tiny = bytearray(good)
    ip_tiny[2:4] = struct.pack("!H", 4)  # an IP total length below its header: ignored
    frames = [
        good,
        bytes(udp_long),
        bytes(udp_tiny),
        bytes(ip_short),
        bytes(ip_tiny),
        good + b"\0" * 12,  # Ethernet padding after the datagram
        good[:25],  # ends inside the UDP header
        good[:12],  # ends inside the IP header
        _ipv4("10.0.0.9", "10.0.0.1", _udp(10000, 2368, b"other source")),
        _ipv4("10.0.0.2", "10.0.0.1", _udp(10000, 9999, b"other port")),
        _ipv4("10.0.0.2", "10.0.0.1", _udp(1, 2368, b"frag"), flags_frag=0x2001),
    ]
    return [(ts + k * 1000, _eth(f, 0x0800)) for k, f in enumerate(frames)]


@pytest.mark.parametrize("filters", [(None, None), (2368, "10.0.0.2"), (None, "fe80::2")])
def test_the_ipv4_short_path_agrees_with_the_general_parser(
    tmp_path: Path, filters: tuple[int | None, str | None]
) -> None:
    path = tmp_path / "edges.pcap"
    frames = _edge_case_frames(1_600_000_000_000_000_000)
    _write_pcap(path, frames, "<", True)
    port, source = filters
    reader = PcapReader(path, udp_port=port, src_addr=source)
    got = [(r.ts_ns, r.payload, r.src, r.dst) for r in reader]
    general = PcapReader(path, udp_port=port, src_addr=source)  # each record through the general parser alone
    expected = [
        (r.ts_ns, r.payload, r.src, r.dst)
        for r in (general._parse_frame(frame, ts) for ts, frame in frames)
        if r is not None
    ]
    assert got == expected
    assert reader.skipped == general.skipped
    if port is None and source is None:
        assert [g[1] for g in got] == [b"payload"] * 3 + [b"pay"] + [b"payload"] * 2 + [b"other source", b"other port"]
        assert reader.skipped == {"udp_truncated": 2, "short_udp": 1, "short_ip": 1, "ip_fragment": 1}
