"""``spbtrack track``: the per-site tracker service."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from shared.config import ConfigError, load_config, load_site
from shared.service import install_stop_handlers, setup_logging
from shared.transport import TransportError, open_transport

log = logging.getLogger(__name__)


def _cmd_track(args: argparse.Namespace) -> int:
    from services.tracker.service import TrackerService, TrackerServiceConfig

    overrides: dict[str, Any] = {}
    if args.site:
        overrides["site"] = str(args.site)
    if args.connect:
        overrides["transport"] = {"connect": args.connect}
    if args.checkpoint:
        overrides["checkpoint_path"] = str(args.checkpoint)
    try:
        cfg = load_config(TrackerServiceConfig, args.config, overrides=overrides)
        if cfg.site is None:
            print("no site: give --site FILE (or 'site' in the config)", file=sys.stderr)
            return 2
        site = load_site(cfg.site)
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        return 2
    setup_logging(cfg.log, "tracker")
    try:
        with open_transport(cfg.transport) as transport:
            service = TrackerService(cfg, site, transport)
            install_stop_handlers(service.ctx.stop)
            log.info(
                "tracking site %s (%d sensors) at %.1f Hz%s",
                site.site,
                len(site.sensors),
                cfg.rate_hz,
                ", state restored" if service.restored else "",
            )
            print(f"tracker for site {site.site} running", flush=True)
            try:
                service.run()
            finally:
                service.close()
    except TransportError as exc:
        print(exc, file=sys.stderr)
        return 1
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``track``."""
    p = subparsers.add_parser("track", help="track the people of one site from every sensor's detections")
    p.add_argument("--site", type=Path, help="site config YAML (sensors, poses, zones)")
    p.add_argument("--config", type=Path, help="tracker service config YAML")
    p.add_argument("--connect", nargs="+", help="router endpoints, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--checkpoint", type=Path, help="checkpoint file (overrides the config)")
    p.set_defaults(func=_cmd_track)


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``track`` on its own (``python -m services.tracker.cli``)."""
    parser = argparse.ArgumentParser(prog="spbtrack")
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["track", *(sys.argv[1:] if argv is None else argv)])
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
