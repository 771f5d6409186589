"""The parser of ``spbtrack eval detector``: standard library only, so ``--help`` imports no numpy or detector."""

from __future__ import annotations

import argparse


def register_eval(eval_subparsers: argparse._SubParsersAction) -> None:
    """Add ``detector`` to the ``spbtrack eval`` group."""
    p = eval_subparsers.add_parser("detector", help="detection figures on a labelled KITTI sequence with points")
    p.add_argument(
        "--data",
        default=None,
        help="sequence folder (default: the kit's data/kitti_seq0000, the kit being $SPBTRACK_KIT_DIR or ../shared "
        "beside the repo)",
    )
    p.add_argument("--json", default=None, help="write the summary figures to this JSON file")
    p.add_argument("--backend", default="geometric", help="detector backend name (default: geometric)")
    p.add_argument("--options", default=None, help="detector options as a JSON object (merged over the preset)")
    p.add_argument("--detections", default=None, help="score a KITTI detection file instead of running a detector")
    p.add_argument(
        "--ignore-related",
        action="store_true",
        help="ignore detections on the other person class (default: count them as false positives)",
    )
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from services.detector.eval_cli import run_eval

    return run_eval(args)
