"""The decoder's cached unit directions give the same points whatever the cache holds (warm, full, bypassed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from shared.hesai.decoder import DecodedBatch, DecoderConfig, HesaiDecoder
from shared.hesai.pcap import read_udp_payloads

FIX = Path(__file__).resolve().parents[1] / "fixtures" / "hesai"
CAPTURES = {"qt128": "qt128/qt128_dual_2scans.pcap", "xt32": "xt32/xt32.pcap", "qt64": "qt64/qt64.pcap"}


def _fields(b: DecodedBatch) -> tuple[np.ndarray, ...]:
    return (b.points, b.ring, b.return_id, b.return_index, b.time_ns, b.packet, b.group)


def _assert_same(a: DecodedBatch, b: DecodedBatch) -> None:
    for x, y in zip(_fields(a), _fields(b), strict=True):
        assert x.dtype == y.dtype
        np.testing.assert_array_equal(x, y)


def _decode_fresh(model: str, payloads: list[bytes], stamps: list[int]) -> DecodedBatch:
    return HesaiDecoder(DecoderConfig(model=model)).decode(payloads, stamps)


@pytest.mark.parametrize("model", sorted(CAPTURES))
@pytest.mark.parametrize("max_rows", [None, 300, 40])  # default; full every few batches; smaller than a batch
def test_cached_rows_match_a_fresh_decoder(model: str, max_rows: int | None) -> None:
    payloads, stamps = read_udp_payloads(FIX / CAPTURES[model])
    payloads, stamps = payloads[:600], stamps[:600]
    dec = HesaiDecoder(DecoderConfig(model=model))
    if max_rows is not None:
        dec._unit_max_rows = max_rows  # exercise the reset and the uncached paths on a real capture
    for _ in range(2):  # cold, then warm (the capture repeats its azimuths)
        for i in range(0, len(payloads), 100):
            got = dec.decode(payloads[i : i + 100], stamps[i : i + 100])
            _assert_same(got, _decode_fresh(model, payloads[i : i + 100], stamps[i : i + 100]))
    assert dec._unit_count <= dec._unit_max_rows


def test_motor_speeds_mixed_in_a_batch_use_their_own_rows() -> None:
    payloads, stamps = read_udp_payloads(FIX / CAPTURES["qt128"])
    payloads, stamps = payloads[:64], stamps[:64]
    dec = HesaiDecoder(DecoderConfig(model="qt128"))
    at = dec._layout(payloads[0][11])
    assert at is not None
    mixed = []
    for k, p in enumerate(payloads):  # three motor speeds: the firing-time term moves the azimuths
        b = bytearray(p)
        b[at.motor_speed : at.motor_speed + 2] = (600 + 300 * (k % 3)).to_bytes(2, "little")
        mixed.append(bytes(b))
    whole = dec.decode(mixed, stamps)
    again = dec.decode(mixed, stamps)  # now from the cache
    _assert_same(whole, again)
    one_by_one = [_decode_fresh("qt128", [p], [s]) for p, s in zip(mixed, stamps, strict=True)]
    np.testing.assert_array_equal(whole.points, np.concatenate([b.points for b in one_by_one]))
    np.testing.assert_array_equal(whole.time_ns, np.concatenate([b.time_ns for b in one_by_one]))
    # the speeds really differ in the output: same packet bytes but for the speed give other points
    plain = _decode_fresh("qt128", payloads, stamps)
    assert not np.array_equal(plain.points, whole.points)
