"""A small HTTP API over the count history and the live totals (stdlib ``http.server``, one thread per request).

Endpoints (all ``GET``; ``Authorization: Bearer <token>`` required when a token is configured):

* ``/api/v1/counts``: current totals per site and the roll-up over all sites (JSON). No parameters.
* ``/api/v1/history?resolution=minute|hour&since_s=&until_s=&site=&kind=line|zone&target=&format=json|csv``:
  aggregates; ``since_s`` defaults to 24 h ago, ``until_s`` to now.
* ``/api/v1/events?site=&since_s=&until_s=&limit=``: raw events (JSON); ``since_s`` defaults to 1 h ago, ``limit``
  to 1000 (1 to 100000).
* ``/healthz``: ``ok``.
* ``/openapi.json``: the OpenAPI 3.1 description of these routes (:mod:`services.counting.openapi`).

Every query parameter is validated: times are finite decimal numbers of Unix seconds in ``[0, 2**42]`` with
``since_s < until_s``; ``limit`` an integer in range; names (``site``, ``target``) letters, digits, ``_`` or ``-``;
a parameter given twice or one the endpoint does not take is refused. A bad query is ``400`` with a JSON body
``{"error": "..."}`` naming the parameter; an unknown route ``404``, another method ``405``, both JSON. An
unexpected failure is ``500`` with a generic JSON error (the details go to the log, never to the client).
"""

from __future__ import annotations

import hmac
import json
import logging
import math
import re
import threading
import time
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any
from urllib.parse import parse_qs, urlparse

from services.counting.history import HistoryStore, rows_to_csv, rows_to_json
from services.counting.openapi import MAX_EVENTS, MAX_TIME_S, PARAMS, openapi_document
from shared.messages import NAME_PATTERN

log = logging.getLogger(__name__)

#: Largest stamp in the history, ns (a signed 64-bit integer).
_MAX_NS = 2**63 - 1
_NUMBER_RE = re.compile(r"^[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?$")
_INT_RE = re.compile(r"^\+?\d{1,9}$")
_NAME_RE = re.compile(NAME_PATTERN)
#: The query parameters of each route: the same table the OpenAPI document is built from.
_PARAMS = PARAMS


