"""``spbtrack track``: the per-site tracker service."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from shared.transport import Transport


log = logging.getLogger(__name__)


def _cmd_track(args: argparse.Namespace) -> int:
    from services.tracker.service import TrackerService, TrackerServiceConfig
    from shared.config import ConfigError
    from shared.runner import common_overrides, config_error, load_service_config, load_sites, serve

    overrides = common_overrides(args)
    if args.checkpoint:
        overrides["checkpoint_path"] = str(args.checkpoint)
    try:
        cfg = load_service_config(TrackerServiceConfig, args.config, overrides)
        (site,) = load_sites(cfg.site)
    except ConfigError as exc:
        return config_error(exc)

    def build(transport: Transport) -> TrackerService:
        service = TrackerService(cfg, site, transport)
        log.info(
            "tracking site %s (%d sensors) at %.1f Hz%s",
            site.site,
            len(site.sensors),
            cfg.rate_hz,
            ", state restored" if service.restored else "",
        )
        print(f"tracker for site {site.site} running", flush=True)
        return service

    return serve("tracker", cfg.log, cfg.transport, build)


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
