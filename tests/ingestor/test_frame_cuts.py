"""The frame assembler's channel cut against a brute-force reference, for any cut angle, batching and loss."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.ingestor.frames import AssemblerConfig, FrameAssembler
from shared.hesai.decoder import DecodedBatch, HesaiDecoder
from shared.hesai.pcap import read_udp_payloads

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "hesai"
PAYLOADS, STAMPS = read_udp_payloads(FIX / "qt128" / "qt128_dual_2scans.pcap")
DECODER = HesaiDecoder()


def _reference_scan_sizes(keep: list[int], cut_deg: float) -> list[int]:
    """Points per scan from the full grid: a channel's scan id counts the wraps of its shifted azimuth."""
    return np.bincount(_reference_scan_ids(keep, cut_deg)[1]).tolist()


def _reference_scan_ids(keep: list[int], cut_deg: float) -> tuple[DecodedBatch, npt.NDArray[np.int64]]:
    """The whole capture decoded at once, and each point's scan id (as in ``_reference_scan_sizes``)."""
    batch = DECODER.decode([PAYLOADS[i] for i in keep], [STAMPS[i] for i in keep])
    az = batch.firing_azimuth_deg.reshape(-1, 128) - cut_deg
    az[az <= 0] += 360.0
    crossed = np.zeros_like(az, dtype=np.int64)
    crossed[1:] = (az[:-1] - az[1:]) > 180.0
    first = az[0]
    start = np.zeros(128, np.int64)
    if ((first <= 90) | (first >= 270)).all() and (first <= 180).any() and not (first <= 180).all():
        start = (first <= 180).astype(np.int64)
    scan = start + np.cumsum(crossed, axis=0)
    sid = scan[batch.packet.astype(np.int64) * batch.n_groups + batch.group, batch.ring]
    return batch, sid


@pytest.mark.parametrize("batch", [1, 7, 128, 970, 1800])
@pytest.mark.parametrize("cut", [0.0, 200.5])
def test_channel_cut_frames_hold_the_reference_points_in_order(cut: float, batch: int) -> None:
    """Point for point, whichever way a batch is split (a run of whole rows or point by point)."""
    keep = list(range(len(PAYLOADS)))
    whole, sid = _reference_scan_ids(keep, cut)
    asm = FrameAssembler(128, AssemblerConfig(cut="channel", cut_angle_deg=cut))
    frames = []
    for k in range(0, len(keep), batch):
        part = keep[k : k + batch]
        frames += asm.push(DECODER.decode([PAYLOADS[i] for i in part], [STAMPS[i] for i in part]))
    frames += asm.flush()
    got = [f for f in frames if f.n_points]
    expected = [s for s in range(int(sid.max()) + 1) if (sid == s).any()]
    assert len(got) == len(expected)
    for frame, s in zip(got, expected, strict=True):
        pick = sid == s
        assert np.array_equal(frame.points, whole.points[pick])
        assert np.array_equal(frame.ring, whole.ring[pick])
        assert np.array_equal(frame.time_ns, whole.time_ns[pick])
        assert np.array_equal(frame.return_index, whole.return_index[pick])


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    cut=st.sampled_from([0.0, 5.0, 90.0, 200.5, 359.0]),
    batch=st.integers(1, 700),
    drop_start=st.integers(0, 1700),
    drop_len=st.sampled_from([0, 1, 3, 40]),
)
def test_channel_cut_matches_the_brute_force_reference(cut: float, batch: int, drop_start: int, drop_len: int) -> None:
    keep = [i for i in range(len(PAYLOADS)) if not drop_start <= i < drop_start + drop_len]
    expected = _reference_scan_sizes(keep, cut)
    asm = FrameAssembler(128, AssemblerConfig(cut="channel", cut_angle_deg=cut))
    frames = []
    for k in range(0, len(keep), batch):
        part = keep[k : k + batch]
        frames += asm.push(DECODER.decode([PAYLOADS[i] for i in part], [STAMPS[i] for i in part]))
    frames += asm.flush()
    got = [f.n_points for f in frames]
    # the reference has no entries for leading scan ids that got no points; compare the non-empty scans
    assert [n for n in got if n] == [n for n in expected if n]


@pytest.mark.parametrize("cut", [0.0, 123.4])
def test_every_scan_spans_one_turn_from_the_cut(cut: float) -> None:
    asm = FrameAssembler(128, AssemblerConfig(cut="channel", cut_angle_deg=cut))
    decoder = HesaiDecoder()
    frames = asm.push(decoder.decode(PAYLOADS, STAMPS)) + asm.flush()
    full = [f for f in frames if f.complete]
    assert len(full) == 1
    # in the Hesai frame the azimuth is atan2(x, y), clockwise from +y; in the sensor frame it is atan2(-y, x)
    az = np.degrees(np.arctan2(-full[0].xyz[:, 1], full[0].xyz[:, 0])) % 360.0
    rel = (az - cut) % 360.0
    # the scan starts just after the cut and ends just before it (each channel cuts on its own azimuth)
    assert rel[:200].max() < 6.0
    assert rel[-200:].min() > 354.0
    assert full[0].n_packets >= 900
