"""``spbtrack count``: the counting consumer (zones, lines, history, metrics)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from shared.transport import Transport


log = logging.getLogger(__name__)


class _CountingWithApi:
    """The counting service plus its history HTTP API, run and closed together."""

    def __init__(self, service: Any, api: Any) -> None:
        self.service = service
        self.api = api
        self.ctx = service.ctx

    def run(self) -> None:
        self.service.run(self.ctx.stop)

    def close(self) -> None:
        if self.api is not None:
            self.api.close()
        self.service.close()


def _cmd_count(args: argparse.Namespace) -> int:
    from services.counting.api import HistoryApi
    from services.counting.service import CountingService, CountingServiceConfig
    from shared.config import ConfigError
    from shared.runner import common_overrides, config_error, load_service_config, load_sites, serve

    try:
        cfg = load_service_config(CountingServiceConfig, args.config, common_overrides(args, sites_field="sites"))
        sites = load_sites(cfg.sites, field="sites")
    except ConfigError as exc:
        return config_error(exc)

    def build(transport: Transport) -> _CountingWithApi:
        service = CountingService(cfg, sites, transport)
        api = None
        if cfg.api.enabled:
            api = HistoryApi(service.history, service.counts, cfg.api.host, cfg.api.port, cfg.api.token)
            print(f"count API on {api.url}/api/v1/counts", flush=True)
        log.info("counting sites %s", ", ".join(service.counters))
        return _CountingWithApi(service, api)

    return serve("counting", cfg.log, cfg.transport, build, command="count")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``count``."""
    p = subparsers.add_parser("count", help="count people in zones and across lines; history API and metrics")
    p.add_argument("--site", type=Path, action="append", help="site config YAML (repeat for several sites)")
    p.add_argument("--config", type=Path, help="counting service config YAML")
    p.add_argument("--connect", nargs="+", help="router endpoints, e.g. tcp/127.0.0.1:7447")
    p.set_defaults(func=_cmd_count)
