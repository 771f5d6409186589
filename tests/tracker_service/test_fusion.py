"""Cross-sensor fusion, the slot reorder buffer and tracker checkpoints."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.tracker.checkpoint import (
    CheckpointError,
    decode_checkpoint,
    encode_checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from services.tracker.core import Tracker
from services.tracker.fusion import (
    REPHASE_MIN_SLOTS,
    SensorFrame,
    SlotBuffer,
    best_phase_ns,
    fuse,
    phase_spread_ns,
)
from shared.detections import Detections

MS = 1_000_000


def frame(
    sensor: str,
    xy: list[tuple[float, float]],
    stamp_ns: int = 0,
    received_ns: int = 0,
    scores: list[float] | None = None,
    offsets_ms: list[float] | None = None,
) -> SensorFrame:
    boxes = np.array([[x, y, 0.85, 0.5, 0.6, 1.7, 0.0] for x, y in xy], dtype=np.float32).reshape(-1, 7)
    s = np.array(scores if scores is not None else [0.8] * len(xy), dtype=np.float32)
    offsets = None if offsets_ms is None else (np.array(offsets_ms) * MS).astype(np.uint32)
    return SensorFrame(sensor, 0, stamp_ns, received_ns, Detections(boxes, s, offsets_ns=offsets))


def test_duplicates_across_sensors_merge_but_neighbours_of_one_sensor_do_not() -> None:
    a = frame("a", [(0.0, 0.0), (0.4, 0.0), (5.0, 5.0)], scores=[0.9, 0.6, 0.7])
    b = frame("b", [(0.05, 0.02), (0.45, -0.03), (9.0, 9.0)], scores=[0.5, 0.8, 0.7])
    f = fuse([b, a], merge_distance_m=0.3)
    assert f.boxes.shape == (4, 7) and f.merged == 2
    by_x = {round(float(x), 1): s for x, s in zip(f.boxes[:, 0], f.sensors, strict=True)}
    assert by_x[0.0] == ["a", "b"] and by_x[0.4] == ["a", "b"]
    assert by_x[5.0] == ["a"] and by_x[9.0] == ["b"]
    # Score-weighted centre, larger score kept.
    first = int(np.argmin(np.abs(f.boxes[:, 0])))
    assert f.boxes[first, 0] == pytest.approx((0.0 * 0.9 + 0.05 * 0.5) / 1.4, abs=1e-6)
    assert f.scores[first] == pytest.approx(0.9, abs=1e-6)


def test_no_merge_with_zero_distance_and_bad_input() -> None:
    f = fuse([frame("a", [(0.0, 0.0)]), frame("b", [(0.0, 0.0)])], merge_distance_m=0.0)
    assert f.boxes.shape[0] == 2
    with pytest.raises(ValueError, match="merge_distance_m"):
        fuse([], -1.0)
    assert fuse([], 0.5).boxes.shape == (0, 7)


def test_features_kept_only_when_every_frame_has_them() -> None:
    a = frame("a", [(0.0, 0.0)])
    b = frame("b", [(0.1, 0.0)])
    fa = SensorFrame("a", 0, 0, 0, a.detections.with_(features=np.array([[1.0, 0.0]], dtype=np.float32)))
    fb = SensorFrame("b", 0, 0, 0, b.detections.with_(features=np.array([[0.0, 1.0]], dtype=np.float32)))
    both = fuse([fa, fb], 0.5)
    assert both.features is not None and np.allclose(np.linalg.norm(both.features, axis=1), 1.0)
    assert fuse([fa, b], 0.5).features is None


def test_slot_released_when_every_expected_sensor_delivered() -> None:
    buf = SlotBuffer(period_ns=100 * MS, window_ns=30 * MS)
    buf.push(frame("a", [], stamp_ns=1000 * MS + 5 * MS, received_ns=0))
    assert buf.pop_ready(1 * MS, {"a", "b"}) == []
    buf.push(frame("b", [], stamp_ns=1000 * MS + 40 * MS, received_ns=2 * MS))
    out = buf.pop_ready(2 * MS, {"a", "b"})
    assert [sorted(f.sensor for f in slot) for slot in out] == [["a", "b"]]


def test_window_bounds_the_wait_and_late_frames_are_counted() -> None:
    buf = SlotBuffer(period_ns=100 * MS, window_ns=30 * MS)
    buf.push(frame("a", [], stamp_ns=1000 * MS, received_ns=0))
    buf.push(frame("a", [], stamp_ns=1100 * MS, received_ns=100 * MS))  # next slot begins
    assert buf.pop_ready(110 * MS, {"a", "b"}) == []  # b may still come for slot 10
    out = buf.pop_ready(131 * MS, {"a", "b"})  # window over: slot 10 goes without b
    assert len(out) == 1 and [f.sensor for f in out[0]] == ["a"]
    assert not buf.push(frame("b", [], stamp_ns=1040 * MS, received_ns=140 * MS))
    assert buf.late == 1
    # A dead sensor never blocks: the lone slot times out after one period plus the window.
    assert buf.pop_ready(229 * MS, {"a", "b"}) == []
    assert len(buf.pop_ready(231 * MS, {"a", "b"})) == 1


def test_best_phase_sits_in_the_largest_gap() -> None:
    assert best_phase_ns([99 * MS, 15 * MS], 100 * MS) == (57 * MS, 16 * MS)
    assert best_phase_ns([5 * MS], 100 * MS) == (55 * MS, 0)
    assert best_phase_ns([30 * MS, 30 * MS, 30 * MS], 100 * MS) == (80 * MS, 0)
    assert best_phase_ns([], 100 * MS) == (0, 0)
    assert best_phase_ns([10 * MS, 20 * MS, 60 * MS], 100 * MS) == (85 * MS, 50 * MS)
    # the spread within a slot and the nearest phase's distance to the boundary
    assert phase_spread_ns([99 * MS, 15 * MS], 0, 100 * MS) == (84 * MS, 1 * MS)
    assert phase_spread_ns([99 * MS, 15 * MS], 57 * MS, 100 * MS) == (16 * MS, 42 * MS)


def released_pairs(buf: SlotBuffer, stamps: list[tuple[str, int]], expected: set[str]) -> list[list[tuple[str, int]]]:
    """Feed frames (sensor, stamp ms) arriving 50 ms after their stamp, popping after each; the released slots."""
    out = []
    for sensor, stamp_ms in stamps:
        buf.push(frame(sensor, [], stamp_ns=stamp_ms * MS, received_ns=(stamp_ms + 50) * MS))
        for slot in buf.pop_ready((stamp_ms + 50) * MS, expected):
            out.append(sorted((f.sensor, f.stamp_ns // MS) for f in slot))
    return out


def test_slots_follow_two_groups_of_sensors_at_other_phases() -> None:
    # Group a sweeps at 99 ms of each period, group b at 15 ms: the scans of one instant are a's at n*100+99 and
    # b's 16 ms later, in the next epoch period.
    stamps = [(s, n * 100 + (99 if s == "a" else 115)) for n in range(10, 40) for s in ("a", "b")]
    epoch = released_pairs(SlotBuffer(100 * MS, 30 * MS, phase="epoch"), stamps, {"a", "b"})
    follow_buf = SlotBuffer(100 * MS, 30 * MS)
    follow = released_pairs(follow_buf, stamps, {"a", "b"})
    # epoch slots pair b's scan with a's of 84 ms later; following the phases pairs the scans 16 ms apart
    assert all(b - a == -84 for (_, a), (_, b) in epoch[1:-1])
    assert follow_buf.rephased == 1 and 15 * MS < follow_buf.phase_ns < 99 * MS  # in the gap between the groups
    assert all(b - a == 16 for (_, a), (_, b) in follow[1:])
    assert follow_buf.late == 0 and follow_buf.superseded == 0


def test_phase_locked_sensors_on_an_epoch_boundary_stay_in_one_slot() -> None:
    # two phase-locked sensors whose stamps jitter by +-0.3 ms around a multiple of the period
    jitter = [0.3, -0.3, 0.1, -0.2, 0.25, -0.1]
    stamps = [(s, n * 100 + jitter[(n + k) % len(jitter)]) for n in range(10, 40) for k, s in enumerate("ab")]
    for phase, whole in (("epoch", False), ("sensors", True)):
        buf = SlotBuffer(100 * MS, 30 * MS, phase=phase)
        out = []
        for sensor, stamp_ms in stamps:
            buf.push(frame(sensor, [], stamp_ns=int(stamp_ms * MS), received_ns=int((stamp_ms + 50) * MS)))
            out += buf.pop_ready(int((stamp_ms + 50) * MS), {"a", "b"})
        pairs = [len(slot) == 2 for slot in out[1:]]
        assert all(pairs) is whole, (phase, pairs)
        if whole:
            assert buf.superseded == 0 and buf.late == 0


def test_rephasing_keeps_buffered_frames_and_the_late_cut_off() -> None:
    buf = SlotBuffer(100 * MS, 1000 * MS, phase="sensors")
    buf.mark_released(9)  # released up to 1000 ms
    assert buf.released_until_ns == 1000 * MS
    assert not buf.push(frame("a", [], stamp_ns=999 * MS, received_ns=0))
    assert buf.push(frame("a", [], stamp_ns=1099 * MS, received_ns=1 * MS))
    assert buf.push(frame("b", [], stamp_ns=1115 * MS, received_ns=2 * MS))
    out = buf.pop_ready(3 * MS, {"a", "b"})  # a at 99, b at 15: the boundary moves to 57, one slot holds both
    assert buf.phase_ns == 57 * MS
    assert [sorted(f.stamp_ns // MS for f in slot) for slot in out] == [[1099, 1115]]
    assert buf.released_until_ns == 1157 * MS
    assert not buf.push(frame("b", [], stamp_ns=1140 * MS, received_ns=4 * MS))  # before the cut-off: late
    assert buf.late == 2
    # the boundary stays put for REPHASE_MIN_SLOTS released slots, whatever the phases do meanwhile
    buf.push(frame("a", [], stamp_ns=1160 * MS, received_ns=5 * MS))
    buf.pop_ready(5 * MS, {"a"})
    assert buf.phase_ns == 57 * MS and REPHASE_MIN_SLOTS > 1


def test_slot_buffer_is_bounded_and_supersedes() -> None:
    buf = SlotBuffer(period_ns=100 * MS, window_ns=10**12, max_slots=3)
    for k in range(5):
        buf.push(frame("a", [], stamp_ns=k * 100 * MS, received_ns=0))
    buf.push(frame("a", [], stamp_ns=4 * 100 * MS + 1, received_ns=0))
    assert buf.superseded == 1
    out = buf.pop_ready(0, {"a", "b"})
    assert len(out) == 2 and len(buf) == 3


def test_checkpoint_round_trip_keeps_ids(tmp_path: Path) -> None:
    tr = Tracker()
    rng = np.random.default_rng(1)
    for k in range(10):
        xy = np.array([[k * 0.1, 0.0], [5.0, k * 0.1]])
        boxes = np.column_stack(
            [xy, np.full(2, 0.85), np.full(2, 0.5), np.full(2, 0.6), np.full(2, 1.7), np.zeros(2)]
        ) + rng.normal(0, 0.01, (2, 7))
        out = tr.step(k * 100 * MS, Detections.of(boxes, np.full(2, 0.9)))
    path = tmp_path / "ckpt.msgpack"
    save_checkpoint(path, "hq", 123, tr.state_dict(), {"seq": 7})
    body = load_checkpoint(path, "hq")
    assert body is not None and body["service"] == {"seq": 7}
    restored = Tracker.from_state_dict(body["tracker"])
    boxes = np.array([[1.0, 0.0, 0.85, 0.5, 0.6, 1.7, 0.0], [5.0, 1.0, 0.85, 0.5, 0.6, 1.7, 0.0]])
    a = tr.step(1000 * MS, Detections.of(boxes, np.full(2, 0.9)))
    b = restored.step(1000 * MS, Detections.of(boxes, np.full(2, 0.9)))
    assert [o.id for o in a] == [o.id for o in b] == [o.id for o in out]
    assert [o.box for o in a] == [o.box for o in b]
    with pytest.raises(CheckpointError, match="site"):
        load_checkpoint(path, "other")
    data = encode_checkpoint("hq", 1, {"x": np.zeros(3)}, {})
    with pytest.raises(CheckpointError):
        decode_checkpoint(data[:-3], "hq")
    with pytest.raises(CheckpointError, match="not a tracker checkpoint"):
        decode_checkpoint(b"\x81\xa1a\x01", "hq")
    assert load_checkpoint(tmp_path / "none", "hq") is None


def test_box_times_merge_by_score_and_default_to_the_frame_stamp() -> None:
    a = frame("a", [(0.0, 0.0), (5.0, 5.0)], stamp_ns=1000 * MS, scores=[0.9, 0.7], offsets_ms=[10, 40])
    b = frame("b", [(0.1, 0.0)], stamp_ns=1002 * MS, scores=[0.3], offsets_ms=[90])
    c = frame("c", [(9.0, 9.0)], stamp_ns=1001 * MS)  # a sensor without box times: its frame stamp
    f = fuse([a, b, c], merge_distance_m=0.5)
    assert f.stamp_ns == 1002 * MS and f.times_ns.shape == (3,)
    merged = int(np.argmin(np.abs(f.boxes[:, 0])))
    # Weighted like the centre: (0.9 * 1010 + 0.3 * 1092) / 1.2 ms.
    assert f.times_ns[merged] == pytest.approx((0.9 * 1010 + 0.3 * 1092) / 1.2 * MS, abs=1000)
    others = np.delete(f.times_ns, merged)
    assert sorted(others.tolist()) == [1001 * MS, 1040 * MS]
    with pytest.raises(ValueError, match="offsets_ns"):
        a.detections.with_(offsets_ns=np.zeros(3, dtype=np.uint32))


def test_velocity_brings_two_sweeps_of_one_walker_together() -> None:
    # A walker at 1.5 m/s along x, seen by "a" 10 ms and by "b" 190 ms after the stamp: 0.27 m apart.
    a = frame("a", [(1.5 * 0.01, 0.0)], scores=[0.9], offsets_ms=[10])
    b = frame("b", [(1.5 * 0.19, 0.0)], scores=[0.9], offsets_ms=[190])
    assert fuse([a, b], merge_distance_m=0.2).boxes.shape[0] == 2  # too far apart as seen

    def walker(xy: np.ndarray) -> np.ndarray:
        return np.tile([1.5, 0.0], (len(xy), 1))

    f = fuse([a, b], merge_distance_m=0.2, velocity_at=walker)
    assert f.boxes.shape[0] == 1 and f.merged == 1
    assert f.boxes[0, 0] == pytest.approx(1.5 * 0.1, abs=1e-6) and f.times_ns[0] == 100 * MS


def test_tracker_velocity_near() -> None:
    tr = Tracker()
    for k in range(5):
        b = np.array([[1.2 * 0.1 * k, 0.0, 0.85, 0.5, 0.6, 1.7, 0.0], [0.0, 5.0, 0.85, 0.5, 0.6, 1.7, 0.0]])
        tr.step(k * 100 * MS, Detections.of(b, [0.9, 0.9]))
    v = tr.velocity_near(np.array([[0.5, 0.2], [0.1, 5.0], [9.0, 9.0]]), max_distance_m=1.0)
    assert v[0, 0] == pytest.approx(1.2, abs=0.25) and abs(v[1, 0]) < 0.2
    assert v[2].tolist() == [0.0, 0.0]
    assert tr.velocity_near(np.zeros((0, 2))).shape == (0, 2)
