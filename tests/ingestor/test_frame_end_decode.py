"""A frame is decoded as soon as a datagram past its cut arrives: out at once, whatever the batch size, unchanged."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.ingestor.frames import AssemblerConfig
from services.ingestor.pipeline import IngestFrame, Ingestor, IngestorConfig
from shared.hesai.decoder import DecoderConfig, HesaiDecoder
from shared.hesai.pcap import read_udp_payloads

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "hesai"
QT128 = FIX / "qt128" / "qt128_dual_2scans.pcap"


def _feed(
    cfg: IngestorConfig, payloads: list[bytes], stamps: list[int]
) -> tuple[list[tuple[int, IngestFrame]], Ingestor]:
    """Frames with the index of the datagram whose feed returned them (len(payloads) for the flush)."""
    ing = Ingestor(cfg)
    out = [(k, f) for k, (p, t) in enumerate(zip(payloads, stamps, strict=True)) for f in ing.feed(p, t)]
    return out + [(len(payloads), f) for f in ing.flush()], ing


@pytest.mark.parametrize("cut", ["channel", "packet"])
def test_a_frame_comes_out_at_the_datagram_past_its_cut_and_is_unchanged(cut: str) -> None:
    payloads, stamps = read_udp_payloads(QT128)
    assembler = AssemblerConfig(cut=cut, cut_angle_deg=90.0)
    watch = IngestorConfig(clock="sensor", batch_packets=8192, assembler=assembler)
    late = IngestorConfig(clock="sensor", batch_packets=8192, assembler=assembler, decode_at_frame_end=False)
    got, ing = _feed(watch, payloads, stamps)
    ref, _ = _feed(late, payloads, stamps)
    assert [k for k, _ in ref] == [1800] * len(ref)  # without the watch: everything at the flush
    complete = [k for k, f in got if f.complete]
    assert complete and all(k < 1800 for k in complete)  # with it: each complete frame while feeding
    for (_, a), (_, b) in zip(got, ref, strict=True):
        assert (a.stamp_ns, a.n_packets, a.complete) == (b.stamp_ns, b.n_packets, b.complete)
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.time_offset_ns, b.time_offset_ns)
    # out at the first datagram whose raw azimuth passed the cut (plus the channels' largest term for the channel cut)
    margin = ing.decoder.max_azimuth_term_deg() + 1.0 if cut == "channel" else 0.0
    end_cdeg = round((90.0 + margin) * 100)
    az = [ing.decoder.packet_azimuth_cdeg(p) for p in payloads]
    k = complete[0]
    assert az[k - 1] < end_cdeg <= az[k] or (az[k] - end_cdeg) % 36000 < (az[k - 1] - end_cdeg) % 36000 - 18000


def test_packet_azimuth_is_the_decoded_block_azimuth() -> None:
    for model, name in (
        ("qt128", "qt128/qt128_dual_2scans.pcap"),
        ("xt32", "xt32/xt32.pcap"),
        ("qt64", "qt64/qt64.pcap"),
    ):
        payloads, _ = read_udp_payloads(FIX / name)
        dec = HesaiDecoder(DecoderConfig(model=model))
        batch = dec.decode(payloads[:50])
        assert [dec.packet_azimuth_cdeg(p) for p in payloads[:50]] == batch.packets.azimuth_cdeg[:, 0].tolist()
        assert dec.packet_azimuth_cdeg(payloads[0][:-1]) == -1  # not this model's length
        assert dec.packet_azimuth_cdeg(b"\xcd\xdc" + payloads[0][2:]) == -1  # a fault message
        assert dec.packet_azimuth_cdeg(b"") == -1
        assert 0.0 <= dec.max_azimuth_term_deg() < 20.0  # a few degrees of offset, the firing-time shift at 20 Hz


@pytest.mark.parametrize("burst", [1, 37, 200])
def test_bursts_put_a_frame_out_at_the_datagram_feed_does(burst: int) -> None:
    payloads, stamps = read_udp_payloads(QT128)
    cfg = IngestorConfig(clock="sensor", batch_packets=8192)
    one, _ = _feed(cfg, payloads, stamps)
    ing = Ingestor(cfg)
    many: list[tuple[int, IngestFrame]] = []
    for i in range(0, len(payloads), burst):
        many += [(i, f) for f in ing.feed_many(payloads[i : i + burst], stamps[i : i + burst])]
    many += [(len(payloads), f) for f in ing.flush()]
    # each frame from the burst holding the datagram whose feed() put it out
    assert [min(k // burst * burst, len(payloads)) if k < len(payloads) else k for k, _ in one] == [k for k, _ in many]
    for (_, a), (_, b) in zip(one, many, strict=True):
        np.testing.assert_array_equal(a.points, b.points)
