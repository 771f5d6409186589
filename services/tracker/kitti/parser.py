"""The parser of ``spbtrack eval kitti``: standard library only, so ``--help`` imports no numpy or tracker code."""

from __future__ import annotations

import argparse
from pathlib import Path

#: ``shared.kitti.track_eval.EVALUATORS`` and ``services.tracker.kitti.run.DEFAULT_IMAGE_WH``, spelled out so that
#: the parser imports neither (tests/foundation/test_cli.py keeps them equal).
EVALUATOR_NAMES: tuple[str, ...] = ("rule", "published-script")
IMAGE_WH: tuple[int, int] = (1242, 375)


def register_eval(eval_subparsers: argparse._SubParsersAction) -> None:
    """Add ``kitti`` to the ``spbtrack eval`` group."""
    p = eval_subparsers.add_parser(
        "kitti",
        help="KITTI 3D MOT evaluation (Pedestrian, 3D IoU 0.25) of the tracker, or of any tracker's result files",
        description="Track KITTI-format detections with the SpbTrack core (or read a folder of KITTI result files "
        "with --results-in) and evaluate per the AB3DMOT protocol (sAMOTA, AMOTA, AMOTP, MOTA, MOTP, IDS, FRAG, "
        "recall, precision, F1, MT, ML) plus HOTA, DetA, AssA, LocA, in total and per sequence.",
    )
    p.add_argument("--data", type=Path, default=None, help="KITTI folder (default: ../shared/data/kitti)")
    p.add_argument("--seqs", nargs="+", default=None, help="sequences, e.g. 0001 0013 (default: all labelled)")
    p.add_argument("--hz", type=int, choices=(10, 5), default=10, help="frame rate: 10, or 5 (even frames only)")
    p.add_argument("--json", type=Path, default=None, help="write the metrics (total and per sequence) to this file")
    p.add_argument("--config", type=Path, default=None, help="tracker config (YAML or JSON) overriding defaults")
    p.add_argument("--results", type=Path, default=None, help="write KITTI-format results (one file per seq) here")
    p.add_argument(
        "--results-in", type=Path, default=None, metavar="DIR",
        help="score the KITTI result files NNNN.txt in DIR (any tracker's output) instead of running the tracker; "
        "at --hz 5 the files must use the halved frame numbers f // 2",
    )  # fmt: skip
    p.add_argument(
        "--compat", choices=EVALUATOR_NAMES, default="rule",
        help="score averaging: 'rule' (default; each track's average of its raw scores) or 'published-script' "
        "(bit for bit AB3DMOT's scripts/KITTI/evaluate.py, which produced the published KITTI tables)",
    )  # fmt: skip
    p.add_argument(
        "--image-size", type=int, nargs=2, default=list(IMAGE_WH), metavar=("W", "H"),
        help="image size for clipping projected 2D boxes, pixels",
    )  # fmt: skip
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from services.tracker.kitti.command import run_command

    return run_command(args)
