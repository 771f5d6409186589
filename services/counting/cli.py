"""``spbtrack count``: the counting consumer (zones, lines, history, metrics)."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from shared.config import ConfigError, load_config
from shared.service import install_stop_handlers, setup_logging
from shared.transport import TransportError, open_transport

log = logging.getLogger(__name__)


def _cmd_count(args: argparse.Namespace) -> int:
    from services.counting.api import HistoryApi
    from services.counting.service import CountingService, CountingServiceConfig, load_sites

    overrides: dict[str, Any] = {}
    if args.site:
        overrides["sites"] = [str(p) for p in args.site]
    if args.connect:
        overrides["transport"] = {"connect": args.connect}
    try:
        cfg = load_config(CountingServiceConfig, args.config, overrides=overrides)
        sites = load_sites(cfg.sites)
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        return 2
    if not sites:
        print("no site to count: give --site FILE (or 'sites' in the config)", file=sys.stderr)
        return 2
    setup_logging(cfg.log, "counting")
    try:
        with open_transport(cfg.transport) as transport:
            service = CountingService(cfg, sites, transport)
            install_stop_handlers(service.ctx.stop)
            api = None
            if cfg.api.enabled:
                api = HistoryApi(service.history, service.counts, cfg.api.host, cfg.api.port, cfg.api.token)
                print(f"count API on {api.url}/api/v1/counts", flush=True)
            log.info("counting sites %s", ", ".join(service.counters))
            try:
                service.run(service.ctx.stop)
            finally:
                if api is not None:
                    api.close()
                service.close()
    except TransportError as exc:
        print(exc, file=sys.stderr)
        return 1
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``count``."""
    p = subparsers.add_parser("count", help="count people in zones and across lines; history API and metrics")
    p.add_argument("--site", type=Path, action="append", help="site config YAML (repeat for several sites)")
    p.add_argument("--config", type=Path, help="counting service config YAML")
    p.add_argument("--connect", nargs="+", help="router endpoints, e.g. tcp/127.0.0.1:7447")
    p.set_defaults(func=_cmd_count)


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``count`` on its own (``python -m services.counting.cli``)."""
    parser = argparse.ArgumentParser(prog="spbtrack")
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["count", *(sys.argv[1:] if argv is None else argv)])
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
