"""The OpenAPI 3.1 description of the count history API, served at ``/openapi.json``.

Built from :data:`ENDPOINTS`, which names every route with its query parameters; the API validates requests against
the same parameter sets (``services.counting.api``), and tests/counting/test_counting_openapi.py checks the document
against the running server, so the description cannot drift from what is implemented.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from shared.messages import NAME_PATTERN

#: Largest accepted time, Unix seconds (far beyond any stamp: a client may pass it for "until the end").
MAX_TIME_S = 2**42
#: Largest ``limit`` of ``/api/v1/events``.
MAX_EVENTS = 100_000


@dataclass(frozen=True)
class Param:
    """One query parameter: its JSON schema and description."""

    name: str
    schema: dict[str, Any]
    description: str


def _time(name: str, default: str) -> Param:
    return Param(
        name,
        {"type": "number", "minimum": 0, "maximum": MAX_TIME_S},
        f"Unix time in seconds (a finite decimal number; fractions are floored); default {default}",
    )


_SITE = Param("site", {"type": "string", "pattern": NAME_PATTERN}, "Only this site (default: every site)")


@dataclass(frozen=True)
class Endpoint:
    """One ``GET`` route."""

    path: str
    summary: str
    params: tuple[Param, ...]
    content_type: str
    schema: dict[str, Any]


_ERROR = {
    "type": "object",
    "required": ["error"],
    "properties": {"error": {"type": "string", "description": "What was wrong, naming the parameter"}},
}
_ROW = {
    "type": "object",
    "required": ["site", "kind", "target", "resolution", "bucket_s", "n_in", "n_out", "n_enter", "n_exit"],
    "properties": {
        "site": {"type": "string"},
        "kind": {"type": "string", "enum": ["line", "zone"]},
        "target": {"type": "string", "description": "Line or zone id"},
        "resolution": {"type": "string", "enum": ["minute", "hour"]},
        "bucket_s": {"type": "integer", "description": "Start of the bucket, Unix seconds"},
        "n_in": {"type": "integer", "description": "Line crossings 'in' in the bucket"},
        "n_out": {"type": "integer", "description": "Line crossings 'out' in the bucket"},
        "n_enter": {"type": "integer", "description": "Zone entries in the bucket"},
        "n_exit": {"type": "integer", "description": "Zone exits in the bucket"},
        "occupancy_max": {"type": "integer", "description": "Largest zone occupancy in the bucket"},
    },
}

#: Every route of the API.
ENDPOINTS: tuple[Endpoint, ...] = (
    Endpoint(
        "/api/v1/counts",
        "Current totals per site (lines, zones, people) and the roll-up over all sites",
        (),
        "application/json",
        {
            "type": "object",
            "required": ["sites", "rollup"],
            "properties": {
                "sites": {
                    "type": "object",
                    "additionalProperties": {
                        "type": "object",
                        "required": ["period", "people", "lines", "zones"],
                        "properties": {
                            "period": {"type": ["string", "null"], "description": "Current counting period"},
                            "people": {"type": "integer", "description": "Active tracks on the site"},
                            "last_stamp_ns": {"type": ["integer", "null"]},
                            "lines": {
                                "type": "object",
                                "additionalProperties": {
                                    "type": "object",
                                    "required": ["in", "out"],
                                    "properties": {"in": {"type": "integer"}, "out": {"type": "integer"}},
                                },
                            },
                            "zones": {"type": "object", "additionalProperties": {"type": "object"}},
                        },
                    },
                },
                "rollup": {"type": "object"},
            },
        },
    ),
    Endpoint(
        "/api/v1/history",
        "Aggregated counts per minute or hour, per line and zone",
        (
            Param("resolution", {"type": "string", "enum": ["minute", "hour"]}, "Bucket size; default minute"),
            _time("since_s", "24 h ago"),
            _time("until_s", "now"),
            _SITE,
            Param("kind", {"type": "string", "enum": ["line", "zone"]}, "Only lines or only zones"),
            Param("target", {"type": "string", "pattern": NAME_PATTERN}, "Only this line or zone id"),
            Param("format", {"type": "string", "enum": ["json", "csv"]}, "Answer format; default json"),
        ),
        "application/json",
        {
            "type": "object",
            "required": ["resolution", "rows"],
            "properties": {"resolution": {"type": "string"}, "rows": {"type": "array", "items": _ROW}},
        },
    ),
    Endpoint(
        "/api/v1/events",
        "Raw counting events (line crossings, zone entries and exits, limits), oldest first",
        (
            _SITE,
            _time("since_s", "1 h ago"),
            _time("until_s", "now"),
            Param(
                "limit",
                {"type": "integer", "minimum": 1, "maximum": MAX_EVENTS},
                f"Most events returned (1 to {MAX_EVENTS}); default 1000",
            ),
        ),
        "application/json",
        {
            "type": "object",
            "required": ["events"],
            "properties": {
                "events": {
                    "type": "array",
                    "items": {
                        "type": "object",
                        "description": "An Event message (docs/schemas/messages/Event.json)",
                        "required": ["site", "stamp_ns", "kind"],
                    },
                }
            },
        },
    ),
    Endpoint("/healthz", "Liveness: 'ok' while the API serves", (), "text/plain", {"type": "string"}),
    Endpoint("/openapi.json", "This description", (), "application/json", {"type": "object"}),
)

#: The query parameters of each route, as the API validates them.
PARAMS: dict[str, frozenset[str]] = {e.path: frozenset(p.name for p in e.params) for e in ENDPOINTS}


def openapi_document(server_url: str | None = None) -> dict[str, Any]:
    """The OpenAPI 3.1 document of the API (``server_url``: the base URL clients use, if known)."""
    paths: dict[str, Any] = {}
    for e in ENDPOINTS:
        responses: dict[str, Any] = {
            "200": {"description": "OK", "content": {e.content_type: {"schema": e.schema}}},
            "400": {"description": "A bad query", "content": {"application/json": {"schema": _ERROR}}},
            "404": {
                "description": "No such route (or no history kept)",
                "content": {"application/json": {"schema": _ERROR}},
            },
            "500": {
                "description": "An internal error (details in the log)",
                "content": {"application/json": {"schema": _ERROR}},
            },
        }
        if e.path == "/api/v1/history":
            responses["200"]["content"]["text/csv"] = {"schema": {"type": "string"}}
        op: dict[str, Any] = {
            "summary": e.summary,
            "operationId": e.path.strip("/").replace("/", "_").replace(".", "_"),
            "parameters": [
                {"name": p.name, "in": "query", "required": False, "description": p.description, "schema": p.schema}
                for p in e.params
            ],
            "responses": responses,
        }
        if e.path.startswith("/api/"):
            op["security"] = [{}, {"bearer": []}]
            responses["401"] = {"description": "Missing or wrong bearer token (when the API has one)"}
        paths[e.path] = {"get": op}
    doc: dict[str, Any] = {
        "openapi": "3.1.0",
        "info": {
            "title": "SpbTrack count history API",
            "version": "1",
            "description": "Read-only: current totals, aggregated history and raw events of the counting service. "
            "Every query parameter is validated (a bad one is a 400 with a JSON error naming it); unknown or "
            "repeated parameters are refused.",
        },
        "paths": paths,
        "components": {"securitySchemes": {"bearer": {"type": "http", "scheme": "bearer"}}},
    }
    if server_url:
        doc["servers"] = [{"url": server_url}]
    return doc
