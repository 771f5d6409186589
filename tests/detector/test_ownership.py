"""Rendezvous ownership: every sensor has exactly one owner; a leave moves only the leaver's sensors."""

from __future__ import annotations

from hypothesis import given
from hypothesis import strategies as st

from services.detector.ownership import assignment, owned_by, owner

names = st.text(alphabet="abcdefghijklmnopqrstuvwxyz0123456789-_", min_size=1, max_size=12)


@given(st.sets(names, min_size=1, max_size=30), st.sets(names, min_size=1, max_size=8))
def test_each_sensor_has_exactly_one_owner(sensors: set[str], workers: set[str]) -> None:
    owned = [owned_by(w, sensors, workers) for w in workers]
    assert sum(len(o) for o in owned) == len(sensors)
    assert set().union(*owned) == sensors


@given(st.sets(names, min_size=1, max_size=30), st.sets(names, min_size=2, max_size=8))
def test_a_leave_moves_only_the_leavers_sensors(sensors: set[str], workers: set[str]) -> None:
    before = assignment(sensors, workers)
    gone = sorted(workers)[0]
    after = assignment(sensors, workers - {gone})
    for s in sensors:
        if before[s] != gone:
            assert after[s] == before[s]
        else:
            assert after[s] != gone and after[s] is not None


def test_assignment_is_balanced_and_deterministic() -> None:
    sensors = [f"s{i}" for i in range(600)]
    workers = ["w-a", "w-b", "w-c"]
    counts = [len(owned_by(w, sensors, workers)) for w in workers]
    assert all(150 <= c <= 250 for c in counts), counts
    assert owner("s1", workers) == owner("s1", list(reversed(workers)))
    assert owner("s1", []) is None
