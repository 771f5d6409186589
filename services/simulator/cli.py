"""``spbtrack simulate``: generate an indoor scene as QT128 pcaps with ground truth and a site config."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

#: The scenes ``--scene`` offers (``shared.sim.scenes.SCENES``, spelled out so that ``--help`` imports no
#: scene geometry; tests/foundation/test_cli.py keeps the two equal).
SCENE_NAMES: tuple[str, ...] = ("corridor", "lobby", "office")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``simulate`` command."""
    p = subparsers.add_parser(
        "simulate",
        help="generate a scene of walking people as QT128 pcaps, ground truth and a site config",
        description=(
            "Render an indoor scene with walking people through the QT128's beam geometry into one pcap of real "
            "QT128 UDP packets per sensor, with per-frame ground truth and a site config beside them "
            "(see docs/simulator.md for the folder layout)."
        ),
    )
    p.add_argument("--scene", choices=SCENE_NAMES, default="office", help="scene to build (default office)")
    p.add_argument("--people", type=int, default=20, help="people kept in the scene (default 20)")
    p.add_argument("--duration", type=float, default=60.0, help="recording length, seconds (default 60)")
    p.add_argument("--seed", type=int, default=0, help="random seed; same seed, same bytes (default 0)")
    p.add_argument("--out", type=Path, default=None, help="output folder (created; required unless --compare-real)")
    p.add_argument("--hz", type=int, choices=(5, 10, 20), default=10, help="rotation rate = frame rate (default 10)")
    p.add_argument("--dual", action="store_true", help="dual-return packets (last + strongest)")
    p.add_argument("--site", default=None, help="site id in the generated config (default: the scene name)")
    p.add_argument("--workers", type=int, default=None, help="processes rendering in parallel (default: one per core)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--noise",
        choices=("default", "fitted"),
        default="default",
        help="measurement noise: the default model, or the one fitted to the real QT128 capture (docs/simulator.md)",
    )
    p.add_argument(
        "--compare-real",
        type=Path,
        default=None,
        metavar="PCAP",
        help="instead of generating: compare a real dual-return QT128 capture with a generated room seen from the "
        "same pose (return fractions, range noise on planes, reflectivity, dual returns) and fit the noise model",
    )
    p.add_argument("--json", type=Path, default=None, help="with --compare-real: write the report to this file")
    p.set_defaults(func=run)


def compare_command(args: argparse.Namespace) -> int:
    """``spbtrack simulate --compare-real PCAP``: print the realism report (and write ``--json``)."""
    import json

    from services.simulator.realism import compare_real, format_report
    from shared.hesai.pcap import PcapError

    try:
        report = compare_real(args.compare_real, seed=args.seed)
    except (OSError, PcapError, ValueError) as exc:
        print(f"spbtrack simulate: {exc}", file=sys.stderr)
        return 2
    print(format_report(report))
    if args.json:
        args.json.write_text(json.dumps(report.as_dict(), indent=2) + "\n", encoding="utf-8")
    return 0


def run(args: argparse.Namespace) -> int:
    """Run ``spbtrack simulate``; returns the exit code."""
    from pydantic import ValidationError

    from services.simulator.generate import SimulationOptions, generate
    from shared.sim.render import QT128_FITTED_NOISE

    if args.compare_real is not None:
        return compare_command(args)
    if args.out is None:
        print("spbtrack simulate: --out is required (or --compare-real PCAP)", file=sys.stderr)
        return 2
    try:
        options = SimulationOptions(
            scene=args.scene,
            people=args.people,
            duration_s=args.duration,
            seed=args.seed,
            rotation_hz=args.hz,
            dual=args.dual,
            site=args.site,
            **({"noise": QT128_FITTED_NOISE} if args.noise == "fitted" else {}),
        )
    except ValidationError as exc:
        for err in exc.errors():
            loc = ".".join(str(p) for p in err.get("loc", ()))
            print(f"spbtrack simulate: {loc}: {err.get('msg')}", file=sys.stderr)
        return 2
    if args.workers is not None and args.workers < 1:
        print("spbtrack simulate: --workers must be >= 1", file=sys.stderr)
        return 2
    try:
        report = generate(options, args.out, progress=None if args.quiet else sys.stderr, workers=args.workers)
    except OSError as exc:
        print(f"spbtrack simulate: cannot write to {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("\nspbtrack simulate: interrupted; the output folder is incomplete", file=sys.stderr)
        return 130
    realtime = options.duration_s / report.wall_s if report.wall_s > 0 else float("inf")
    print(
        f"{options.scene}: {report.n_frames} frames x {report.n_sensors} sensors, {report.n_persons} people "
        f"({options.people} at a time), {report.n_crossings} line crossings"
    )
    print(
        f"generated in {report.wall_s:.1f} s: {report.frames_per_s:.1f} frames/s, {realtime:.2f}x real time "
        f"(walkers {report.walkers_s:.1f} s, rendering {report.render_s:.1f} s)"
    )
    print(f"site config: {Path(args.out) / 'site.yaml'}")
    return 0
