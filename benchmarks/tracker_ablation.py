"""Ablations of the tracker on the KITTI val split (PointRCNN, 3D IoU 0.25) at 10 Hz and 5 Hz.

Usage: .venv/bin/python benchmarks/tracker_ablation.py [--data DIR] [--seqs ...] [--hota] [--only TEXT ...]
                                                       [--order-bound]
Prints one markdown table row per variant (each a single change from the default config).

``--order-bound`` instead prints what the score ordering alone can give the default config's output: the same boxes
and IDs, each track scored by the fraction of its boxes that match ground truth (known only from the labels, so an
upper bound, not a tracker). Tracks on no person then fall below every threshold; sAMOTA, MOTA and recall of that
ordering bound what any output score (calibration, shaping) can reach without changing the output itself.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from services.tracker.core import TrackerConfig
from services.tracker.kitti.run import default_data_dir, list_sequences, load_sequence, run_kitti, track_sequence
from shared.kitti.track_eval import EVALUATORS, SequenceData, _match_frame, evaluate

VARIANTS: list[tuple[str, dict[str, Any]]] = [
    ("default (KF, MCIoU-CIoU, stage 2 w/o fallback, births from 0.5)", {}),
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
    ("birth_min_score 0.3 (the previous default)", {"life": {"birth_min_score": 0.3}}),
    ("birth_min_score 0.7", {"life": {"birth_min_score": 0.7, "f1_threshold": 0.7}}),
    ("published score without hits factor", {"life": {"score_hits_scale": 0.0}}),
    ("maximum-cardinality Hungarian", {"association": {"assignment": "max_cardinality"}}),
]


def order_bound(data: Path, seqs: list[str], hz: int, config: TrackerConfig) -> dict[str, dict[str, float]]:
    """Figures of ``config``'s output as scored, and with each track scored by its matched fraction (an upper
    bound of any re-scoring), under each evaluator: ``{"<evaluator>": {...}, "<evaluator> bound": {...}}``."""
    out: dict[str, dict[str, float]] = {}
    datas: list[SequenceData] = [track_sequence(load_sequence(data, s, hz), config).data for s in seqs]
    for ev in EVALUATORS:
        out[ev] = evaluate(datas, with_hota=False, evaluator=ev)  # also fills the per-frame IoU matrices
    for seq in datas:
        matched: dict[int, int] = {}
        boxes: dict[int, int] = {}
        for fr in seq.frames:
            m = _match_frame(fr, np.ones(fr.trk_ids.shape[0], dtype=bool), 0.25)
            hit = np.zeros(fr.trk_ids.shape[0], dtype=bool)
            hit[m.cols] = True
            for t, h in zip(fr.trk_ids.tolist(), hit.tolist(), strict=True):
                matched[t] = matched.get(t, 0) + int(h)
                boxes[t] = boxes.get(t, 0) + 1
        for fr in seq.frames:
            # Ties broken by the tracker's own score (scaled far below one matched box in a long track).
            fr.trk_scores = np.array(
                [matched[t] / boxes[t] for t in fr.trk_ids.tolist()], dtype=np.float64
            ) + 1e-4 * np.asarray(fr.trk_scores, dtype=np.float64)
    for ev in EVALUATORS:
        out[f"{ev} bound"] = evaluate(datas, with_hota=False, evaluator=ev)
    return out


def main() -> None:
    """Run every variant at both rates and print a markdown table."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", type=Path, default=None)
    ap.add_argument("--seqs", nargs="+", default=None)
    ap.add_argument("--hota", action="store_true", help="also compute HOTA (slower)")
    ap.add_argument(
        "--only", nargs="+", default=None, help="run only the variants whose name contains one of these texts"
    )
    ap.add_argument("--order-bound", action="store_true", help="print the score-ordering bound of the default")
    args = ap.parse_args()
    data = args.data or default_data_dir()
    seqs = args.seqs or list_sequences(data)
    if args.order_bound:
        print("| rate | scores | sAMOTA | AMOTA | MOTA | IDS | recall |")
        print("|---|---|---|---|---|---|---|")
        for hz in (10, 5):
            for name, m in order_bound(data, seqs, hz, TrackerConfig()).items():
                cells = [f"{m['samota']:.2f}", f"{m['amota']:.2f}", f"{m['mota']:.2f}", f"{int(m['ids'])}"]
                print(f"| {hz} Hz | {name} | " + " | ".join(cells) + f" | {m['recall']:.2f} |", flush=True)
        return
    print("| variant | 10 Hz sAMOTA | MOTA | IDS | 5 Hz sAMOTA | MOTA | IDS |")
    print("|---|---|---|---|---|---|---|")
    variants = [v for v in VARIANTS if args.only is None or any(t in v[0] for t in args.only)]
    if not variants:
        ap.error(f"no variant matches {args.only}; variants: {', '.join(v[0] for v in VARIANTS)}")
    for name, override in variants:
        cfg = TrackerConfig.model_validate(override)
        cells = []
        for hz in (10, 5):
            m = run_kitti(data, seqs, hz, cfg, with_hota=args.hota).metrics
            cells += [f"{m['samota']:.2f}", f"{m['mota']:.2f}", f"{int(m['ids'])}"]
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
