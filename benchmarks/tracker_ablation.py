"""Ablations of the tracker on the KITTI val split (PointRCNN, 3D IoU 0.25) at 10 Hz and 5 Hz.

Usage: .venv/bin/python benchmarks/tracker_ablation.py [--data DIR] [--seqs ...] [--hota]
Prints one markdown table row per variant (each a single change from the default config).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from services.tracker.core import TrackerConfig
from services.tracker.kitti.run import default_data_dir, list_sequences, run_kitti

VARIANTS: list[tuple[str, dict[str, Any]]] = [
    ("default (KF, MCIoU-CIoU, stage 2 w/o fallback)", {}),
    ("filter UKF", {"filter": {"name": "ukf"}}),
    ("filter D-UKF", {"filter": {"name": "dukf"}}),
    ("affinity GIoU", {"association": {"metric": "giou"}}),
    ("affinity MCIoU printed", {"association": {"metric": "mciou_printed"}}),
    ("affinity 3D IoU", {"association": {"metric": "iou", "stage1_min_affinity": 0.0}}),
    ("stage 2 geometric fallback on", {"association": {"stage2_geometric_fallback": True}}),
    (
        "memory off + fallback on",
        {"association": {"stage2_geometric_fallback": True}, "life": {"memory_enabled": False}},
    ),
    ("zero initial velocity", {"filter": {"init_velocity": "zero"}}),
    ("publish filtered box", {"publish_box": "filtered"}),
    ("no active coasting", {"life": {"active_coast_s": 0.0}}),
    ("f1_threshold 0.5", {"life": {"f1_threshold": 0.5}}),
    ("f1_threshold 0.7", {"life": {"f1_threshold": 0.7}}),
    ("birth_min_score 0.5", {"life": {"birth_min_score": 0.5}}),
    ("birth_min_score 0.7", {"life": {"birth_min_score": 0.7, "f1_threshold": 0.7}}),
    ("published score without hits factor", {"life": {"score_hits_scale": 0.0}}),
    ("maximum-cardinality Hungarian", {"association": {"assignment": "max_cardinality"}}),
]


def main() -> None:
    """Run every variant at both rates and print a markdown table."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", type=Path, default=None)
    ap.add_argument("--seqs", nargs="+", default=None)
    ap.add_argument("--hota", action="store_true", help="also compute HOTA (slower)")
    args = ap.parse_args()
    data = args.data or default_data_dir()
    seqs = args.seqs or list_sequences(data)
    print("| variant | 10 Hz sAMOTA | MOTA | IDS | 5 Hz sAMOTA | MOTA | IDS |")
    print("|---|---|---|---|---|---|---|")
    for name, override in VARIANTS:
        cfg = TrackerConfig.model_validate(override)
        cells = []
        for hz in (10, 5):
            m = run_kitti(data, seqs, hz, cfg, with_hota=args.hota).metrics
            cells += [f"{m['samota']:.2f}", f"{m['mota']:.2f}", f"{int(m['ids'])}"]
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
