"""Topic keys: built and parsed in one place, names validated."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from shared import keys
from shared.transport_memory import key_matches

names = st.from_regex(r"\A[A-Za-z0-9_-]{1,20}\Z").filter(lambda s: s not in keys.RESERVED)


@given(names, names)
def test_build_and_parse_round_trip(site: str, sensor: str) -> None:
    p = keys.parse_key(keys.points_key(site, sensor))
    assert (p.topic, p.site, p.sensor) == ("points", site, sensor)
    d = keys.parse_key(keys.detections_key(site, sensor))
    assert (d.topic, d.site, d.sensor) == ("detections", site, sensor)
    z = keys.parse_key(keys.occupancy_key(site, sensor))
    assert (z.topic, z.zone) == ("occupancy", sensor)
    h = keys.parse_key(keys.health_key(site, "tracker", sensor))
    assert (h.topic, h.service, h.instance) == ("health", "tracker", sensor)
    live = keys.parse_key(keys.liveliness_key(site, "detector", sensor))
    assert (live.topic, live.site, live.service, live.instance) == ("live", site, "detector", sensor)
    assert keys.parse_key(keys.tracks_key(site)).topic == "tracks"
    assert keys.parse_key(keys.snapshot_key(site)).topic == "snapshot"
    assert keys.parse_key(keys.event_key(site, "line_cross")).kind == "line_cross"


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "x y", "a" * 65, "tracks", "é"])
def test_bad_names_are_rejected(bad: str) -> None:
    with pytest.raises(ValueError):
        keys.points_key(bad, "s1")
    with pytest.raises(ValueError):
        keys.points_key("hq", bad)


@pytest.mark.parametrize(
    "bad",
    [
        "other/hq/tracks",
        "spb/hq",
        "spb/hq/events/nope",
        "spb/hq/s1/pointz",
        "spb/@live/hq/detector",
        "spb/hq/zones/z1/count",
    ],
)
def test_unknown_keys_are_rejected(bad: str) -> None:
    with pytest.raises(ValueError):
        keys.parse_key(bad)


def test_wildcards_match_what_they_should() -> None:
    assert key_matches(keys.all_sensors_key("hq", "points"), keys.points_key("hq", "s1"))
    assert not key_matches(keys.all_sensors_key("hq", "points"), keys.points_key("b2", "s1"))
    assert key_matches(keys.all_sites_key("tracks"), keys.tracks_key("b2"))
    assert not key_matches(keys.all_sites_key("tracks"), keys.snapshot_key("b2"))
    assert key_matches(keys.all_sites_key("health"), keys.health_key("hq", "ingestor", "i1"))
    assert key_matches(keys.liveliness_pattern("hq", "detector"), keys.liveliness_key("hq", "detector", "w1"))
    assert not key_matches(keys.liveliness_pattern("hq", "detector"), keys.liveliness_key("hq", "tracker", "t"))
