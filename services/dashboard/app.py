"""The dashboard web app (ASGI, Starlette): one page, a JSON API and a server-sent-event stream per site.

Routes:

* ``/``: the page (top-down view, counts, history chart, site selector, health panel).
* ``/api/sites``: the known sites. ``/api/state?site=S``: one site's current state (JSON).
* ``/api/services``: services up (liveliness) with their last health.
* ``/api/history?site=S&hours=H``: per-minute in/out and zone aggregates, fetched from the counting service's API.
* ``/events?site=S``: ``text/event-stream`` of the site's state at ``push_rate_hz``.
* ``/healthz``: ``ok`` (never needs the token).

With a bearer token configured every other route needs ``Authorization: Bearer <token>`` or ``?token=<token>``
(the page passes it on to the API and the event stream, which cannot set headers).
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import math
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import AsyncIterator
from importlib import resources
from pathlib import Path
from typing import Any

from pydantic import Field
from starlette.applications import Starlette
from starlette.middleware import Middleware
from starlette.requests import Request
from starlette.responses import HTMLResponse, JSONResponse, PlainTextResponse, Response, StreamingResponse
from starlette.routing import Route
from starlette.types import ASGIApp, Receive, Scope, Send

from services.dashboard.hub import DashboardHub
from shared.config import LogConfig, MetricsConfig, ServiceSettings, TransportConfig

log = logging.getLogger(__name__)

HISTORY_MAX_HOURS = 72.0
HISTORY_MIN_HOURS = 0.1
MAX_SITE_CHARS = 128


class QueryError(ValueError):
    """A query parameter out of its range or not of its type (answered with 400 and a JSON error)."""


def query_float(request: Request, name: str, default: float, low: float, high: float) -> float:
    """The query parameter ``name`` as a finite float in ``[low, high]`` (``default`` when absent).

    Raises:
        QueryError: not a decimal number, not finite, or outside the range.
    """
    raw = request.query_params.get(name)
    if raw is None:
        return default
    text = raw.strip()
    try:
        # float() alone would take "nan", "inf", "1_0" and hex-looking text in some forms: only plain decimals pass.
        if not text or any(c not in "0123456789+-.eE" for c in text):
            raise ValueError(text)
        value = float(text)
    except ValueError:
        raise QueryError(f"{name} must be a number, got {raw[:40]!r}") from None
    if not math.isfinite(value) or not low <= value <= high:
        raise QueryError(f"{name} must be a finite number from {low:g} to {high:g}, got {raw[:40]!r}")
    return value


def history_base_url(url: str) -> str:
    """The counting service's base URL from a configured one, with or without a trailing ``/api/v1``."""
    base = url.rstrip("/")
    if base.endswith("/api/v1"):
        base = base[: -len("/api/v1")]
    return base


class DashboardConfig(ServiceSettings, env_prefix="SPB_DASH__"):
    """Config of ``spbtrack dashboard``."""

    sites: list[Path] = Field(default_factory=list, description="Site config YAML files (geometry to draw)")
    host: str = Field("127.0.0.1", description="Bind address; localhost unless exposed on purpose")
    port: int = Field(8090, ge=0, le=65535, description="HTTP port")
    token: str | None = Field(None, description="Bearer token required by every page and API call when set")
    instance: str | None = Field(None, description="Instance id; <hostname>-<pid> when unset")
    transport: TransportConfig = Field(default_factory=TransportConfig, description="Zenoh connection")
    metrics: MetricsConfig = Field(default_factory=lambda: MetricsConfig(enabled=False), description="Prometheus")
    log: LogConfig = Field(default_factory=LogConfig, description="Logging")
    trail_s: float = Field(10.0, gt=0.0, le=600.0, description="Length of the track trails drawn, seconds")
    push_rate_hz: float = Field(10.0, gt=0.0, le=60.0, description="State pushes per second to each browser")
    history_url: str | None = Field(
        "http://127.0.0.1:8091", description="Base URL of the counting service's history API; unset hides the chart"
    )
    history_token: str | None = Field(None, description="Bearer token of the counting service's API")
    history_hours: float = Field(6.0, gt=0.0, le=HISTORY_MAX_HOURS, description="Hours of history charted")


def _page() -> str:
    return resources.files("services.dashboard").joinpath("index.html").read_text(encoding="utf-8")


class _TokenGate:
    """ASGI middleware: every HTTP request but ``/healthz`` needs the bearer token (header or ``?token=``)."""

    def __init__(self, app: ASGIApp, token: str | None) -> None:
        self.app = app
        self.token = token

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or self.token is None or scope.get("path") == "/healthz":
            await self.app(scope, receive, send)
            return
        request = Request(scope)
        header = request.headers.get("authorization", "")
        query = request.query_params.get("token", "")
        want = self.token.encode()
        if hmac.compare_digest(header.encode(), b"Bearer " + want) or hmac.compare_digest(query.encode(), want):
            await self.app(scope, receive, send)
            return
        await JSONResponse({"error": "missing or wrong bearer token"}, status_code=401)(scope, receive, send)


