"""Commands of the ingestor: ``spbtrack decode`` (offline capture decoding), ``spbtrack ingest`` (the service) and
``spbtrack calibrate`` (a sensor's pose from the static scene). The parsers import no numpy; each handler imports
its own code."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any

from shared.hesai import MODELS

#: The option presets of ``spbtrack decode`` (``services.ingestor.profiles.PROFILES``, spelled out here so that
#: ``--help`` imports no decoder; tests/foundation/test_cli.py keeps the two equal).
PROFILE_NAMES: tuple[str, ...] = ("default", "nebula", "sdk")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``decode``, ``ingest`` and ``calibrate`` commands."""
    p = subparsers.add_parser(
        "decode",
        help="decode a Hesai pcap capture to .npz (one array per frame) or .pcd files",
        description="Decode a classic pcap of Hesai QT128/XT32/QT64 packets into frames. --profile nebula|sdk "
        "presets every option to reproduce that driver's output (frame cut, firing-time correction, range "
        "limits, dual-return filtering, its native axes); 'default' is the ingest service's settings "
        "(x forward, y left, z up).",
    )
    p.add_argument("pcap", help="classic pcap file")
    p.add_argument("--out", required=True, help="output: FILE.npz (frame_0000, ...) or FILE.pcd (FILE_0000.pcd...)")
    p.add_argument("--profile", choices=PROFILE_NAMES, default="default", help="option preset (default: default)")
    p.add_argument("--model", choices=MODELS.names(), help="sensor model (default: detect)")
    p.add_argument("--port", type=int, help="keep only UDP datagrams to this destination port")
    p.add_argument("--source", help="keep only datagrams from this source address")
    ft = p.add_mutually_exclusive_group()
    ft.add_argument("--firetime", dest="firetime", action="store_true", default=None, help="firing-time correction on")
    ft.add_argument("--no-firetime", dest="firetime", action="store_false", help="firing-time correction off")
    p.add_argument("--cut", choices=("channel", "packet"), help="frame cut rule (overrides the profile)")
    p.add_argument("--cut-angle", type=float, help="cut / frame start azimuth in degrees")
    p.add_argument("--min-range", type=float, help="minimum range, m")
    p.add_argument("--max-range", type=float, help="maximum range, m")
    p.add_argument("--zero-slots", action="store_true", help="emit empty slots as (0, 0, 0) (the SDK's habit)")
    p.add_argument("--calibration", help="the unit's angle correction CSV (default: the nominal file)")
    p.add_argument("--firetime-file", help="firetime CSV (default: the nominal file)")
    p.add_argument("--complete-only", action="store_true", help="write only complete frames")
    p.set_defaults(func=_decode_main)

    q = subparsers.add_parser(
        "ingest",
        help="decode sensors (live UDP, pcap replay, KITTI folders) and publish PointFrames",
        description="Run the sensors of a site config and publish spb/<site>/<sensor>/points, with metrics, "
        "health and a liveliness token. Stops cleanly on SIGINT/SIGTERM.",
    )
    q.add_argument("--site", type=Path, help="site config YAML (or 'site' in the service config)")
    q.add_argument("--sensor", action="append", help="sensor id to run (repeat; default: every sensor)")
    q.add_argument("--config", type=Path, help="ingest service config YAML")
    q.add_argument("--connect", nargs="+", help="router endpoints, e.g. tcp/127.0.0.1:7447")
    q.add_argument("--exit-at-end", action="store_true", help="stop when every (non-looping) replay has ended")
    q.set_defaults(func=_ingest_main)

    c = subparsers.add_parser(
        "calibrate",
        help="estimate a static sensor's height, roll and pitch from the floor, or with --align every sensor's full "
        "pose against a reference sensor; prints the pose blocks",
    )
    c.add_argument(
        "recording",
        nargs="*",
        type=Path,
        help="pcap, KITTI .bin or .npy points (sensor frame); with --align: a folder written by spbtrack simulate "
        "(or holding <sensor>.pcap files), pcaps named <sensor>.pcap, or SENSOR=PATH pairs (default: the pcap "
        "sources of --config)",
    )
    c.add_argument(
        "--align",
        action="store_true",
        help="align every sensor of --config to a reference sensor from the static scene (yaw, x, y, height, roll, "
        "pitch)",
    )
    c.add_argument("--config", type=Path, help="--align: site config YAML with the sensors' rough poses")
    c.add_argument("--reference", help="--align: sensor that defines the site frame (default: the config's first)")
    c.add_argument("--out", type=Path, help="--align: write the site config with the aligned poses to this file")
    c.add_argument(
        "--yaw-search-deg", type=float, default=12.0, help="--align: largest yaw error of a rough pose, degrees"
    )
    c.add_argument(
        "--min-mutual-inliers",
        type=int,
        default=None,
        help="--align: fewer mutual inliers with the reference fails a sensor (default 100)",
    )
    c.add_argument("--model", choices=MODELS.names(), help="sensor model of a pcap (detected when unset)")
    c.add_argument("--frames", type=int, default=10, help="frames to use (default 10)")
    c.add_argument("--site", help="live: site id")
    c.add_argument("--sensor", help="live: sensor id")
    c.add_argument("--connect", nargs="+", default=["tcp/127.0.0.1:7447"], help="live: router endpoints")
    c.add_argument("--timeout-s", type=float, default=10.0, help="live: how long to wait for frames")
    c.add_argument("--max-tilt-deg", type=float, default=30.0, help="largest floor tilt in the sensor frame")
    c.add_argument(
        "--mount",
        choices=["upright", "inverted", "any"],
        default="upright",
        help="upright (default), inverted (hung upside down from a ceiling) or any",
    )
    c.add_argument(
        "--min-inlier-fraction",
        type=float,
        default=None,
        help="--align: a smaller share of a sensor's wall points near the reference fails it (default 0.15)",
    )
    c.add_argument("--min-height-m", type=float, default=0.3, help="the floor is at least this far below, metres")
    c.add_argument("--threshold-m", type=float, default=0.03, help="RANSAC inlier distance, metres")
    c.add_argument("--iterations", type=int, default=500, help="RANSAC hypotheses")
    c.add_argument("--x-m", type=float, default=0.0, help="sensor x in the site plan (printed as given)")
    c.add_argument("--y-m", type=float, default=0.0, help="sensor y in the site plan (printed as given)")
    c.add_argument("--yaw-deg", type=float, default=0.0, help="sensor yaw in the site plan (printed as given)")
    c.set_defaults(func=_calibrate_main)


