"""A small HTTP API over the count history and the live totals (stdlib ``http.server``, one thread per request).

Endpoints (all ``GET``; ``Authorization: Bearer <token>`` required when a token is configured):

* ``/api/v1/counts``: current totals per site and the roll-up over all sites (JSON).
* ``/api/v1/history?resolution=minute|hour&since_s=&until_s=&site=&kind=line|zone&target=&format=json|csv``:
  aggregates; ``since_s`` defaults to 24 h ago, ``until_s`` to now.
* ``/api/v1/events?site=&since_s=&until_s=&limit=``: raw events (JSON).
* ``/healthz``: ``ok``.
"""

from __future__ import annotations

import hmac
import json
import logging
import threading
import time
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any
from urllib.parse import parse_qs, urlparse

from services.counting.history import HistoryStore, rows_to_csv, rows_to_json

log = logging.getLogger(__name__)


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

            def do_GET(self) -> None:
                api._handle(self)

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
        h.send_response(status)
        h.send_header("Content-Type", ctype)
        h.send_header("Content-Length", str(len(body)))
        h.send_header("Cache-Control", "no-store")
        h.end_headers()
        h.wfile.write(body)

    def _json(self, h: BaseHTTPRequestHandler, status: int, value: Any) -> None:
        self._send(h, status, json.dumps(value).encode(), "application/json")

    def _handle(self, h: BaseHTTPRequestHandler) -> None:
        url = urlparse(h.path)
        if url.path == "/healthz":
            self._send(h, 200, b"ok", "text/plain")
            return
        if self.token is not None:
            got = h.headers.get("Authorization", "")
            if not hmac.compare_digest(got.encode(), f"Bearer {self.token}".encode()):
                self._json(h, 401, {"error": "missing or wrong bearer token"})
                return
        q = {k: v[-1] for k, v in parse_qs(url.query).items()}
        try:
            if url.path == "/api/v1/counts":
                self._json(h, 200, self.counts())
            elif url.path == "/api/v1/history":
                self._history(h, q)
            elif url.path == "/api/v1/events":
                self._events(h, q)
            else:
                self._json(h, 404, {"error": f"no such endpoint {url.path}"})
        except ValueError as exc:
            self._json(h, 400, {"error": str(exc)})
        except Exception as exc:
            log.exception("count API request %s failed", h.path)
            self._json(h, 500, {"error": str(exc)})

    @staticmethod
    def _int(q: dict[str, str], name: str, default: int) -> int:
        if name not in q:
            return default
        try:
            return int(float(q[name]))
        except ValueError:
            raise ValueError(f"{name} must be a number, got {q[name]!r}") from None

    def _history(self, h: BaseHTTPRequestHandler, q: dict[str, str]) -> None:
        if self.history is None:
            self._json(h, 404, {"error": "this counting service keeps no history"})
            return
        now_s = int(time.time())
        resolution = q.get("resolution", "minute")
        if resolution not in ("minute", "hour"):
            raise ValueError(f"resolution must be minute or hour, got {resolution!r}")
        kind = q.get("kind")
        if kind not in (None, "line", "zone"):
            raise ValueError(f"kind must be line or zone, got {kind!r}")
        fmt = q.get("format", "json")
        if fmt not in ("json", "csv"):
            raise ValueError(f"format must be json or csv, got {fmt!r}")
        rows = self.history.aggregates(
            q.get("site"),
            resolution,  # type: ignore[arg-type]
            self._int(q, "since_s", now_s - 86_400),
            self._int(q, "until_s", now_s + 1),
            kind=kind,  # type: ignore[arg-type]
            target=q.get("target"),
        )
        if fmt == "csv":
            self._send(h, 200, rows_to_csv(rows).encode(), "text/csv; charset=utf-8")
        else:
            self._json(h, 200, {"resolution": resolution, "rows": rows_to_json(rows)})

    def _events(self, h: BaseHTTPRequestHandler, q: dict[str, str]) -> None:
        if self.history is None:
            self._json(h, 404, {"error": "this counting service keeps no history"})
            return
        now_s = int(time.time())
        since = self._int(q, "since_s", now_s - 3600) * 1_000_000_000
        until = self._int(q, "until_s", now_s + 1) * 1_000_000_000
        limit = min(max(self._int(q, "limit", 1000), 1), 100_000)
        events = self.history.events(q.get("site"), since, until, limit)
        self._json(h, 200, {"events": [e.model_dump(mode="json") for e in events]})

    def close(self) -> None:
        """Stop serving."""
        self.server.shutdown()
        self.server.server_close()
