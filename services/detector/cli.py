"""``spbtrack detect``: one detector worker of a site's pool."""

from __future__ import annotations

import argparse
import logging
import sys

log = logging.getLogger(__name__)


def _cmd_detect(args: argparse.Namespace) -> int:
    from services.detector.service import DetectorService, DetectorServiceConfig
    from shared.config import ConfigError
    from shared.runner import common_overrides, config_error, load_service_config, load_sites, serve

    overrides = common_overrides(args)
    if args.backend:
        overrides["backend"] = args.backend
    try:
        cfg = load_service_config(DetectorServiceConfig, args.config, overrides)
        (site,) = load_sites(cfg.site)
    except ConfigError as exc:
        return config_error(exc)
    return serve("detector", cfg.log, cfg.transport, lambda transport: DetectorService(cfg, site, transport))


def _cmd_relearn(args: argparse.Namespace) -> int:
    from services.detector.service import DetectorServiceConfig, request_relearn
    from shared.config import ConfigError
    from shared.runner import common_overrides, config_error, load_service_config, load_sites

    try:
        cfg = load_service_config(DetectorServiceConfig, args.config, common_overrides(args))
        (site,) = load_sites(cfg.site)
    except ConfigError as exc:
        return config_error(exc)
    if cfg.background_dir is None:
        print("the config keeps no background files (background_dir is unset)", file=sys.stderr)
        return 2
    known = [s.id for s in site.sensors]
    sensors = args.sensor or known
    unknown = sorted(set(sensors) - set(known))
    if unknown:
        print(f"unknown sensors {unknown}; the site has {known}", file=sys.stderr)
        return 2
    for marker in request_relearn(cfg.background_dir, site.site, sensors):
        print(f"relearn requested: {marker}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``detect`` and ``detect-relearn``."""
    p = subparsers.add_parser("detect", help="run one detector worker of a site's pool")
    p.add_argument("--config", default=None, help="service config YAML (DetectorServiceConfig)")
    p.add_argument("--site", default=None, help="site config YAML")
    p.add_argument("--connect", action="append", default=None, help="router endpoint, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--instance", default=None, help="instance id (default <hostname>-<pid>)")
    p.add_argument("--backend", default=None, help="detector backend (default geometric)")
    p.set_defaults(func=_cmd_detect)
    r = subparsers.add_parser(
        "detect-relearn", help="ask the detector workers to relearn the background of some or all sensors"
    )
    r.add_argument("--config", default=None, help="service config YAML (DetectorServiceConfig)")
    r.add_argument("--site", default=None, help="site config YAML")
    r.add_argument("--sensor", action="append", default=None, help="sensor id (repeat; default: every sensor)")
    r.set_defaults(func=_cmd_relearn)