def _decode_main(args: argparse.Namespace) -> int:
    from services.ingestor.decode_tool import DecodeToolError, decode_capture_report, write_frames
    from shared.hesai.calibration import CalibrationError
    from shared.hesai.pcap import PcapError

    overrides: dict[str, Any] = {}
    if args.firetime is not None:
        overrides["firetime_correction"] = args.firetime
    for key, value in (
        ("cut", args.cut),
        ("cut_angle_deg", args.cut_angle),
        ("min_range_m", args.min_range),
        ("max_range_m", args.max_range),
        ("angle_calibration_path", args.calibration),
        ("firetime_path", args.firetime_file),
    ):
        if value is not None:
            overrides[key] = value
    if args.zero_slots:
        overrides["emit_zero_slots"] = True
    try:
        frames, ingestor, skipped = decode_capture_report(
            args.pcap, args.profile, args.model, args.port, args.source, **overrides
        )
        if args.complete_only:
            frames = [f for f in frames if f.complete]
        written = write_frames(args.out, frames)
    except (DecodeToolError, PcapError, CalibrationError, ValueError) as exc:
        text = str(exc)
        print(f"spbtrack decode: {text if args.pcap in text else f'{args.pcap}: {text}'}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"spbtrack decode: {exc.filename or args.pcap}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    c = ingestor.counters
    all_drops = {**skipped, **dict(c.drops)}
    drops = ", ".join(f"{k}={v}" for k, v in sorted(all_drops.items()) if v) or "none"
    print(
        f"{len(frames)} frames ({sum(f.complete for f in frames)} complete), {c.packets} packets decoded, "
        f"drops: {drops}; lost packets {c.lost_packets}; wrote {len(written)} file(s) to {args.out}"
    )
    if skipped.get("truncated"):
        print(f"spbtrack decode: warning: {args.pcap} is truncated (it ends inside a record)", file=sys.stderr)
    return 0


def _ingest_main(args: argparse.Namespace) -> int:
    from services.ingestor.memory import keep_freed_memory

    keep_freed_memory()  # before the first frame's arrays are allocated (see the module)
    from services.ingestor.service import IngestService, IngestServiceConfig, chosen_sensors
    from shared.config import ConfigError
    from shared.runner import common_overrides, config_error, load_service_config, load_sites, serve
    from shared.transport import Transport

    overrides = common_overrides(args)
    if args.sensor:
        overrides["sensors"] = list(args.sensor)
    if args.exit_at_end:
        overrides["exit_at_end"] = True
    try:
        cfg = load_service_config(IngestServiceConfig, args.config, overrides)
        (site,) = load_sites(cfg.site)
    except ConfigError as exc:
        return config_error(exc)
    try:  # an unusable recording is refused here, before any connection attempt
        chosen_sensors(cfg, site)
    except (ValueError, KeyError) as exc:
        print(f"spbtrack ingest: {exc}", file=sys.stderr)
        return 2

    def build(transport: Transport) -> IngestService:
        service = IngestService(cfg, site, transport)
        logging.getLogger("services.ingestor").info("ingesting %s: %s", site.site, ", ".join(service.states))
        return service

    return serve("ingestor", cfg.log, cfg.transport, build, command="ingest")


def _calibrate_main(args: argparse.Namespace) -> int:
    from services.ingestor.calibrate_tool import run_calibrate

    return run_calibrate(args)
