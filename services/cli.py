"""The ``spbtrack`` command: one subcommand per service and tool.

Each command lives in its own module exposing ``register(subparsers)``; ``spbtrack eval <what>`` commands expose
``register_eval(eval_subparsers)``. Modules are imported when the parser is built, so ``spbtrack --help`` lists
every command.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

#: Modules that add top-level commands.
COMMAND_MODULES: tuple[str, ...] = (
    "services.router",
    "services.demo.cli",
    "services.ingestor.cli",
    "services.simulator.cli",
    "services.detector.pillars.cli",
    "services.detector.cli",
    "services.tracker.cli",
    "services.tracker.calibrate",
    "services.counting.cli",
    "services.dashboard.cli",
    "services.mqtt.cli",
    "services.validate.cli",
)

#: Modules that add ``spbtrack eval`` commands.
EVAL_MODULES: tuple[str, ...] = ("services.demo.cli", "services.tracker.kitti.command", "services.detector.eval_cli")

#: The config class each long-running service command loads with ``--config`` ("module:Class").
SERVICE_CONFIGS: dict[str, str] = {
    "router": "services.router:RouterConfig",
    "ingest": "services.ingestor.service:IngestServiceConfig",
    "detect": "services.detector.service:DetectorServiceConfig",
    "track": "services.tracker.service:TrackerServiceConfig",
    "count": "services.counting.service:CountingServiceConfig",
    "dashboard": "services.dashboard.app:DashboardConfig",
}

#: The example config of each service command in ``deploy/config/`` (the files docker-compose mounts).
EXAMPLE_CONFIGS: dict[str, str] = {
    "router": "router.yaml",
    "ingest": "ingestor.yaml",
    "detect": "detector.yaml",
    "track": "tracker.yaml",
    "count": "counting.yaml",
    "dashboard": "dashboard.yaml",
}


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser of ``spbtrack``."""
    parser = argparse.ArgumentParser(
        prog="spbtrack",
        description=(
            "SpbTrack: LiDAR person detection and tracking for buildings. Services exchange msgpack frames over "
            "Eclipse Zenoh: ingest -> detect -> track -> count/dashboard. Run 'spbtrack demo' for the whole "
            "pipeline on a generated office scene, or 'spbtrack <command> --help' for one command."
        ),
    )
    sub = parser.add_subparsers(dest="command", metavar="<command>")
    eval_parser = sub.add_parser("eval", help="accuracy evaluations (KITTI tracking, detector, scenes)")
    eval_sub = eval_parser.add_subparsers(dest="eval_command", metavar="<what>")
    eval_parser.set_defaults(func=lambda args: _missing(eval_parser))
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    for name in EVAL_MODULES:
        importlib.import_module(name).register_eval(eval_sub)
    return parser


def _missing(parser: argparse.ArgumentParser) -> int:
    parser.print_help(sys.stderr)
    return 2


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``spbtrack`` console script; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(func(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
