"""Zenoh key expressions: the one place that builds and parses every topic.

Topics (see the Contracts):

* ``spb/<site>/<sensor>/points`` PointFrame
* ``spb/<site>/<sensor>/detections`` DetectionFrame
* ``spb/<site>/tracks`` TrackFrame, ``spb/<site>/tracks/snapshot`` queryable
* ``spb/<site>/zones/<zone>/occupancy`` Occupancy, ``spb/<site>/events/<kind>`` Event
* ``spb/<site>/health/<service>/<instance>`` Health
* ``spb/@live/<site>/<service>/<instance>`` liveliness tokens
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from shared.messages import EventKind, check_name

ROOT = "spb"
LIVE = "@live"
#: Names that would make a key ambiguous: they are reserved words of the topic layout.
RESERVED = frozenset({"tracks", "zones", "events", "health", "points", "detections", "snapshot", LIVE})

Topic = Literal["points", "detections", "tracks", "snapshot", "occupancy", "event", "health", "live"]


def _name(value: str, what: str) -> str:
    check_name(value, what)
    if value in RESERVED:
        raise ValueError(f"{what} {value!r} is a reserved word of the topic layout")
    return value


def points_key(site: str, sensor: str) -> str:
    """Key of a sensor's PointFrames."""
    return f"{ROOT}/{_name(site, 'site')}/{_name(sensor, 'sensor')}/points"


def detections_key(site: str, sensor: str) -> str:
    """Key of a sensor's DetectionFrames."""
    return f"{ROOT}/{_name(site, 'site')}/{_name(sensor, 'sensor')}/detections"


def tracks_key(site: str) -> str:
    """Key of a site's TrackFrames."""
    return f"{ROOT}/{_name(site, 'site')}/tracks"


def snapshot_key(site: str) -> str:
    """Key of a site's snapshot queryable (the current tracks)."""
    return f"{ROOT}/{_name(site, 'site')}/tracks/snapshot"


def occupancy_key(site: str, zone: str) -> str:
    """Key of a zone's Occupancy messages."""
    return f"{ROOT}/{_name(site, 'site')}/zones/{_name(zone, 'zone')}/occupancy"


def event_key(site: str, kind: EventKind | str) -> str:
    """Key of a site's events of one kind."""
    kind_value = EventKind(kind).value
    return f"{ROOT}/{_name(site, 'site')}/events/{kind_value}"


def health_key(site: str, service: str, instance: str) -> str:
    """Key of a service instance's Health messages."""
    return f"{ROOT}/{_name(site, 'site')}/health/{_name(service, 'service')}/{_name(instance, 'instance')}"


def liveliness_key(site: str, service: str, instance: str) -> str:
    """Key of a service instance's liveliness token."""
    return f"{ROOT}/{LIVE}/{_name(site, 'site')}/{_name(service, 'service')}/{_name(instance, 'instance')}"


def all_sensors_key(site: str, topic: Literal["points", "detections"]) -> str:
    """Wildcard over every sensor of a site for points or detections."""
    return f"{ROOT}/{_name(site, 'site')}/*/{topic}"


def all_sites_key(topic: Literal["tracks", "health", "occupancy", "events"]) -> str:
    """Wildcard over every site for tracks, health, occupancy or events."""
    return {
        "tracks": f"{ROOT}/*/tracks",
        "health": f"{ROOT}/*/health/**",
        "occupancy": f"{ROOT}/*/zones/*/occupancy",
        "events": f"{ROOT}/*/events/*",
    }[topic]


def liveliness_pattern(site: str | None = None, service: str | None = None) -> str:
    """Wildcard over liveliness tokens, optionally of one site and one service."""
    s = _name(site, "site") if site else "*"
    svc = _name(service, "service") if service else "*"
    return f"{ROOT}/{LIVE}/{s}/{svc}/*"


@dataclass(frozen=True)
class ParsedKey:
    """The parts of a key built by this module."""

    topic: Topic
    site: str
    sensor: str | None = None
    zone: str | None = None
    kind: str | None = None
    service: str | None = None
    instance: str | None = None


def parse_key(key: str) -> ParsedKey:
    """Split a concrete key into its parts.

    Raises:
        ValueError: when the key is not one this module builds, naming the part that is wrong.
    """
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        raise ValueError(f"key {key!r} does not start with '{ROOT}/<site>/'")
    if parts[1] == LIVE:
        if len(parts) != 5:
            raise ValueError(f"liveliness key {key!r} must be {ROOT}/{LIVE}/<site>/<service>/<instance>")
        return ParsedKey(
            "live",
            _name(parts[2], "site"),
            service=_name(parts[3], "service"),
            instance=_name(parts[4], "instance"),
        )
    site = _name(parts[1], "site")
    rest = parts[2:]
    if rest == ["tracks"]:
        return ParsedKey("tracks", site)
    if rest == ["tracks", "snapshot"]:
        return ParsedKey("snapshot", site)
    if len(rest) == 3 and rest[0] == "zones" and rest[2] == "occupancy":
        return ParsedKey("occupancy", site, zone=_name(rest[1], "zone"))
    if len(rest) == 2 and rest[0] == "events":
        try:
            kind = EventKind(rest[1]).value
        except ValueError:
            raise ValueError(f"key {key!r}: unknown event kind {rest[1]!r}") from None
        return ParsedKey("event", site, kind=kind)
    if len(rest) == 3 and rest[0] == "health":
        return ParsedKey("health", site, service=_name(rest[1], "service"), instance=_name(rest[2], "instance"))
    if len(rest) == 2 and rest[1] in ("points", "detections"):
        topic: Topic = "points" if rest[1] == "points" else "detections"
        return ParsedKey(topic, site, sensor=_name(rest[0], "sensor"))
    raise ValueError(f"key {key!r} is not a SpbTrack topic")
