"""``spbtrack eval kitti``: track KITTI detections with the tracker core (or read result files) and score them.

The parser is :mod:`services.tracker.kitti.parser` (``--help`` imports no numpy); this is the handler."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from services.tracker.core import TrackerConfig
from services.tracker.kitti.run import (
    KittiRun,
    default_data_dir,
    list_sequences,
    run_kitti,
    score_results,
)

TABLE_KEYS = (
    "samota", "amota", "amotp", "mota", "motp", "ids", "frag", "recall", "precision", "f1", "mt", "ml",
    "hota", "deta", "assa", "loca", "tp", "fp", "fn",
)  # fmt: skip
COUNT_KEYS = ("ids", "frag", "tp", "fp", "fn")
EVALUATOR_TEXT = {
    "rule": "the stated rule (each track's average of its raw scores)",
    "published-script": "AB3DMOT's published script (its score re-averaging on every threshold pass)",
}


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


def _cell(key: str, value: float) -> str:
    if not math.isfinite(value):
        return f"{'-':>9}"
    return f"{int(value):>9d}" if key in COUNT_KEYS else f"{value:>9.2f}"


def format_table(metrics: dict[str, Any]) -> list[str]:
    """The printed table: one row for all sequences, then one per sequence ("-" where undefined: no GT)."""
    rows = [f"{'seq':>5} " + " ".join(f"{k:>9}" for k in TABLE_KEYS)]
    rows.append(f"{'all':>5} " + " ".join(_cell(k, float(metrics[k])) for k in TABLE_KEYS))
    for name, m in metrics.get("sequences", {}).items():
        rows.append(f"{name:>5} " + " ".join(_cell(k, float(m.get(k, math.nan))) for k in TABLE_KEYS))
    return rows


def _json_safe(value: Any) -> Any:
    """NaN / infinities -> None (JSON has no such numbers)."""
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def run_command(args: argparse.Namespace) -> int:
    """Run the evaluation; prints the table; returns the exit code."""
    data_dir = args.data or default_data_dir()
    if not (data_dir / "labels").is_dir():
        print(f"error: no KITTI labels folder under {data_dir}", file=sys.stderr)
        return 2
    if args.results_in is not None and not args.results_in.is_dir():
        print(f"error: --results-in {args.results_in} is not a folder", file=sys.stderr)
        return 2
    if args.results_in is not None and (args.results is not None or args.config is not None):
        print("error: --results-in scores existing files; --results and --config need a tracker run", file=sys.stderr)
        return 2
    seqs = args.seqs or list_sequences(data_dir)
    run: KittiRun
    try:
        if args.results_in is not None:
            run = score_results(data_dir, seqs, args.hz, args.results_in, evaluator=args.compat, per_sequence=True)
        else:
            cfg = _load_config(args.config)
            run = run_kitti(
                data_dir, seqs, args.hz, cfg, tuple(args.image_size), evaluator=args.compat, per_sequence=True
            )
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    m = run.metrics
    source = f"result files in {args.results_in}" if args.results_in is not None else "SpbTrack"
    print(f"KITTI 3D MOT, Pedestrian, 3D IoU 0.25, {args.hz} Hz, {source}, sequences: {' '.join(seqs)}")
    print(f"scores averaged by {EVALUATOR_TEXT[args.compat]}; HOTA does not depend on scores")
    for row in format_table(m):
        print(row)
    fps = run.frames / run.loop_s if run.loop_s > 0 else float("inf")
    if args.results_in is None:
        print(f"tracking loop: {run.frames} frames in {run.loop_s:.2f} s ({fps:.0f} frames/s)")
    if args.results is not None:
        args.results.mkdir(parents=True, exist_ok=True)
        for s, lines in run.results.items():
            (args.results / f"{s}.txt").write_text("\n".join(lines) + ("\n" if lines else ""))
    if args.json is not None:
        out: dict[str, Any] = {k: m[k] for k in TABLE_KEYS}
        out.update({k: m[k] for k in ("num_gt", "best_threshold")})
        out.update({"evaluator": args.compat, "hz": args.hz, "sequences": seqs, "frames": run.frames})
        out["source"] = str(args.results_in) if args.results_in is not None else "spbtrack"
        if args.results_in is None:
            out["loop_fps"] = fps
        out["per_sequence"] = m.get("sequences", {})
        args.json.write_text(json.dumps(_json_safe(out), indent=2) + "\n")
    return 0
