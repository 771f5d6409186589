"""The ``spbtrack`` command: one subcommand per service and tool.

Each command lives in its own module exposing ``register(subparsers)``; ``spbtrack eval <what>`` commands expose
``register_eval(eval_subparsers)``. ``spbtrack --help`` is built from the :data:`COMMANDS` table alone and
``spbtrack <command>`` imports only its own module, so start-up costs one command's imports, not every one's.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

#: Every top-level command: the module whose ``register(subparsers)`` adds it, and its one-line help. The parser
#: of ``spbtrack --help`` is built from this table alone, and ``spbtrack <command> ...`` imports only that command's
#: module, so no command pays for the imports of the others (tests/foundation/test_cli.py keeps the table equal to
#: what the modules register).
COMMANDS: dict[str, tuple[str, str]] = {
    "router": ("services.router_cli", "run a Zenoh router in this process (the embedded default)"),
    "check": ("services.router_cli", "check an installation: a round trip of messages through a router"),
    "schemas": ("services.router_cli", "write the JSON Schemas of the messages and configs"),
    "demo": (
        "services.demo.parser",
        "run the whole pipeline (router, ingestor, detector, tracker, counting, dashboard) on a scene",
    ),
    "decode": ("services.ingestor.cli", "decode a Hesai pcap capture to .npz (one array per frame) or .pcd files"),
    "ingest": (
        "services.ingestor.cli",
        "decode sensors (live UDP, pcap replay, KITTI folders) and publish PointFrames",
    ),
    "simulate": (
        "services.simulator.cli",
        "generate a scene of walking people as QT128 pcaps, ground truth and a site config",
    ),
    "train-detector": (
        "services.detector.pillars.cli",
        "train the pillar person detector on simulated scenes (resumes from <out>/last.pt)",
    ),
    "detect": ("services.detector.cli", "run one detector worker of a site's pool"),
    "detect-relearn": (
        "services.detector.cli",
        "ask the detector workers to relearn the background of some or all sensors",
    ),
    "track": ("services.tracker.cli", "track the people of one site from every sensor's detections"),
    "calibrate": (
        "services.ingestor.cli",
        "estimate a static sensor's height, roll and pitch from the floor, or with --align every sensor's full pose "
        "against a reference sensor; prints the pose blocks",
    ),
    "count": ("services.counting.cli", "count people in zones and across lines; history API and metrics"),
    "dashboard": ("services.dashboard.cli", "serve the web dashboard (top-down view, counts, health)"),
    "validate": (
        "services.validate.cli",
        "acceptance check: a recording's counts against manual counts or a scene's ground truth",
    ),
    "mqtt": (
        "services.mqtt.cli",
        "bridge a site's occupancy, line counts, events and tracks to MQTT (Home Assistant discovery)",
    ),
}

#: Every ``spbtrack eval`` command: the module whose ``register_eval(subparsers)`` adds it, and its help.
EVAL_COMMANDS: dict[str, tuple[str, str]] = {
    "scene": (
        "services.demo.parser",
        "run the whole pipeline over Zenoh on a generated scene and score it against its ground truth",
    ),
    "kitti": (
        "services.tracker.kitti.parser",
        "KITTI 3D MOT evaluation (Pedestrian, 3D IoU 0.25) of the tracker, or of any tracker's result files",
    ),
    "detector": ("services.detector.eval_parser", "detection figures on a labelled KITTI sequence with points"),
}

#: Modules that add top-level commands.
COMMAND_MODULES: tuple[str, ...] = tuple(dict.fromkeys(module for module, _ in COMMANDS.values()))

#: Modules that add ``spbtrack eval`` commands.
EVAL_MODULES: tuple[str, ...] = tuple(dict.fromkeys(module for module, _ in EVAL_COMMANDS.values()))

#: The config class each long-running service command loads with ``--config`` ("module:Class").
SERVICE_CONFIGS: dict[str, str] = {
    "router": "services.router:RouterConfig",
    "ingest": "services.ingestor.service:IngestServiceConfig",
    "detect": "services.detector.service:DetectorServiceConfig",
    "track": "services.tracker.service:TrackerServiceConfig",
    "count": "services.counting.service:CountingServiceConfig",
    "dashboard": "services.dashboard.app:DashboardConfig",
    "mqtt": "services.mqtt.bridge:MqttBridgeConfig",
}

#: The example config of each service command in ``deploy/config/`` (the files docker-compose mounts).
EXAMPLE_CONFIGS: dict[str, str] = {
    "router": "router.yaml",
    "ingest": "ingestor.yaml",
    "detect": "detector.yaml",
    "track": "tracker.yaml",
    "count": "counting.yaml",
    "dashboard": "dashboard.yaml",
    "mqtt": "mqtt.yaml",
}


#: Thread-pool sizes of the math libraries (OpenMP, which torch also reads, OpenBLAS, MKL, numexpr, Accelerate).
THREAD_POOL_VARS: tuple[str, ...] = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "NUMEXPR_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
)
#: Threads per math pool in a service process unless set: ``$SPBTRACK_THREADS`` or this.
DEFAULT_SERVICE_THREADS = 1


def cap_thread_pools(command: str | None, env: dict[str, str] | os._Environ[str] = os.environ) -> dict[str, str]:
    """Size the math libraries' thread pools of a long-running service process before they are imported.

    A site runs one process per service and one per detector worker on a few cores; pools sized to the machine
    (OpenBLAS and torch start one thread per core) make every process's matrix work compete with the other
    services for every core. Each service command (:data:`SERVICE_CONFIGS`) therefore gets
    ``$SPBTRACK_THREADS`` threads per pool (default :data:`DEFAULT_SERVICE_THREADS`); a variable the user set
    wins. Other commands (training, evaluations, tools) keep the libraries' defaults. Returns what it set.
    """
    if command not in SERVICE_CONFIGS:
        return {}
    threads = env.get("SPBTRACK_THREADS", "").strip() or str(DEFAULT_SERVICE_THREADS)
    if not threads.isdigit() or int(threads) < 1:
        print(
            f"spbtrack: SPBTRACK_THREADS={threads!r} is not a positive integer; using {DEFAULT_SERVICE_THREADS}",
            file=sys.stderr,
        )
        threads = str(DEFAULT_SERVICE_THREADS)
    set_now = {var: threads for var in THREAD_POOL_VARS if not env.get(var)}
    env.update(set_now)
    return set_now


def build_parser(command: str | None = None, eval_command: str | None = None) -> argparse.ArgumentParser:
    """The argument parser of ``spbtrack``.

    Args:
        command: build only this command's full parser (its module is imported); the others are listed by name
            and help only. None builds every command (imports every module).
        eval_command: with ``command="eval"``, the ``eval`` command to build fully; the others are listed only.
    """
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
    full_build = command is None
    for module in COMMAND_MODULES:
        if full_build or COMMANDS.get(command or "", ("",))[0] == module:
            importlib.import_module(module).register(sub)
    for module in EVAL_MODULES:
        if full_build or (command == "eval" and EVAL_COMMANDS.get(eval_command or "", ("",))[0] == module):
            importlib.import_module(module).register_eval(eval_sub)
    for name, (_, help_text) in COMMANDS.items():
        if name not in sub.choices:
            sub.add_parser(name, help=help_text)
    for name, (_, help_text) in EVAL_COMMANDS.items():
        if name not in eval_sub.choices:
            eval_sub.add_parser(name, help=help_text)
    return parser


def _chosen(argv: Sequence[str]) -> tuple[str | None, str | None]:
    """The command (and eval command) named on a command line: the first words that are not options."""
    words = [a for a in argv if not a.startswith("-")]
    command = words[0] if words else None
    eval_command = words[1] if command == "eval" and len(words) > 1 else None
    return command, eval_command


def _missing(parser: argparse.ArgumentParser) -> int:
    parser.print_help(sys.stderr)
    return 2


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``spbtrack`` console script; returns the process exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    command, eval_command = _chosen(argv)
    cap_thread_pools(command)  # before the command's module imports numpy or torch
    parser = build_parser(command or "", eval_command)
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