def _fetch_history(cfg: DashboardConfig, site: str, hours: float) -> dict[str, Any]:
    if cfg.history_url is None:
        return {"available": False, "reason": "no counting history configured"}
    now_s = int(time.time())
    query = urllib.parse.urlencode(
        {"site": site, "resolution": "minute", "since_s": now_s - int(hours * 3600), "until_s": now_s + 60}
    )
    req = urllib.request.Request(f"{history_base_url(cfg.history_url)}/api/v1/history?{query}")
    if cfg.history_token:
        req.add_header("Authorization", f"Bearer {cfg.history_token}")
    try:
        with urllib.request.urlopen(req, timeout=3.0) as resp:
            body = json.loads(resp.read())
    except urllib.error.HTTPError as exc:
        return {"available": False, "reason": f"counting history answered HTTP {exc.code}"}
    except (urllib.error.URLError, OSError, ValueError) as exc:
        return {"available": False, "reason": f"counting history unreachable: {exc}"}
    buckets: dict[int, dict[str, int]] = {}
    for row in body.get("rows", []):
        b = buckets.setdefault(int(row["bucket_s"]), {"in": 0, "out": 0, "occupancy_max": 0})
        if row["kind"] == "line":
            b["in"] += int(row["n_in"])
            b["out"] += int(row["n_out"])
        else:
            b["occupancy_max"] = max(b["occupancy_max"], int(row["occupancy_max"]))
    series = [{"bucket_s": k, **v} for k, v in sorted(buckets.items())]
    return {"available": True, "site": site, "hours": hours, "resolution": "minute", "series": series}


def create_app(hub: DashboardHub, cfg: DashboardConfig) -> Starlette:
    """The ASGI app over ``hub``."""
    page = _page()

    async def index(request: Request) -> Response:
        return HTMLResponse(page, headers={"Cache-Control": "no-store"})

    async def healthz(request: Request) -> Response:
        return PlainTextResponse("ok")

    async def sites(request: Request) -> Response:
        return JSONResponse({"sites": hub.sites()})

    def _site(request: Request) -> str | None:
        site = request.query_params.get("site")
        known = hub.sites()
        if site is None and known:
            return known[0]
        if site is not None and len(site) > MAX_SITE_CHARS:
            raise QueryError(f"site must be at most {MAX_SITE_CHARS} characters")
        return site if site in known else None

    async def state(request: Request) -> Response:
        site = _site(request)
        snap = hub.state(site) if site else None
        if snap is None:
            return JSONResponse({"error": "unknown site", "sites": hub.sites()}, status_code=404)
        return JSONResponse(snap)

    async def services(request: Request) -> Response:
        return JSONResponse({"services": hub.services()})

    async def history(request: Request) -> Response:
        site = _site(request)
        if site is None:
            return JSONResponse({"error": "unknown site"}, status_code=404)
        hours = query_float(request, "hours", cfg.history_hours, HISTORY_MIN_HOURS, HISTORY_MAX_HOURS)
        data = await asyncio.to_thread(_fetch_history, cfg, site, hours)
        return JSONResponse(data)

    async def events(request: Request) -> Response:
        site = _site(request)
        if site is None:
            return JSONResponse({"error": "unknown site"}, status_code=404)
        period_s = 1.0 / cfg.push_rate_hz

        async def stream() -> AsyncIterator[bytes]:
            yield b"retry: 1000\n\n"
            last_services = 0.0
            while True:
                if await request.is_disconnected():
                    return
                snap = hub.state(site) or {}
                now = time.monotonic()
                if now - last_services >= 1.0:
                    snap["services"] = hub.services()
                    last_services = now
                yield f"data: {json.dumps(snap, separators=(',', ':'))}\n\n".encode()
                await asyncio.sleep(period_s)

        return StreamingResponse(
            stream(), media_type="text/event-stream", headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"}
        )

    routes = [
        Route("/", index),
        Route("/healthz", healthz),
        Route("/api/sites", sites),
        Route("/api/state", state),
        Route("/api/services", services),
        Route("/api/history", history),
        Route("/events", events),
    ]

    async def bad_query(request: Request, exc: Exception) -> Response:
        return JSONResponse({"error": str(exc)}, status_code=400)

    async def failed(request: Request, exc: Exception) -> Response:
        # The exception goes to the log, never to the client.
        log.error("%s %s failed", request.method, request.url.path, exc_info=exc)
        return JSONResponse({"error": "internal error; see the dashboard's log"}, status_code=500)

    return Starlette(
        routes=routes,
        middleware=[Middleware(_TokenGate, token=cfg.token)],
        exception_handlers={QueryError: bad_query, Exception: failed},
    )


class BackgroundServer:
    """Serve an ASGI app with uvicorn in a daemon thread (the embedded default and tests).

    Args:
        app: the ASGI app.
        host: bind address.
        port: TCP port; 0 picks a free one.
    """

    def __init__(self, app: ASGIApp, host: str = "127.0.0.1", port: int = 0) -> None:
        import socket
        import threading

        import uvicorn

        if port == 0:
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                s.bind((host, 0))
                port = int(s.getsockname()[1])
        self.host, self.port = host, port
        config = uvicorn.Config(
            app,
            host=host,
            port=port,
            log_level="warning",
            access_log=False,
            lifespan="off",
            timeout_graceful_shutdown=1,
        )
        self.server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self.server.run, name="dashboard-http", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + 10.0
        while not self.server.started:
            if time.monotonic() > deadline or not self._thread.is_alive():
                raise RuntimeError(f"the dashboard server did not start on {host}:{port}")
            time.sleep(0.02)

    @property
    def url(self) -> str:
        """Base URL of the server."""
        return f"http://{self.host}:{self.port}"

    def close(self) -> None:
        """Stop serving (open event streams are cut after a second)."""
        self.server.should_exit = True
        self._thread.join(timeout=5.0)
