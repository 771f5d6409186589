"""How a service command starts: config from ``--config`` plus command-line overrides, logs, transport, run, close.

Every long-running command (``ingest``, ``detect``, ``track``, ``count``) does the same around its service: load
the frozen config (flags win over the file, the environment over both), load its site configs, set up logging,
open the transport, build the service, stop on SIGINT/SIGTERM, close. Exit codes: 0 after a clean stop, 2 for a
bad config or arguments, 1 when the transport cannot be opened.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol, TypeVar

from pydantic_settings import BaseSettings

from shared.config import ConfigError, LogConfig, SiteConfig, TransportConfig, load_config, load_site
from shared.service import ServiceContext, install_stop_handlers, setup_logging
from shared.transport import Transport, TransportError, open_transport

S = TypeVar("S", bound=BaseSettings)


class RunnableService(Protocol):
    """A service object: its context (stop event, metrics, health), a blocking ``run`` and ``close``."""

    ctx: ServiceContext

    def run(self) -> None:
        """Serve until ``ctx.stop`` is set."""

    def close(self) -> None:
        """Release everything the service holds."""


def common_overrides(args: argparse.Namespace, sites_field: str = "site") -> dict[str, Any]:
    """Config overrides from the flags every service command shares: ``--site``, ``--connect``, ``--instance``.

    Args:
        args: the parsed arguments (missing attributes are ignored).
        sites_field: ``site`` for one site file, ``sites`` for a list (``--site`` given several times).
    """
    out: dict[str, Any] = {}
    site = getattr(args, "site", None)
    if site:
        out[sites_field] = [str(p) for p in site] if isinstance(site, list) else str(site)
    connect = getattr(args, "connect", None)
    if connect:
        out["transport"] = {"connect": list(connect) if isinstance(connect, list | tuple) else [connect]}
    instance = getattr(args, "instance", None)
    if instance:
        out["instance"] = instance
    return out


def load_service_config(cls: type[S], config: Path | str | None, overrides: dict[str, Any]) -> S:
    """The service config (``ConfigError`` naming the file and field)."""
    return load_config(cls, config, overrides=overrides)


def load_sites(paths: list[Path] | Path | None, field: str = "site") -> list[SiteConfig]:
    """Site configs of a service config's ``site`` or ``sites`` field.

    Raises:
        ConfigError: when there is none, or a file is bad.
    """
    if paths is None or paths == []:
        raise ConfigError(f"no site: give --site FILE (or '{field}' in the config)")
    items = paths if isinstance(paths, list) else [paths]
    return [load_site(p) for p in items]


def serve(
    name: str,
    log_cfg: LogConfig,
    transport_cfg: TransportConfig,
    build: Callable[[Transport], RunnableService],
    command: str | None = None,
) -> int:
    """Set up logging, open the transport, build the service, run it until SIGINT/SIGTERM, close everything.

    Args:
        name: the service name (logs, health).
        log_cfg: logging config.
        transport_cfg: how to reach Zenoh.
        build: makes the service on the open transport; ``ValueError``, ``KeyError`` or ``OSError`` from it are
            reported as a bad configuration (exit code 2).
        command: the ``spbtrack`` subcommand named in error messages (``name`` if None).
    """
    setup_logging(log_cfg, name)
    try:
        with open_transport(transport_cfg) as transport:
            try:
                service = build(transport)
            except (ValueError, KeyError, OSError) as exc:
                print(f"spbtrack {command or name}: {exc}", file=sys.stderr)
                return 2
            install_stop_handlers(service.ctx.stop)
            try:
                service.run()
            finally:
                service.close()
    except TransportError as exc:
        print(exc, file=sys.stderr)
        return 1
    return 0


def config_error(exc: ConfigError) -> int:
    """Print a config error and return the exit code for it."""
    print(exc, file=sys.stderr)
    return 2
