"""Codec: random messages round-trip; corrupted, truncated, oversized and wrong-version payloads are rejected."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from shared import codec
from shared.codec import CodecError, decode, decode_any, encode
from shared.messages import (
    DetectionFrame,
    Event,
    Health,
    Occupancy,
    PointFrame,
    SensorHealth,
    Track,
    TrackFrame,
)

names = st.from_regex(r"\A[A-Za-z0-9_-]{1,12}\Z")
stamps = st.integers(min_value=0, max_value=2**63 - 1)
finite32 = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False, width=32)


@st.composite
def point_frames(draw: st.DrawFn) -> PointFrame:
    n = draw(st.integers(0, 300))
    pts = draw(hnp.arrays(np.float32, (n, 4), elements=finite32))
    with_extra = draw(st.booleans())
    return PointFrame(
        site=draw(names),
        sensor=draw(names),
        seq=draw(st.integers(0, 2**40)),
        stamp_ns=draw(stamps),
        received_ns=draw(stamps),
        replay=draw(st.booleans()),
        model="qt128",
        points=pts,
        time_offset_ns=draw(hnp.arrays(np.uint32, (n,))) if with_extra else None,
        ring=draw(hnp.arrays(np.uint16, (n,))) if with_extra else None,
        return_id=draw(hnp.arrays(np.uint8, (n,))) if with_extra else None,
    )


@st.composite
def detection_frames(draw: st.DrawFn) -> DetectionFrame:
    m = draw(st.integers(0, 40))
    boxes = draw(hnp.arrays(np.float32, (m, 7), elements=st.floats(0, 50, width=32)))
    scores = draw(hnp.arrays(np.float32, (m,), elements=st.floats(0, 1, width=32)))
    d = draw(st.sampled_from([None, 8, 32]))
    feats = None if d is None else draw(hnp.arrays(np.float32, (m, d), elements=finite32))
    offsets = draw(st.one_of(st.none(), hnp.arrays(np.uint32, (m,))))
    return DetectionFrame(
        site=draw(names),
        sensor=draw(names),
        seq=draw(st.integers(0, 10**9)),
        stamp_ns=draw(stamps),
        detector="geometric",
        boxes=boxes,
        scores=scores,
        features=feats,
        time_offset_ns=offsets,
        received_ns=draw(stamps),
        inference_ms=draw(st.floats(0, 1e4)),
    )


tracks = st.builds(
    Track,
    id=st.integers(0, 2**40),
    state=st.sampled_from(["candidate", "active", "lost"]),
    box=st.tuples(*[st.floats(-100, 100)] * 7),
    velocity_mps=st.tuples(st.floats(-10, 10), st.floats(-10, 10)),
    acceleration_mps2=st.tuples(st.floats(-10, 10), st.floats(-10, 10)),
    score=st.floats(0, 1),
    age_s=st.floats(0, 1e6),
    hits=st.integers(0, 10**6),
    since_update_s=st.floats(0, 1e3),
    sensors=st.lists(names, max_size=3),
)
track_frames = st.builds(
    TrackFrame, site=names, stamp_ns=stamps, seq=st.integers(0, 10**9), tracks=st.lists(tracks, max_size=10)
)
occupancies = st.builds(
    Occupancy,
    site=names,
    stamp_ns=stamps,
    zone=names,
    count=st.integers(0, 1000),
    track_ids=st.lists(st.integers(0, 10**6), max_size=5),
)
events = st.builds(
    Event,
    site=names,
    stamp_ns=stamps,
    kind=st.sampled_from(["zone_enter", "line_cross"]),
    line=st.one_of(st.none(), names),
    direction=st.sampled_from([None, "in", "out"]),
)
healths = st.builds(
    Health,
    site=names,
    stamp_ns=stamps,
    service=names,
    instance=names,
    status=st.sampled_from(["ok", "degraded", "down"]),
    rates=st.dictionaries(names, st.floats(0, 1e6), max_size=3),
    drops=st.dictionaries(names, st.integers(0, 10**6), max_size=3),
    sensors=st.dictionaries(names, st.builds(SensorHealth, fault_codes=st.lists(st.integers(0, 255))), max_size=2),
)
any_message = st.one_of(point_frames(), detection_frames(), track_frames, occupancies, events, healths)


def assert_same(a: object, b: object) -> None:
    assert type(a) is type(b)
    for name in type(a).model_fields:  # type: ignore[attr-defined]
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            assert isinstance(y, np.ndarray) and x.dtype == y.dtype and x.shape == y.shape
            assert np.array_equal(x, y)
        else:
            assert x == y, name


@settings(max_examples=150, suppress_health_check=[HealthCheck.too_slow], deadline=None)
@given(any_message)
def test_random_messages_round_trip(msg: object) -> None:
    payload = encode(msg)  # type: ignore[arg-type]
    assert_same(decode(payload, type(msg)), msg)  # type: ignore[arg-type]
    assert_same(decode_any(payload), msg)


@settings(max_examples=300, deadline=None)
@given(point_frames(), st.data())
def test_corrupted_payloads_raise_codec_error_only(msg: PointFrame, data: st.DataObject) -> None:
    payload = bytearray(encode(msg))
    n = data.draw(st.integers(1, 8))
    for _ in range(n):
        i = data.draw(st.integers(0, len(payload) - 1))
        payload[i] = data.draw(st.integers(0, 255))
    try:
        out = decode_any(bytes(payload))
    except CodecError:
        return
    # A mutation that still decodes must still be a valid message.
    assert type(out).model_validate(out.model_dump())  # type: ignore[attr-defined]


@settings(max_examples=100, deadline=None)
@given(point_frames(), st.data())
def test_truncated_payloads_are_rejected(msg: PointFrame, data: st.DataObject) -> None:
    payload = encode(msg)
    cut = data.draw(st.integers(0, len(payload) - 1))
    with pytest.raises(CodecError):
        decode(payload[:cut], PointFrame)


@given(st.binary(max_size=200))
def test_garbage_is_rejected(blob: bytes) -> None:
    try:
        decode_any(blob)
    except CodecError:
        pass
    else:  # pragma: no cover - would mean random bytes formed a valid message
        pytest.fail("random bytes decoded as a message")


def _frame(n: int = 10) -> PointFrame:
    return PointFrame(
        site="hq",
        sensor="s1",
        seq=0,
        stamp_ns=1,
        received_ns=1,
        model="qt128",
        points=np.zeros((n, 4), np.float32),
    )


def _body(msg: PointFrame) -> dict:
    return msgpack.unpackb(encode(msg), raw=False)


def test_wrong_version_is_rejected() -> None:
    body = _body(_frame())
    body["v"] = 2
    with pytest.raises(CodecError, match="version"):
        decode(msgpack.packb(body, use_bin_type=True), PointFrame)


def test_wrong_type_is_rejected() -> None:
    with pytest.raises(CodecError, match="expected a TrackFrame"):
        decode(encode(_frame()), TrackFrame)


def test_unknown_field_is_rejected() -> None:
    body = _body(_frame())
    body["colour"] = "red"
    with pytest.raises(CodecError, match="colour"):
        decode(msgpack.packb(body, use_bin_type=True), PointFrame)


def test_oversized_payload_is_rejected(monkeypatch: pytest.MonkeyPatch) -> None:
    payload = encode(_frame(1000))
    monkeypatch.setattr(codec, "MAX_PAYLOAD_BYTES", len(payload) - 1)
    with pytest.raises(CodecError, match="exceeds"):
        decode(payload, PointFrame)


def test_shape_and_byte_length_must_agree() -> None:
    body = _body(_frame())
    body["points"]["shape"] = [11, 4]
    with pytest.raises(CodecError, match="bytes"):
        decode(msgpack.packb(body, use_bin_type=True), PointFrame)


def test_wrong_dtype_is_rejected() -> None:
    body = _body(_frame())
    body["points"]["dtype"] = "<f8"
    body["points"]["shape"] = [5, 4]
    with pytest.raises(CodecError, match="dtype"):
        decode(msgpack.packb(body, use_bin_type=True), PointFrame)


def test_object_dtype_and_pickles_are_refused() -> None:
    body = _body(_frame())
    body["points"]["dtype"] = "|O"
    with pytest.raises(CodecError, match="not allowed"):
        decode(msgpack.packb(body, use_bin_type=True), PointFrame)
    ext = msgpack.packb({"type": "PointFrame", "x": msgpack.ExtType(42, b"\x80\x04pickle")}, use_bin_type=True)
    with pytest.raises(CodecError, match="extension"):
        decode_any(ext)


def test_nan_boxes_are_rejected() -> None:
    det = DetectionFrame(
        site="hq",
        sensor="s1",
        seq=0,
        stamp_ns=1,
        detector="g",
        boxes=np.zeros((2, 7), np.float32),
        scores=np.zeros(2, np.float32),
        received_ns=1,
        inference_ms=1.0,
    )
    body = msgpack.unpackb(encode(det), raw=False)
    bad = np.zeros((2, 7), np.float32)
    bad[1, 2] = np.nan
    body["boxes"]["data"] = bad.tobytes()
    with pytest.raises(CodecError, match="NaN"):
        decode(msgpack.packb(body, use_bin_type=True), DetectionFrame)


def test_scores_must_be_probabilities() -> None:
    with pytest.raises(ValueError, match="probabilities"):
        DetectionFrame(
            site="hq",
            sensor="s1",
            seq=0,
            stamp_ns=1,
            detector="g",
            boxes=np.zeros((1, 7), np.float32),
            scores=np.array([3.5], np.float32),
            received_ns=1,
            inference_ms=1.0,
        )


def test_box_time_offsets_must_match_the_boxes() -> None:
    common = dict(site="hq", sensor="s1", seq=0, stamp_ns=1, detector="g", received_ns=1, inference_ms=1.0)
    boxes, scores = np.zeros((2, 7), np.float32), np.zeros(2, np.float32)
    for bad in (np.zeros(3, np.uint32), np.zeros(2, np.float32)):
        with pytest.raises(ValueError, match="time_offset_ns"):
            DetectionFrame(boxes=boxes, scores=scores, time_offset_ns=bad, **common)  # type: ignore[arg-type]


def test_big_frame_round_trips_as_raw_bytes() -> None:
    pts = np.random.default_rng(1).normal(size=(115_000, 4)).astype(np.float32)
    msg = PointFrame(site="hq", sensor="s1", seq=3, stamp_ns=1, received_ns=1, model="qt128", points=pts)
    payload = encode(msg)
    assert len(payload) < pts.nbytes + 1024, "arrays must travel as raw bytes, not lists"
    assert np.array_equal(decode(payload, PointFrame).points, pts)
