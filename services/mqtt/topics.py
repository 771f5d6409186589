"""What the MQTT bridge publishes, as pure functions: topics, JSON payloads, Home Assistant discovery.

Layout under a configurable prefix (default ``spbtrack``), one site per bridge:

==========================================  ========  ===========================================================
topic                                       retained  payload (JSON)
==========================================  ========  ===========================================================
``<prefix>/<site>/status``                  yes       ``online`` / ``offline`` (plain text; the broker publishes
                                                      ``offline`` as the bridge's last will)
``<prefix>/<site>/zones/<zone>/occupancy``  yes       ``{"count", "limit", "track_ids", "stamp_ns"}``
``<prefix>/<site>/lines/<line>/counts``     yes       ``{"in", "out", "period"}``: the counting service's totals
                                                      since the last reset (``period`` names it)
``<prefix>/<site>/people``                  yes       ``{"count", "stamp_ns"}``: active tracks on the site
``<prefix>/<site>/events/<kind>``           no        the Event message's fields (``kind``, ``zone``, ``line``,
                                                      ``track_id``, ``direction``, ...)
``<prefix>/<site>/tracks``                  no        ``{"stamp_ns", "tracks": [{"id", "x_m", "y_m", "vx_mps",
                                                      "vy_mps", "state"}]}``, rate-limited, off by default
==========================================  ========  ===========================================================

State topics are retained so a client (or Home Assistant) that connects later gets the current value at once.
Home Assistant MQTT discovery: one ``sensor`` entity per zone (occupancy) and two per line (in and out), plus the
site's people count, each configured by a retained message on
``<discovery_prefix>/sensor/<object_id>/config`` and tied to the site's ``status`` topic for availability.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from shared.config import SiteConfig
from shared.messages import Event, Occupancy, TrackFrame, TrackState


def _json(value: Any) -> bytes:
    return json.dumps(value, separators=(",", ":"), sort_keys=True).encode()


@dataclass(frozen=True)
class Publication:
    """One MQTT message to publish."""

    topic: str
    payload: bytes
    retain: bool


class MqttLayout:
    """Topics and payloads of one site under ``prefix``.

    Args:
        site: the site config (its zones and lines become Home Assistant entities).
        prefix: topic prefix (no leading or trailing ``/``).
        discovery_prefix: Home Assistant's discovery prefix (``homeassistant`` unless changed there).
    """

    def __init__(self, site: SiteConfig, prefix: str = "spbtrack", discovery_prefix: str = "homeassistant") -> None:
        for name, value in (("prefix", prefix), ("discovery_prefix", discovery_prefix)):
            if not value or value.startswith("/") or value.endswith("/") or any(c in value for c in "+#\0"):
                raise ValueError(f"{name} {value!r}: must be a non-empty MQTT topic without wildcards or edge '/'")
        self.site = site
        self.prefix = prefix
        self.discovery_prefix = discovery_prefix
        self.base = f"{prefix}/{site.site}"

    # ------------------------------------------------------------------------------------------- topics
    @property
    def status_topic(self) -> str:
        """The site's availability topic (``online`` / ``offline``, retained)."""
        return f"{self.base}/status"

    def occupancy_topic(self, zone: str) -> str:
        """A zone's occupancy topic."""
        return f"{self.base}/zones/{zone}/occupancy"

    def line_topic(self, line: str) -> str:
        """A line's totals topic."""
        return f"{self.base}/lines/{line}/counts"

    @property
    def people_topic(self) -> str:
        """The site's people-count topic."""
        return f"{self.base}/people"

    def event_topic(self, kind: str) -> str:
        """The topic of one kind of events."""
        return f"{self.base}/events/{kind}"

    @property
    def tracks_topic(self) -> str:
        """The (rate-limited) tracks topic."""
        return f"{self.base}/tracks"

    # ------------------------------------------------------------------------------------------- payloads
    def occupancy(self, msg: Occupancy) -> Publication:
        """A zone's Occupancy message as its retained state."""
        body = {"count": msg.count, "limit": msg.limit, "track_ids": list(msg.track_ids), "stamp_ns": msg.stamp_ns}
        return Publication(self.occupancy_topic(msg.zone), _json(body), True)

    def line_counts(self, line: str, n_in: int, n_out: int, period: str | None) -> Publication:
        """A line's totals as its retained state."""
        return Publication(self.line_topic(line), _json({"in": n_in, "out": n_out, "period": period}), True)

    def people(self, count: int, stamp_ns: int) -> Publication:
        """The site's people count as its retained state."""
        return Publication(self.people_topic, _json({"count": count, "stamp_ns": stamp_ns}), True)

    def event(self, msg: Event) -> Publication:
        """An Event as a (not retained) message on its kind's topic."""
        body = msg.model_dump(mode="json", exclude={"version", "type"})
        return Publication(self.event_topic(msg.kind.value), _json(body), False)

    def tracks(self, frame: TrackFrame, include_candidates: bool = False) -> Publication:
        """A TrackFrame's active (and, if asked, candidate) tracks, positions in the site frame."""
        keep = {TrackState.ACTIVE, TrackState.CANDIDATE} if include_candidates else {TrackState.ACTIVE}
        tracks = [
            {
                "id": t.id,
                "state": t.state.value,
                "x_m": round(t.box[0], 3),
                "y_m": round(t.box[1], 3),
                "vx_mps": round(t.velocity_mps[0], 3),
                "vy_mps": round(t.velocity_mps[1], 3),
            }
            for t in frame.tracks
            if t.state in keep
        ]
        return Publication(self.tracks_topic, _json({"stamp_ns": frame.stamp_ns, "tracks": tracks}), False)

    def availability(self, online: bool) -> Publication:
        """The retained availability message."""
        return Publication(self.status_topic, b"online" if online else b"offline", True)

    # ------------------------------------------------------------------------------------------- discovery
    def _device(self) -> dict[str, Any]:
        return {
            "identifiers": [f"spbtrack_{self.site.site}"],
            "name": f"SpbTrack {self.site.site}",
            "manufacturer": "SpbTrack",
            "model": "LiDAR people counting",
        }

    def _entity(self, object_id: str, name: str, state_topic: str, template: str, state_class: str) -> Publication:
        config = {
            "name": name,
            "unique_id": object_id,
            "object_id": object_id,
            "state_topic": state_topic,
            "value_template": template,
            "unit_of_measurement": "people",
            "state_class": state_class,
            "icon": "mdi:account-group",
            "availability_topic": self.status_topic,
            "payload_available": "online",
            "payload_not_available": "offline",
            "device": self._device(),
        }
        return Publication(f"{self.discovery_prefix}/sensor/{object_id}/config", _json(config), True)

    def discovery(self) -> list[Publication]:
        """Home Assistant discovery configs: the site's people, each zone's occupancy, each line's in and out."""
        site = self.site.site
        out = [
            self._entity(
                f"spbtrack_{site}_people", f"{site} people", self.people_topic, "{{ value_json.count }}", "measurement"
            )
        ]
        for z in self.site.zones:
            out.append(
                self._entity(
                    f"spbtrack_{site}_{z.id}_occupancy",
                    f"{site} {z.id} occupancy",
                    self.occupancy_topic(z.id),
                    "{{ value_json.count }}",
                    "measurement",
                )
            )
        for line in self.site.lines:
            for direction in ("in", "out"):
                # Totals fall back to 0 at each reset: Home Assistant reads a decrease of a total_increasing
                # sensor as a new cycle.
                out.append(
                    self._entity(
                        f"spbtrack_{site}_{line.id}_{direction}",
                        f"{site} {line.id} {direction}",
                        self.line_topic(line.id),
                        f"{{{{ value_json['{direction}'] }}}}",
                        "total_increasing",
                    )
                )
        return out
