"""Building and encoding TrackFrames: the fast paths give the same tracks and bytes as validation and the recursive
conversion did."""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from pydantic import ValidationError

from services.tracker.core import TrackOutput
from services.tracker.output import track_message
from shared.codec import CodecError, _dump, _to_wire, decode, encode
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


def _output(**over: Any) -> TrackOutput:
    base: dict[str, Any] = {
        "id": 7,
        "state": "lost",
        "box": (1.0, 2.0, 0.85, 0.5, 0.6, 1.7, -0.3),
        "velocity_mps": (0.5, -0.25),
        "acceleration_mps2": (0.0, 0.125),
        "score": 0.5,
        "age_s": 4.0,
        "hits": 12,
        "since_update_s": 0.2,
    }
    return TrackOutput(**{**base, **over})


def _validated(o: TrackOutput, sensors: list[str]) -> Track:
    return Track(
        id=o.id,
        state=TrackState(o.state),
        box=o.box,
        velocity_mps=o.velocity_mps,
        acceleration_mps2=o.acceleration_mps2,
        score=o.score,
        age_s=max(0.0, o.age_s),
        hits=o.hits,
        since_update_s=max(0.0, o.since_update_s),
        sensors=sensors,
    )


@pytest.mark.parametrize(
    "over",
    [{}, {"state": "active"}, {"age_s": -1e-12, "since_update_s": -0.0}, {"score": 1.0}, {"score": 0.0}, {"id": 0}],
)
def test_track_message_equals_the_validated_track(over: dict[str, Any]) -> None:
    o = _output(**over)
    built, ref = track_message(o, ["lidar1"]), _validated(o, ["lidar1"])
    assert built == ref
    assert encode(TrackFrame(site="s", stamp_ns=1, tracks=[built])) == encode(
        TrackFrame(site="s", stamp_ns=1, tracks=[ref])
    )


@pytest.mark.parametrize(
    "over",
    [
        {"box": (float("nan"), 2.0, 0.85, 0.5, 0.6, 1.7, 0.0)},
        {"velocity_mps": (float("inf"), 0.0)},
        {"score": 1.5},
        {"score": float("nan")},
        {"id": -1},
        {"hits": -2},
    ],
)
def test_track_message_refuses_what_the_contract_refuses(over: dict[str, Any]) -> None:
    with pytest.raises(ValidationError):
        track_message(_output(**over), [])


def test_a_forged_array_shape_is_a_codec_error() -> None:
    """2**32 x 2**32 elements wrap to 0 in an int64 product; the element count must not."""
    frame = TrackFrame(site="s", stamp_ns=1)
    body = msgpack.unpackb(encode(frame), raw=False)
    body["tracks"] = {"__nd__": True, "dtype": "<f8", "shape": [2**32, 2**32], "data": b""}
    with pytest.raises(CodecError, match="exceeds the limit"):
        decode(msgpack.packb(body, use_bin_type=True), TrackFrame)
