"""``spbtrack eval kitti``: track KITTI detections with the tracker core and score them."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from services.tracker.core import TrackerConfig
from services.tracker.kitti.run import DEFAULT_IMAGE_WH, default_data_dir, list_sequences, run_kitti

TABLE_KEYS = (
    "samota", "amota", "amotp", "mota", "motp", "ids", "frag", "recall", "precision", "f1", "mt", "ml",
    "hota", "deta", "assa",
)  # fmt: skip


def register_eval(eval_subparsers: argparse._SubParsersAction) -> None:
    """Add ``kitti`` to the ``spbtrack eval`` group."""
    p = eval_subparsers.add_parser(
        "kitti",
        help="KITTI 3D MOT evaluation (Pedestrian, 3D IoU 0.25) of the tracker on KITTI-format detections",
        description="Track KITTI-format detections with the SpbTrack core and evaluate per the AB3DMOT protocol "
        "(sAMOTA, AMOTA, AMOTP, MOTA, MOTP, IDS, FRAG, recall, precision, F1, MT, ML) plus HOTA, DetA, AssA.",
    )
    p.add_argument("--data", type=Path, default=None, help="KITTI folder (default: ../shared/data/kitti)")
    p.add_argument("--seqs", nargs="+", default=None, help="sequences, e.g. 0001 0013 (default: all labelled)")
    p.add_argument("--hz", type=int, choices=(10, 5), default=10, help="frame rate: 10, or 5 (even frames only)")
    p.add_argument("--json", type=Path, default=None, help="write the metrics to this JSON file")
    p.add_argument("--config", type=Path, default=None, help="tracker config (YAML or JSON) overriding defaults")
    p.add_argument("--results", type=Path, default=None, help="write KITTI-format results (one file per seq) here")
    p.add_argument(
        "--image-size", type=int, nargs=2, default=list(DEFAULT_IMAGE_WH), metavar=("W", "H"),
        help="image size for clipping projected 2D boxes, pixels",
    )  # fmt: skip
    p.set_defaults(func=run_command)


def _load_config(path: Path | None) -> TrackerConfig:
    if path is None:
        return TrackerConfig()
    text = path.read_text()
    if path.suffix in (".yaml", ".yml"):
        import yaml

        data = yaml.safe_load(text) or {}
    else:
        data = json.loads(text)
    return TrackerConfig.model_validate(data)


def run_command(args: argparse.Namespace) -> int:
    """Run the evaluation; prints the table; returns the exit code."""
    data_dir = args.data or default_data_dir()
    if not (data_dir / "labels").is_dir():
        print(f"error: no KITTI labels folder under {data_dir}", file=sys.stderr)
        return 2
    seqs = args.seqs or list_sequences(data_dir)
    try:
        cfg = _load_config(args.config)
        run = run_kitti(data_dir, seqs, args.hz, cfg, tuple(args.image_size))
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    m = run.metrics
    print(f"KITTI 3D MOT, Pedestrian, 3D IoU 0.25, {args.hz} Hz, sequences: {' '.join(seqs)}")
    print(" ".join(f"{k:>9}" for k in TABLE_KEYS))
    print(" ".join(f"{m[k]:>9d}" if k in ("ids", "frag") else f"{m[k]:>9.2f}" for k in TABLE_KEYS))
    fps = run.frames / run.loop_s if run.loop_s > 0 else float("inf")
    print(f"tracking loop: {run.frames} frames in {run.loop_s:.2f} s ({fps:.0f} frames/s)")
    if args.results is not None:
        args.results.mkdir(parents=True, exist_ok=True)
        for s, lines in run.results.items():
            (args.results / f"{s}.txt").write_text("\n".join(lines) + ("\n" if lines else ""))
    if args.json is not None:
        out: dict[str, object] = {k: m[k] for k in TABLE_KEYS}
        out.update({"hz": args.hz, "sequences": seqs, "frames": run.frames, "loop_fps": fps})
        args.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0
