"""Affinities and the gated Hungarian assignment (invariants as property tests)."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from services.tracker.core.affinity import (
    AFFINITIES,
    feature_similarity,
    get_affinity,
    giou_affinity,
    mciou_ciou,
    mciou_printed,
)
from services.tracker.core.association import assign, gated_pairs


def test_mciou_forms_on_identical_and_different_shapes() -> None:
    a = np.array([[0.0, 0.0, 0.9, 0.8, 0.6, 1.8, 0.0]])
    assert np.allclose(mciou_printed(a, a), 1.0) and np.allclose(mciou_ciou(a, a), 1.0)
    # Same centre, a squat box: the printed form adds the (positive) shape term, the CIoU form subtracts.
    b = np.array([[0.0, 0.0, 0.9, 1.2, 1.0, 1.0, 0.0]])
    g = giou_affinity(a, b)[0]
    v = (4 / math.pi) * (math.atan(1.8 / 0.48) - math.atan(1.0 / 1.2))
    assert np.isclose(mciou_printed(a, b)[0], g + v * (v / (1 - g) + 1))
    assert mciou_ciou(a, b)[0] < g
    assert mciou_printed(a, b)[0] > g


def test_feature_similarity_range() -> None:
    f = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    s = feature_similarity(np.tile(f[:1], (3, 1)), f)
    assert np.allclose(s, [math.e, 1.0, 1 / math.e])


def test_registry_reports_valid_names() -> None:
    assert set(AFFINITIES) >= {"giou", "mciou_printed", "mciou_ciou"}
    try:
        get_affinity("bogus")
    except ValueError as exc:
        assert "mciou_ciou" in str(exc)
    else:
        raise AssertionError("expected ValueError")


def test_gating_keeps_only_near_pairs() -> None:
    t = np.array([[0.0, 0.0], [10.0, 0.0]])
    d = np.array([[0.5, 0.0], [10.0, 3.0], [50.0, 50.0]])
    ti, di, dist = gated_pairs(t, d, np.array([1.0, 3.5]))
    assert sorted(zip(ti.tolist(), di.tolist(), strict=True)) == [(0, 0), (1, 1)]
    assert np.allclose(sorted(dist), [0.5, 3.0])


@settings(max_examples=200, deadline=None)
@given(
    st.integers(1, 8),
    st.integers(1, 8),
    st.lists(st.tuples(st.integers(0, 7), st.integers(0, 7), st.floats(-1, 1)), max_size=40),
    st.floats(-1, 1),
)
def test_assignment_invariants(n: int, m: int, pairs: list[tuple[int, int, float]], min_aff: float) -> None:
    pairs = [(r % n, c % m, a) for r, c, a in pairs]
    rows = np.array([p[0] for p in pairs], dtype=np.int64)
    cols = np.array([p[1] for p in pairs], dtype=np.int64)
    aff = np.array([p[2] for p in pairs], dtype=np.float64)
    mr, mc = assign(n, m, rows, cols, aff, min_aff)
    # One detection per track and one track per detection.
    assert len(set(mr.tolist())) == mr.size and len(set(mc.tolist())) == mc.size
    allowed: dict[tuple[int, int], float] = {}
    for r, c, a in pairs:
        allowed[(r, c)] = max(a, allowed.get((r, c), -np.inf))
    # Every match is an allowed pair above the threshold.
    for r, c in zip(mr.tolist(), mc.tolist(), strict=True):
        assert (r, c) in allowed and allowed[(r, c)] >= min_aff
    # Maximal: no allowed pair has both ends free.
    free_r = set(range(n)) - set(mr.tolist())
    free_c = set(range(m)) - set(mc.tolist())
    for (r, c), a in allowed.items():
        if a >= min_aff:
            assert not (r in free_r and c in free_c)


def test_max_weight_does_not_force_chains() -> None:
    # Track 0 sits on detection 0; track 1 reaches detection 0 only weakly and nothing else. Forcing the most
    # matches would move track 0 to the far detection 1 so that track 1 can take detection 0.
    rows = np.array([0, 0, 1])
    cols = np.array([0, 1, 0])
    aff = np.array([1.0, -0.8, -0.8])
    r, c = assign(2, 2, rows, cols, aff, -0.9)
    assert list(zip(r.tolist(), c.tolist(), strict=True)) == [(0, 0)]
    r, c = assign(2, 2, rows, cols, aff, -0.9, max_cardinality=True)
    assert sorted(zip(r.tolist(), c.tolist(), strict=True)) == [(0, 1), (1, 0)]


def test_per_pair_thresholds() -> None:
    rows, cols = np.array([0, 1]), np.array([0, 1])
    aff = np.array([-0.5, -0.5])
    r, c = assign(2, 2, rows, cols, aff, np.array([-0.2, -0.9]))
    assert r.tolist() == [1] and c.tolist() == [1]  # only the pair whose threshold it clears
    r, c = assign(2, 2, rows, cols, aff, -0.9)
    assert sorted(r.tolist()) == [0, 1]
