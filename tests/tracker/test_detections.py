"""The Detections container: shapes checked once, rows selected and joined with every field carried."""

from __future__ import annotations

import numpy as np
import pytest

from shared.detections import Detections


def _dets(n: int, with_all: bool = True) -> Detections:
    boxes = np.zeros((n, 7), np.float32)
    boxes[:, 0] = np.arange(n)
    boxes[:, 3:6] = [0.5, 0.6, 1.7]
    return Detections(
        boxes,
        np.linspace(0.1, 0.9, n).astype(np.float32),
        np.eye(n, 4, dtype=np.float32) if with_all else None,
        offsets_ns=np.arange(n, dtype=np.uint32) if with_all else None,
        sensors=tuple((f"s{i}",) for i in range(n)) if with_all else None,
    )


def test_slicing_by_slice_indices_and_mask_keeps_every_field() -> None:
    d = _dets(5)
    for index in (slice(1, 4), np.array([1, 2, 3]), np.array([False, True, True, True, False])):
        part = d[index]
        assert len(part) == 3 and part.boxes[:, 0].tolist() == [1.0, 2.0, 3.0]
        assert part.features is not None and part.features.shape == (3, 4)
        assert part.offsets_ns is not None and part.offsets_ns.tolist() == [1, 2, 3]
        assert part.sensors == (("s1",), ("s2",), ("s3",))


def test_concat_joins_rows_and_drops_a_field_one_part_lacks() -> None:
    both = Detections.concat([_dets(2), _dets(3)])
    assert len(both) == 5 and both.sensors is not None and len(both.sensors) == 5
    mixed = Detections.concat([_dets(2), _dets(3, with_all=False)])
    assert len(mixed) == 5 and mixed.features is None and mixed.offsets_ns is None and mixed.sensors is None
    assert len(Detections.concat([])) == 0


def test_shapes_are_refused_at_construction_and_values_on_check() -> None:
    with pytest.raises(ValueError, match="boxes"):
        Detections(np.zeros((2, 6)), np.zeros(2))
    with pytest.raises(ValueError, match="scores"):
        Detections(np.zeros((2, 7)), np.zeros(3))
    with pytest.raises(ValueError, match="features"):
        Detections(np.zeros((2, 7)), np.zeros(2), np.zeros((3, 4)))
    with pytest.raises(ValueError, match="times_ns"):
        Detections(np.zeros((2, 7)), np.zeros(2), times_ns=np.zeros(2))  # not an integer array
    with pytest.raises(ValueError, match="sensors"):
        Detections(np.zeros((2, 7)), np.zeros(2), sensors=(("a",),))
    d = _dets(3)
    d.check_values(positive_sizes=True)
    with pytest.raises(ValueError, match="probabilities"):
        d.with_(scores=np.full(3, 1.5, np.float32)).check_values()
    bad = d.boxes.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        d.with_(boxes=bad).check_values()
    flat = d.boxes.copy()
    flat[0, 5] = 0.0
    d.with_(boxes=flat).check_values()  # a zero size is a valid message ...
    with pytest.raises(ValueError, match="positive"):
        d.with_(boxes=flat).check_values(positive_sizes=True)  # ... but not a box the tracker can follow


def test_of_builds_float64_from_lists_and_an_empty_list() -> None:
    d = Detections.of([], [])
    assert d.boxes.shape == (0, 7) and d.boxes.dtype == np.float64 and d.feature_dim is None
    e = Detections.of([[0, 0, 0, 1, 1, 1, 0]], [0.5], times_ns=[7])
    assert e.times_ns is not None and e.times_ns.dtype == np.int64 and e.times_ns.tolist() == [7]
