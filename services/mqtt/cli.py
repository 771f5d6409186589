"""``spbtrack mqtt``: the MQTT bridge of one site (occupancy, line counts, events, tracks; Home Assistant)."""

from __future__ import annotations

import argparse
from pathlib import Path


def _cmd_mqtt(args: argparse.Namespace) -> int:
    # Imported here: 'spbtrack mqtt --help' needs none of it.
    from services.mqtt.bridge import MqttBridge, MqttBridgeConfig
    from shared.config import ConfigError
    from shared.runner import common_overrides, config_error, load_service_config, load_sites, serve
    from shared.transport import Transport

    overrides = common_overrides(args)
    if args.broker:
        host, _, port = args.broker.rpartition(":")
        if not host or not port.isdigit():
            print(f"spbtrack mqtt: --broker {args.broker!r}: expected HOST:PORT")
            return 2
        overrides["broker"] = {"host": host, "port": int(port)}
    try:
        cfg = load_service_config(MqttBridgeConfig, args.config, overrides)
        (site,) = load_sites(cfg.site)
    except ConfigError as exc:
        return config_error(exc)

    def build(transport: Transport) -> MqttBridge:
        bridge = MqttBridge(cfg, site, transport)
        print(
            f"bridging site {site.site} to mqtt://{cfg.broker.host}:{cfg.broker.port} under {cfg.topic_prefix}/",
            flush=True,
        )
        return bridge

    return serve("mqtt", cfg.log, cfg.transport, build, command="mqtt")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``mqtt``."""
    p = subparsers.add_parser(
        "mqtt", help="bridge a site's occupancy, line counts, events and tracks to MQTT (Home Assistant discovery)"
    )
    p.add_argument("--config", type=Path, help="bridge config YAML (see deploy/config/mqtt.yaml)")
    p.add_argument("--site", type=Path, help="site config YAML")
    p.add_argument("--connect", nargs="+", help="Zenoh endpoints, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--broker", help="MQTT broker HOST:PORT (overrides the config)")
    p.add_argument("--instance", help="instance id")
    p.set_defaults(func=_cmd_mqtt)
