"""``spbtrack dashboard``: the web dashboard (ASGI app served by uvicorn, fed from Zenoh)."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


def _cmd_dashboard(args: argparse.Namespace) -> int:
    import uvicorn

    from services.dashboard.app import DashboardConfig, create_app
    from services.dashboard.hub import DashboardHub
    from shared.config import ConfigError, load_config, load_site
    from shared.service import ServiceContext, setup_logging
    from shared.transport import TransportError, open_transport

    overrides: dict[str, Any] = {}
    if args.site:
        overrides["sites"] = [str(p) for p in args.site]
    for name in ("host", "port", "token"):
        if getattr(args, name) is not None:
            overrides[name] = getattr(args, name)
    if args.connect:
        overrides["transport"] = {"connect": args.connect}
    try:
        cfg = load_config(DashboardConfig, args.config, overrides=overrides)
        sites = [load_site(p) for p in cfg.sites]
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        return 2
    if cfg.host not in ("127.0.0.1", "localhost", "::1") and cfg.token is None:
        log.warning("dashboard bound to %s without a token: anyone who reaches it sees the tracks", cfg.host)
    setup_logging(cfg.log, "dashboard")
    try:
        with open_transport(cfg.transport) as transport:
            hubs: list[DashboardHub] = []

            def collect() -> dict[str, Any]:
                return {"drops": hubs[0].bad_messages()} if hubs else {}

            ctx = ServiceContext(
                transport,
                sites[0].site if sites else "all",
                "dashboard",
                cfg.instance,
                cfg.metrics,
                collect_health=collect,
            )
            hub = DashboardHub(transport, sites, cfg.trail_s, registry=ctx.registry)
            hubs.append(hub)
            ctx.start()
            try:
                app = create_app(hub, cfg)
                print(f"dashboard on http://{cfg.host}:{cfg.port}/", flush=True)
                uvicorn.run(app, host=cfg.host, port=cfg.port, log_level="warning", access_log=False)
            finally:
                hub.close()
                ctx.close()
    except TransportError as exc:
        print(exc, file=sys.stderr)
        return 1
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``dashboard``."""
    p = subparsers.add_parser("dashboard", help="serve the web dashboard (top-down view, counts, health)")
    p.add_argument("--site", type=Path, action="append", help="site config YAML to draw (repeat for several)")
    p.add_argument("--config", type=Path, help="dashboard config YAML")
    p.add_argument("--connect", nargs="+", help="router endpoints, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--host", help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, help="HTTP port (default 8090)")
    p.add_argument("--token", help="bearer token required by the page and the API")
    p.set_defaults(func=_cmd_dashboard)