class ApiError(Exception):
    """A request the API refuses: an HTTP status and a message for the client."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


def _show(value: str) -> str:
    """A query value for an error message: quoted and cut short."""
    return repr(value if len(value) <= 40 else value[:40] + "...")


def parse_query(path: str, query: str) -> dict[str, str]:
    """The query of a request to ``path`` as one value per parameter.

    Raises:
        ApiError: (400) on a parameter the endpoint does not take, or one given more than once.
    """
    try:
        pairs = parse_qs(query, keep_blank_values=True, max_num_fields=32)
    except ValueError:
        raise ApiError(400, "too many query parameters") from None
    allowed = _PARAMS[path]
    unknown = sorted(k for k in pairs if k not in allowed)
    if unknown:
        takes = ", ".join(sorted(allowed)) or "no parameters"
        raise ApiError(400, f"unknown parameter {_show(unknown[0])}; {path} takes {takes}")
    repeated = sorted(k for k, v in pairs.items() if len(v) > 1)
    if repeated:
        raise ApiError(400, f"parameter {repeated[0]} given more than once")
    return {k: v[0] for k, v in pairs.items()}


def time_param(q: dict[str, str], name: str, default: int) -> int:
    """A Unix time in seconds (decimal, finite, in ``[0, MAX_TIME_S]``), floored; ``default`` when absent."""
    if name not in q:
        return default
    raw = q[name]
    value = float(raw) if _NUMBER_RE.match(raw) else math.nan
    if not math.isfinite(value):
        raise ApiError(400, f"{name} must be a decimal number of Unix seconds, got {_show(raw)}")
    if not 0 <= value <= MAX_TIME_S:
        raise ApiError(400, f"{name} must be between 0 and {MAX_TIME_S} Unix seconds, got {_show(raw)}")
    return math.floor(value)


def int_param(q: dict[str, str], name: str, default: int, lo: int, hi: int) -> int:
    """An integer in ``[lo, hi]``; ``default`` when absent."""
    if name not in q:
        return default
    raw = q[name]
    if not _INT_RE.match(raw) or not lo <= int(raw) <= hi:
        raise ApiError(400, f"{name} must be an integer from {lo} to {hi}, got {_show(raw)}")
    return int(raw)


def choice_param(q: dict[str, str], name: str, choices: tuple[str, ...], default: str | None) -> str | None:
    """One of ``choices``; ``default`` when absent."""
    if name not in q:
        return default
    if q[name] not in choices:
        raise ApiError(400, f"{name} must be {' or '.join(choices)}, got {_show(q[name])}")
    return q[name]


def name_param(q: dict[str, str], name: str) -> str | None:
    """A site, line or zone name (letters, digits, ``_`` or ``-``, 1-64 characters); None when absent."""
    if name not in q:
        return None
    if not _NAME_RE.match(q[name]):
        raise ApiError(400, f"{name} must be 1-64 letters, digits, '_' or '-', got {_show(q[name])}")
    return q[name]


def time_range(q: dict[str, str], default_since: int, default_until: int) -> tuple[int, int]:
    """``since_s`` and ``until_s`` with ``since_s < until_s``."""
    since = time_param(q, "since_s", default_since)
    until = time_param(q, "until_s", default_until)
    if since >= until:
        raise ApiError(400, f"since_s ({since}) must be before until_s ({until})")
    return since, until


class HistoryApi:
    """Serve ``history`` and ``counts()`` over HTTP on ``host:port`` (port 0 = any free) in a daemon thread."""

    def __init__(
        self,
        history: HistoryStore | None,
        counts: Callable[[], dict[str, Any]],
        host: str = "127.0.0.1",
        port: int = 0,
        token: str | None = None,
    ) -> None:
        api = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, format: str, *args: Any) -> None:
                log.debug("http %s", format % args)

            def send_error(self, code: int, message: str | None = None, explain: str | None = None) -> None:
                # Malformed request lines and the like: JSON too, like every other answer.
                self.close_connection = True
                api._json(self, code, {"error": message or self.responses.get(code, ("error",))[0]})

            def do_GET(self) -> None:
                api._handle(self)

            def _not_allowed(self) -> None:
                api._json(self, 405, {"error": f"method {self.command} not allowed; the API is read-only (GET)"})

            def do_POST(self) -> None:
                self._not_allowed()

            def do_PUT(self) -> None:
                self._not_allowed()

            def do_DELETE(self) -> None:
                self._not_allowed()

            def do_PATCH(self) -> None:
                self._not_allowed()

        self.history = history
        self.counts = counts
        self.token = token
        self.server = ThreadingHTTPServer((host, port), Handler)
        self.server.daemon_threads = True
        self.address: tuple[str, int] = (str(self.server.server_address[0]), int(self.server.server_address[1]))
        self._thread = threading.Thread(target=self.server.serve_forever, name="count-api", daemon=True)
        self._thread.start()
        log.info("count history API on http://%s:%d/api/v1/", *self.address)

    @property
    def url(self) -> str:
        """Base URL of the API."""
        return f"http://{self.address[0]}:{self.address[1]}"

    def _send(self, h: BaseHTTPRequestHandler, status: int, body: bytes, ctype: str) -> None:
        try:
            h.send_response(status)
            h.send_header("Content-Type", ctype)
            h.send_header("Content-Length", str(len(body)))
            h.send_header("Cache-Control", "no-store")
            h.end_headers()
            h.wfile.write(body)
        except OSError as exc:  # the client went away
            log.debug("count API answer not sent: %s", exc)

    def _json(self, h: BaseHTTPRequestHandler, status: int, value: Any) -> None:
        self._send(h, status, json.dumps(value).encode(), "application/json")

    def _handle(self, h: BaseHTTPRequestHandler) -> None:
        try:
            url = urlparse(h.path)
            path = url.path
            if path not in _PARAMS:
                raise ApiError(404, f"no such endpoint {_show(path)}")
            if path.startswith("/api/") and self.token is not None:
                got = h.headers.get("Authorization", "")
                if not hmac.compare_digest(got.encode(), f"Bearer {self.token}".encode()):
                    raise ApiError(401, "missing or wrong bearer token")
            q = parse_query(path, url.query)
            if path == "/healthz":
                self._send(h, 200, b"ok", "text/plain")
            elif path == "/openapi.json":
                self._json(h, 200, openapi_document(self.url))
            elif path == "/api/v1/counts":
                self._json(h, 200, self.counts())
            elif path == "/api/v1/history":
                self._history(h, q)
            else:
                self._events(h, q)
        except ApiError as exc:
            self._json(h, exc.status, {"error": exc.message})
        except Exception:
            log.exception("count API request %s failed", h.path[:200])
            self._json(h, 500, {"error": "internal error; see the counting service's log"})

    def _history(self, h: BaseHTTPRequestHandler, q: dict[str, str]) -> None:
        now_s = int(time.time())
        resolution = choice_param(q, "resolution", ("minute", "hour"), "minute")
        since, until = time_range(q, now_s - 86_400, now_s + 1)
        site = name_param(q, "site")
        kind = choice_param(q, "kind", ("line", "zone"), None)
        target = name_param(q, "target")
        fmt = choice_param(q, "format", ("json", "csv"), "json")
        if self.history is None:
            raise ApiError(404, "this counting service keeps no history")
        rows = self.history.aggregates(
            site,
            resolution,  # type: ignore[arg-type]
            since,
            until,
            kind=kind,  # type: ignore[arg-type]
            target=target,
        )
        if fmt == "csv":
            self._send(h, 200, rows_to_csv(rows).encode(), "text/csv; charset=utf-8")
        else:
            self._json(h, 200, {"resolution": resolution, "rows": rows_to_json(rows)})

    def _events(self, h: BaseHTTPRequestHandler, q: dict[str, str]) -> None:
        now_s = int(time.time())
        since, until = time_range(q, now_s - 3600, now_s + 1)
        site = name_param(q, "site")
        limit = int_param(q, "limit", 1000, 1, MAX_EVENTS)
        if self.history is None:
            raise ApiError(404, "this counting service keeps no history")
        events = self.history.events(
            site, min(since * 1_000_000_000, _MAX_NS), min(until * 1_000_000_000, _MAX_NS), limit
        )
        self._json(h, 200, {"events": [e.model_dump(mode="json") for e in events]})

    def close(self) -> None:
        """Stop serving."""
        self.server.shutdown()
        self.server.server_close()
