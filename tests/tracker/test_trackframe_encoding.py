"""The TrackFrame encoder packs plain values natively: the bytes must equal the recursive conversion's."""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np
from hypothesis import HealthCheck, given, settings

from shared.codec import _dump, _to_wire, decode, encode
from shared.messages import Message, Track, TrackFrame, TrackState
from tests.foundation.test_codec import any_message


def _reference_bytes(message: Message) -> bytes:
    """The wire bytes as the codec built them before: every value converted by ``_dump`` / ``_to_wire`` first."""
    body: dict[str, Any] = _to_wire(_dump({name: getattr(message, name) for name in type(message).model_fields}))
    body["type"] = type(message).__name__
    return bytes(msgpack.packb(body, use_bin_type=True))


@settings(max_examples=200, suppress_health_check=[HealthCheck.too_slow], deadline=None)
@given(any_message)
def test_encoded_bytes_equal_the_recursive_conversion(msg: Message) -> None:
    assert encode(msg) == _reference_bytes(msg)


def test_numpy_scalars_and_enums_encode_as_before() -> None:
    track = Track(
        id=3,
        state=TrackState.ACTIVE,
        box=(1.0, -2.5, 0.85, 0.5, 0.6, 1.7, 3.1),
        velocity_mps=(0.25, -1e-9),
        acceleration_mps2=(0.0, -0.0),
        score=0.75,
        age_s=12.5,
        hits=40,
        since_update_s=0.0,
        sensors=["lidar0", "lidar7"],
    )
    frame = TrackFrame(site="hq", stamp_ns=np.int64(1_700_000_000_000_000_000), seq=5, tracks=[track, track])
    payload = encode(frame)
    assert payload == _reference_bytes(frame)
    assert decode(payload, TrackFrame) == frame
