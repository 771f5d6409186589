"""The MQTT layout: topics, payloads and Home Assistant discovery configs, as pure functions."""

from __future__ import annotations

import json

import pytest

from services.mqtt.topics import MqttLayout
from shared.config import SiteConfig
from shared.messages import Event, EventKind, Occupancy, Track, TrackFrame, TrackState

SITE = SiteConfig.model_validate(
    {
        "site": "hq",
        "lines": [{"id": "door", "a": [0.0, -1.0], "b": [0.0, 1.0]}],
        "zones": [
            {"id": "hall", "polygon": [[0, 0], [1, 0], [1, 1]]},
            {"id": "cafe", "polygon": [[0, 0], [2, 0], [2, 2]], "limit": 9},
        ],
    }
)


def test_every_zone_and_line_direction_is_a_discoverable_sensor_tied_to_availability() -> None:
    layout = MqttLayout(SITE, prefix="bldg/a", discovery_prefix="ha")
    configs = {p.topic: json.loads(p.payload) for p in layout.discovery()}
    assert set(configs) == {
        "ha/sensor/spbtrack_hq_people/config",
        "ha/sensor/spbtrack_hq_hall_occupancy/config",
        "ha/sensor/spbtrack_hq_cafe_occupancy/config",
        "ha/sensor/spbtrack_hq_door_in/config",
        "ha/sensor/spbtrack_hq_door_out/config",
    }
    assert all(p.retain for p in layout.discovery())
    door_out = configs["ha/sensor/spbtrack_hq_door_out/config"]
    assert door_out["state_topic"] == "bldg/a/hq/lines/door/counts"
    assert door_out["value_template"] == "{{ value_json['out'] }}"
    assert door_out["availability_topic"] == "bldg/a/hq/status"
    assert len({c["unique_id"] for c in configs.values()}) == 5
    assert {c["device"]["identifiers"][0] for c in configs.values()} == {"spbtrack_hq"}


def test_state_payloads_are_retained_and_events_and_tracks_are_not() -> None:
    layout = MqttLayout(SITE)
    occ = layout.occupancy(Occupancy(site="hq", stamp_ns=5, zone="cafe", count=2, track_ids=[3, 4], limit=9))
    assert occ.retain and occ.topic == "spbtrack/hq/zones/cafe/occupancy"
    assert json.loads(occ.payload) == {"count": 2, "limit": 9, "track_ids": [3, 4], "stamp_ns": 5}
    line = layout.line_counts("door", 3, 1, "2026-12-17")
    assert line.retain and json.loads(line.payload) == {"in": 3, "out": 1, "period": "2026-12-17"}
    ev = layout.event(Event(site="hq", stamp_ns=9, kind=EventKind.LINE_CROSS, line="door", track_id=3, direction="in"))
    body = json.loads(ev.payload)
    assert not ev.retain and ev.topic == "spbtrack/hq/events/line_cross"
    assert body["line"] == "door" and body["direction"] == "in" and body["stamp_ns"] == 9
    tracks = [
        Track(
            id=i,
            state=state,
            box=(1.23456, 2.0, 0.9, 0.5, 0.5, 1.7, 0.0),
            velocity_mps=(0.5, 0.0),
            acceleration_mps2=(0.0, 0.0),
            score=0.8,
            age_s=1.0,
            hits=3,
            since_update_s=0.0,
        )
        for i, state in ((1, TrackState.ACTIVE), (2, TrackState.CANDIDATE), (3, TrackState.LOST))
    ]
    frame = TrackFrame(site="hq", stamp_ns=11, tracks=tracks)
    pub = layout.tracks(frame)
    assert not pub.retain
    assert [t["id"] for t in json.loads(pub.payload)["tracks"]] == [1]
    assert json.loads(pub.payload)["tracks"][0]["x_m"] == 1.235
    assert [t["id"] for t in json.loads(layout.tracks(frame, include_candidates=True).payload)["tracks"]] == [1, 2]


@pytest.mark.parametrize("prefix", ["", "/a", "a/", "a/+/b", "a/#"])
def test_a_prefix_that_is_not_a_plain_topic_is_refused(prefix: str) -> None:
    with pytest.raises(ValueError, match="prefix"):
        MqttLayout(SITE, prefix=prefix)
