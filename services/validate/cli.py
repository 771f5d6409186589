"""``spbtrack validate``: run the pipeline cores on a recording and check its counts against a reference.

The recording is a generated scene folder (``spbtrack simulate``: ``site.yaml``, the pcaps and ``ground_truth/``)
or a site config YAML whose sensors have pcap sources. The reference is a CSV file of manual counts (``--counts``,
with an optional ``--occupancy`` file) or, for a generated scene, its ground truth. The counts come from the same
pure cores as the live services, run in this one process on the recorded sensor time (as ``spbtrack eval scene
--offline``), so the manual counts' times line up with the recording.

Exit code: 0 pass, 1 fail, 2 bad input (a missing or malformed file: the message names it).
See docs/validate.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from services.simulator.groundtruth import GroundTruth
    from services.validate.core import Crossing, OccupancySample
    from services.validate.reference import CountRow, OccupancyRow
    from shared.config import SiteConfig

PROG = "spbtrack validate"


class InputError(Exception):
    """Bad input: printed, exit code 2."""


def _site_and_truth(recording: Path) -> tuple[Path, SiteConfig, GroundTruth | None]:
    from services.simulator.groundtruth import load_ground_truth
    from shared.config import load_site

    if recording.is_dir():
        site_path = recording / "site.yaml"
        if not site_path.is_file():
            raise InputError(f"{site_path}: no such file (a recording folder holds the site.yaml of its sensors)")
        gt = load_ground_truth(recording) if (recording / "ground_truth").is_dir() else None
        return site_path, load_site(site_path), gt
    if not recording.is_file():
        raise InputError(f"{recording}: no such file or folder")
    return recording, load_site(recording), None


def _check_recordings(site_path: Path, site: SiteConfig) -> None:
    from shared.config import PcapSource

    if not site.sensors:
        raise InputError(f"{site_path}: the site has no sensors")
    for sensor in site.sensors:
        src = sensor.source
        if not isinstance(src, PcapSource):
            raise InputError(
                f"{site_path}: sensor {sensor.id} has a {src.kind} source; validate runs on recordings (pcap sources)"
            )
        if not Path(src.path).is_file():
            raise InputError(f"{src.path}: no such file (the recording of sensor {sensor.id} in {site_path})")


def _line_targets(items: list[str], lines: list[str]) -> dict[str, float]:
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep:
            raise InputError(f"--line-target {item!r}: expected LINE=PERCENT, e.g. door=10")
        if name not in lines:
            raise InputError(f"--line-target {item!r}: {name!r} is not a line of the site ({', '.join(lines)})")
        try:
            out[name] = float(value)
        except ValueError:
            raise InputError(f"--line-target {item!r}: {value!r} is not a number") from None
    return out


def run_counts(
    site: SiteConfig, args: argparse.Namespace
) -> tuple[list[Crossing], list[tuple[int, dict[str, int]]], int, int, int]:
    """The pipeline cores on the site's recordings (services/demo/offline.py).

    Returns the counted crossings, the occupancy per TrackFrame, the recording's first and last scan stamps and
    the number of TrackFrames.
    """
    from services.counting.service import CountingServiceConfig
    from services.demo.offline import detect_sensor, track_and_count
    from services.detector.service import DetectorServiceConfig
    from services.tracker.service import TrackerServiceConfig
    from services.validate.core import Crossing
    from shared.config import load_config

    # As 'spbtrack eval scene --offline': the config files (if any), then the environment.
    det_cfg = load_config(DetectorServiceConfig, args.detect_config)
    backend = det_cfg.backend if args.detect_config else args.backend
    track_cfg = load_config(TrackerServiceConfig, args.track_config)
    counting = load_config(CountingServiceConfig, args.count_config).counting if args.count_config else None
    cache = Path(args.cache_dir) if args.cache_dir else None
    dets = {s.id: detect_sensor(s, backend, dict(det_cfg.detector), cache) for s in site.sensors}
    stamps = [t for d in dets.values() for t in d.stamps_ns]
    if not stamps:
        raise InputError("the recording has no scans (every sensor's pcap is empty or unreadable)")
    frames, events, occupancy = track_and_count(site, dets, track_cfg, counting)
    counted = [Crossing(e.stamp_ns, e.line, e.direction) for e in events if e.line and e.direction]
    return counted, occupancy, min(stamps), max(stamps), len(frames)


def _iso(stamp_ns: int) -> str:
    return datetime.fromtimestamp(stamp_ns / 1e9, tz=UTC).isoformat(timespec="milliseconds")


def validate(args: argparse.Namespace) -> dict[str, Any]:
    """Build the report of ``spbtrack validate`` (raises InputError, ConfigError, GroundTruthError,
    ReferenceInputError on bad input)."""
    from pydantic import ValidationError

    from services.validate.core import ValidationTargets, build_report
    from services.validate.reference import (
        ground_truth_crossings,
        ground_truth_occupancy,
        load_counts_csv,
        load_occupancy_csv,
        resolve_counts,
        resolve_occupancy,
        site_zone,
    )

    recording = Path(args.recording)
    site_path, site, gt = _site_and_truth(recording)
    _check_recordings(site_path, site)
    lines = [line.id for line in site.lines]
    zones = [z.id for z in site.zones]
    try:
        targets = ValidationTargets(
            count_error_pct=args.target_count_error_pct,
            line_error_pct=_line_targets(args.line_target or [], lines),
            tolerance_s=args.tolerance_s,
            occupancy_mae=args.target_occupancy_mae,
        )
    except ValidationError as exc:
        msgs = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors())
        raise InputError(f"bad target: {msgs}") from None
    if args.occupancy and not args.counts:
        raise InputError("--occupancy needs --counts (the manual occupancy goes with manual counts)")
    count_rows: list[CountRow] | None = None
    occ_rows: list[OccupancyRow] | None = None
    if args.counts:
        # Read the files before the long pipeline run, so a bad row is reported at once.
        tz = site_zone(site.timezone)
        count_rows = load_counts_csv(args.counts, lines, tz)
        if args.occupancy:
            occ_rows = load_occupancy_csv(args.occupancy, zones, tz)
    elif gt is None:
        raise InputError(
            f"{recording}: no reference to check against: give --counts FILE (manual counts), or a generated "
            "scene folder with its ground_truth/"
        )
    if args.html:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise InputError("--html needs matplotlib in this Python environment (pip install matplotlib)") from None
    counted, occupancy, start_ns, end_ns, n_frames = run_counts(site, args)
    slack_ns = round(targets.tolerance_s * 1e9)
    reference_occ: list[OccupancySample] | None
    if count_rows is not None:
        reference = resolve_counts(args.counts, count_rows, start_ns, end_ns, slack_ns)
        reference_occ = None
        description = f"the manual counts {args.counts}"
        if occ_rows is not None:
            reference_occ = resolve_occupancy(args.occupancy, occ_rows, start_ns, end_ns, slack_ns)
            description += f" and occupancy {args.occupancy}"
        ref_info: dict[str, Any] = {"kind": "csv", "counts": str(args.counts), "occupancy": args.occupancy}
        gap_ns = slack_ns
    else:
        assert gt is not None
        reference = ground_truth_crossings(gt)
        reference_occ = ground_truth_occupancy(gt)
        description = f"the ground truth of the generated scene {recording}"
        ref_info = {"kind": "ground_truth", "path": str(recording / "ground_truth")}
        gap_ns = gt.period_ns // 2
    ref_info["description"] = description
    report = build_report(counted, reference, occupancy, reference_occ, lines, zones, targets, start_ns, end_ns, gap_ns)
    if reference_occ is None:
        report["occupancy"]["reason"] = "no --occupancy file was given"
    return {
        "site": site.site,
        "recording": str(recording),
        "site_config": str(site_path),
        "reference": ref_info,
        "recording_start_iso": _iso(start_ns),
        "generated_iso": datetime.now(UTC).isoformat(timespec="seconds"),
        "track_frames": n_frames,
        **report,
    }


def _write(path: str, text: str) -> None:
    try:
        Path(path).write_text(text, encoding="utf-8")
    except OSError as exc:
        raise InputError(f"cannot write {path}: {exc.strerror or exc}") from None


def command(args: argparse.Namespace) -> int:
    """``spbtrack validate``: print the report, write ``--json`` / ``--html``; 0 pass, 1 fail, 2 bad input."""
    from services.simulator.groundtruth import GroundTruthError
    from services.validate.reference import ReferenceInputError
    from services.validate.render import format_html, format_text
    from shared.config import ConfigError

    try:
        report = validate(args)
        print(format_text(report), flush=True)
        if args.json:
            _write(args.json, json.dumps(report, indent=2) + "\n")
        if args.html:
            _write(args.html, format_html(report))
    except (InputError, ConfigError, GroundTruthError, ReferenceInputError) as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
    except (OSError, ValueError) as exc:  # an unreadable pcap, a sensor without a pcap source
        print(f"{PROG}: cannot run the recording: {exc}", file=sys.stderr)
        return 2
    return 0 if report["pass"] else 1


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``validate``."""
    p = subparsers.add_parser(
        "validate",
        help="acceptance check: a recording's counts against manual counts or a scene's ground truth",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("recording", help="a generated scene folder, or a site config YAML with pcap sources")
    p.add_argument("--counts", help="CSV of manual counts: time, line, direction (default: the scene's ground truth)")
    p.add_argument("--occupancy", help="with --counts: CSV of manual occupancy: time, zone, count")
    p.add_argument(
        "--tolerance-s", type=float, default=2.0, help="largest time between matching crossings, s (default 2)"
    )
    p.add_argument(
        "--target-count-error-pct",
        type=float,
        default=5.0,
        help="largest count error to pass, percent, over all lines and for each line (default 5)",
    )
    p.add_argument(
        "--line-target",
        action="append",
        metavar="LINE=PCT",
        help="a line's own largest count error, percent (repeat for several lines)",
    )
    p.add_argument(
        "--target-occupancy-mae",
        type=float,
        default=None,
        help="largest mean absolute occupancy error per zone to pass, persons (default: reported only)",
    )
    p.add_argument("--json", help="write the report to this JSON file")
    p.add_argument("--html", help="write a one-page HTML report with a plot of the counts to this file")
    p.add_argument("--backend", default="geometric", help="detector backend (default geometric)")
    p.add_argument("--detect-config", help="a 'spbtrack detect' config (backend, detector options)")
    p.add_argument("--track-config", help="a 'spbtrack track' config (tracker, rate, fusion)")
    p.add_argument("--count-config", help="a 'spbtrack count' config (counting rules)")
    p.add_argument("--cache-dir", help="folder of cached detections (reruns with other tracker or counting options)")
    p.set_defaults(func=command)
