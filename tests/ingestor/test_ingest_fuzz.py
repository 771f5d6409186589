"""Property tests: random and mutated packets and pcaps never raise, and every datagram is accounted for."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.ingestor.pipeline import Ingestor, IngestorConfig
from shared.hesai.decoder import DROP_REASONS, DecoderConfig, HesaiDecoder
from shared.hesai.pcap import PcapError, PcapReader, read_udp_payloads

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "hesai"
PAYLOADS, STAMPS = read_udp_payloads(FIX / "qt128" / "qt128_dual_2scans.pcap")
XT32, _ = read_udp_payloads(FIX / "xt32" / "xt32.pcap")
QT64, _ = read_udp_payloads(FIX / "qt64" / "qt64.pcap")
PCAP_BYTES = (FIX / "qt128" / "qt128_dual_2scans.pcap").read_bytes()[: 24 + 40 * 1185]

FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@st.composite
def mutated_packet(draw: st.DrawFn) -> bytes:
    """A real packet (any model) with random byte changes, truncation or extension."""
    source = draw(st.sampled_from([PAYLOADS, XT32, QT64]))
    p = bytearray(source[draw(st.integers(0, len(source) - 1))])
    for _ in range(draw(st.integers(0, 6))):
        at = draw(st.integers(0, len(p) - 1))
        # bias towards the header and tail, where the parsing decisions are
        if draw(st.booleans()):
            at = draw(st.sampled_from([0, 1, 2, 3, 6, 7, 9, 10, 11, 12, 13, 1066, 1073, 1074, 1076, 1077, 1078, 1082]))
            at = min(at, len(p) - 1)
        p[at] = draw(st.integers(0, 255))
    cut = draw(st.sampled_from([None, None, None, 0, 1, 11, 12, 99, 700, len(p) - 1, len(p) + 5]))
    if cut is not None:
        p = p[:cut] if cut <= len(p) else p + b"\0" * (cut - len(p))
    return bytes(p)


datagrams = st.lists(st.one_of(mutated_packet(), st.binary(max_size=1500)), min_size=1, max_size=40)


@FUZZ
@given(batch=datagrams, model=st.sampled_from(["qt128", "xt32", "qt64"]), crc=st.booleans())
def test_decoder_accounts_for_every_datagram(batch: list[bytes], model: str, crc: bool) -> None:
    dec = HesaiDecoder(DecoderConfig(model=model, verify_crc=crc))
    out = dec.decode(batch, np.arange(len(batch), dtype=np.int64))
    assert out.packets.count + sum(out.drops.values()) == len(batch)
    assert set(out.drops) <= set(DROP_REASONS)
    assert np.isfinite(out.xyz).all()
    assert out.xyz.shape == (out.n_points, 3)
    assert out.n_points == out.ring.shape[0] == out.time_ns.shape[0] == out.packet.shape[0]


@FUZZ
@given(
    chunks=st.lists(st.tuples(datagrams, st.integers(-(10**12), 10**12)), min_size=1, max_size=4),
    cut=st.sampled_from(["channel", "packet"]),
)
def test_pipeline_never_raises_and_counts_drops(chunks: list[tuple[list[bytes], int]], cut: str) -> None:
    ing = Ingestor(IngestorConfig.model_validate({"batch_packets": 16, "assembler": {"cut": cut}}))
    fed = 0
    for batch, shift in chunks:
        for i, p in enumerate(batch):
            ing.feed(p, 10**18 + shift + i)
        fed += len(batch)
        ing.poll(10**18 + shift + 10**10)
    frames = ing.flush()
    c = ing.counters
    assert c.datagrams == fed
    assert c.packets + sum(c.drops.values()) == fed
    for f in frames:
        assert f.points.dtype == np.float32 and f.points.shape[1] == 4
        assert f.time_offset_ns.shape[0] == f.points.shape[0]


@FUZZ
@given(
    n_keep=st.integers(1, 40),
    flips=st.lists(st.tuples(st.integers(0, len(PCAP_BYTES) - 1), st.integers(0, 255)), max_size=12),
    cut=st.integers(0, len(PCAP_BYTES)),
)
def test_mutated_pcaps_never_raise(n_keep: int, flips: list[tuple[int, int]], cut: int) -> None:
    data = bytearray(PCAP_BYTES[: 24 + n_keep * 1185])
    for at, value in flips:
        if at < len(data):
            data[at] = value
    data = data[:cut]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "m.pcap"
        path.write_bytes(bytes(data))
        try:
            reader = PcapReader(path, udp_port=2368)
        except PcapError:
            return
        recs = list(reader)
        assert len(recs) <= reader.records <= n_keep
        ing = Ingestor()
        ing.feed_many([r.payload for r in recs], [r.ts_ns for r in recs])
        ing.flush()
        assert ing.counters.packets + sum(ing.counters.drops.values()) == len(recs)


@FUZZ
@given(data=st.binary(min_size=0, max_size=3000))
def test_random_files_are_rejected_or_read(data: bytes) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "r.pcap"
        path.write_bytes(b"\xd4\xc3\xb2\xa1\x02\x00\x04\x00" + b"\0" * 8 + b"\xff\xff\0\0\x01\0\0\0" + data)
        for _ in PcapReader(path):
            pass
