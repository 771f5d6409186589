"""Ablations of the tracker on the KITTI val split (PointRCNN, 3D IoU 0.25) at 10 Hz and 5 Hz.

Usage: .venv/bin/python benchmarks/tracker_ablation.py [--data DIR] [--seqs ...] [--hota] [--only TEXT ...]
                                                       [--order-bound] [--misses] [--miss-offsets]
Prints one markdown table row per variant (each a single change from the default config).

``--order-bound`` instead prints what the score ordering alone can give the default config's output: the same boxes
and IDs, each track scored by the fraction of its boxes that match ground truth (known only from the labels, so an
upper bound, not a tracker). Tracks on no person then fall below every threshold; sAMOTA, MOTA and recall of that
ordering bound what any output score (calibration, shaping) can reach without changing the output itself.

``--misses`` instead sorts every ground-truth box (Pedestrian, not ignored) by why the default config's active output
inside the camera view does or does not cover it (3D IoU >= 0.25 with some active box, no one-to-one matching): the
part of recall that a tracker change could still add (a live track there that is not active, an unused detection) and
the part it cannot (no detection and no track near; split by whether the person was covered earlier, which only long
coasting could reach, or never yet, which no online tracker can).

``--miss-offsets`` describes the boxes of the "no detection, a live track within 1 m" class: how far the nearest live
track's box is off (centre distance, offset along and across its velocity, height and size differences), split by
whether that track was updated in the frame or is coasting, and how often it covers another person at the same time
(a neighbour's track, not a box of this person that a better box estimate could fix).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from services.tracker.core import Tracker, TrackerConfig
from services.tracker.kitti.run import (
    DEFAULT_IMAGE_WH,
    default_data_dir,
    list_sequences,
    load_sequence,
    run_kitti,
    track_sequence,
)
from shared.boxes import iou3d_matrix
from shared.detections import Detections
from shared.kitti.io import boxes_to_camera, camera_to_boxes, project_boxes_2d
from shared.kitti.track_eval import EVALUATORS, SequenceData, _match_frame, evaluate

MISS_CLASSES = (
    "covered",
    "covered, by a coasting box",
    "live track there, not active (coasting)",
    "live track there, not active (updated, score below f1_threshold)",
    "live track there, outside the camera view",
    "unused detection there",
    "no detection, a live track within 1 m",
    "no detection, nothing within 1 m, covered earlier",
    "no detection, nothing within 1 m, never covered yet",
)

VARIANTS: list[tuple[str, dict[str, Any]]] = [
    ("default (KF, MCIoU-CIoU, stage 2 w/o fallback, births from 0.5, coasting 0.45 s blended)", {}),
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
    (
        "coasting 0.25 s, decayed score (the previous default)",
        {"life": {"active_coast_s": 0.25, "coast_score": "decayed"}},
    ),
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


def misses(data: Path, seqs: list[str], hz: int, config: TrackerConfig) -> dict[str, int]:
    """Ground-truth boxes of ``seqs`` per :data:`MISS_CLASSES` entry under ``config`` (see the module docstring).

    "covered, by a coasting box" is a subset of "covered"; the other entries add up to the ground truth.
    """
    counts = dict.fromkeys(MISS_CLASSES, 0)
    for name in seqs:
        seq = load_sequence(data, name, hz)
        tracker = Tracker(config)
        order = np.argsort(seq.det_frame, kind="stable")
        det_frame, det_boxes, det_scores = seq.det_frame[order], seq.det_boxes[order], seq.det_scores[order]
        bounds = np.searchsorted(det_frame, np.arange(seq.n_frames + 1))
        gt_boxes = camera_to_boxes(seq.gt_cam, seq.calib)  # the LiDAR frame of the tracker
        person = np.array([t == "Pedestrian" for t in seq.gt_types], dtype=bool) & (seq.gt_ids != -1)
        person &= ~seq.gt_ignored
        covered_before: set[int] = set()
        for f in range(seq.n_frames):
            b, s = det_boxes[bounds[f] : bounds[f + 1]], det_scores[bounds[f] : bounds[f + 1]]
            outs = tracker.step(f * seq.frame_period_ns, Detections.of(b, s))
            gi = np.nonzero((seq.gt_frame == f) & person)[0]
            if gi.size == 0:
                continue
            tb = np.array([o.box for o in outs], dtype=np.float64).reshape(-1, 7)
            in_view = project_boxes_2d(boxes_to_camera(tb, seq.calib), seq.calib, DEFAULT_IMAGE_WH)[1]
            active = np.array([o.state == "active" for o in outs], dtype=bool) & in_view
            coasting = np.array([o.since_update_s > 1e-9 for o in outs], dtype=bool)
            used = np.zeros(b.shape[0], dtype=bool)
            used[[o.detection_index for o in outs if o.detection_index is not None]] = True
            g = gt_boxes[gi]
            iou_t = iou3d_matrix(g, tb) if tb.shape[0] else np.zeros((gi.size, 0))
            iou_d = iou3d_matrix(g, b) if b.shape[0] else np.zeros((gi.size, 0))
            for k, gid in enumerate(seq.gt_ids[gi].tolist()):
                on_t, on_d = iou_t[k] >= 0.25, iou_d[k] >= 0.25
                if np.any(on_t & active):
                    counts["covered"] += 1
                    counts["covered, by a coasting box"] += int(np.all(coasting[on_t & active]))
                    covered_before.add(gid)
                elif np.any(on_t):
                    i = int(np.flatnonzero(on_t)[0])
                    if not in_view[i]:
                        counts["live track there, outside the camera view"] += 1
                    elif coasting[i]:
                        counts["live track there, not active (coasting)"] += 1
                    else:
                        counts["live track there, not active (updated, score below f1_threshold)"] += 1
                elif np.any(on_d & ~used):
                    counts["unused detection there"] += 1
                elif tb.shape[0] and float(np.min(np.hypot(*(tb[:, :2] - g[k, :2]).T))) < 1.0:
                    counts["no detection, a live track within 1 m"] += 1
                elif gid in covered_before:
                    counts["no detection, nothing within 1 m, covered earlier"] += 1
                else:
                    counts["no detection, nothing within 1 m, never covered yet"] += 1
    return counts


def _pct(values: np.ndarray, percent: float) -> float:
    """The ``percent`` percentile of ``values`` (NaN when empty)."""
    return float(np.percentile(values, percent)) if values.size else float("nan")


def miss_offsets(data: Path, seqs: list[str], hz: int, config: TrackerConfig) -> dict[str, dict[str, float]]:
    """Offsets of the nearest live track for the ground-truth boxes with no detection but a track within 1 m.

    Returns, for "coasting" and "updated" nearest tracks: the count, medians and quartiles of the centre distance,
    the offset along the track's velocity (tracks faster than 0.3 m/s), |z| difference, l / w / h differences
    (track minus ground truth), the median 3D IoU, and the share of those tracks that cover another person.
    """
    rows: dict[str, list[list[float]]] = {"coasting": [], "updated": []}
    for name in seqs:
        seq = load_sequence(data, name, hz)
        tracker = Tracker(config)
        order = np.argsort(seq.det_frame, kind="stable")
        det_frame, det_boxes, det_scores = seq.det_frame[order], seq.det_boxes[order], seq.det_scores[order]
        bounds = np.searchsorted(det_frame, np.arange(seq.n_frames + 1))
        gt_boxes = camera_to_boxes(seq.gt_cam, seq.calib)
        person = np.array([t == "Pedestrian" for t in seq.gt_types], dtype=bool) & (seq.gt_ids != -1)
        person &= ~seq.gt_ignored
        for f in range(seq.n_frames):
            b, s = det_boxes[bounds[f] : bounds[f + 1]], det_scores[bounds[f] : bounds[f + 1]]
            outs = tracker.step(f * seq.frame_period_ns, Detections.of(b, s))
            gi = np.nonzero((seq.gt_frame == f) & person)[0]
            if gi.size == 0 or not outs:
                continue
            tb = np.array([o.box for o in outs], dtype=np.float64).reshape(-1, 7)
            g = gt_boxes[gi]
            iou_t = iou3d_matrix(g, tb)
            iou_d = iou3d_matrix(g, b) if b.shape[0] else np.zeros((gi.size, 0))
            for k in range(gi.size):
                if np.any(iou_t[k] >= 0.25) or np.any(iou_d[k] >= 0.25):
                    continue
                dist = np.hypot(*(tb[:, :2] - g[k, :2]).T)
                i = int(np.argmin(dist))
                if dist[i] >= 1.0:
                    continue
                o = outs[i]
                vel = np.asarray(o.velocity_mps)
                speed = float(np.hypot(*vel))
                along = float((tb[i, :2] - g[k, :2]) @ vel / speed) if speed > 0.3 else float("nan")
                other = float(np.any(np.delete(iou_t[:, i], k) >= 0.25))
                d = tb[i] - g[k]
                key = "coasting" if o.since_update_s > 1e-9 else "updated"
                rows[key].append([float(dist[i]), along, abs(d[2]), d[3], d[4], d[5], float(iou_t[k, i]), other])
    out: dict[str, dict[str, float]] = {}
    for key, r in rows.items():
        a = np.array(r, dtype=np.float64).reshape(-1, 8)
        al = a[:, 1][~np.isnan(a[:, 1])]
        out[key] = {
            "n": float(a.shape[0]),
            "dist_p25_m": _pct(a[:, 0], 25),
            "dist_p50_m": _pct(a[:, 0], 50),
            "dist_p75_m": _pct(a[:, 0], 75),
            "along_p25_m": _pct(al, 25),
            "along_p50_m": _pct(al, 50),
            "along_p75_m": _pct(al, 75),
            "abs_dz_p50_m": _pct(a[:, 2], 50),
            "dl_p50_m": _pct(a[:, 3], 50),
            "dw_p50_m": _pct(a[:, 4], 50),
            "dh_p50_m": _pct(a[:, 5], 50),
            "iou_p50": _pct(a[:, 6], 50),
            "covers_other_share": float(a[:, 7].mean()) if a.shape[0] else float("nan"),
        }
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
    ap.add_argument("--misses", action="store_true", help="print why ground-truth boxes are not covered")
    ap.add_argument("--miss-offsets", action="store_true", help="print how far the near-miss tracks' boxes are off")
    args = ap.parse_args()
    data = args.data or default_data_dir()
    seqs = args.seqs or list_sequences(data)
    if args.miss_offsets:
        print("| rate | nearest track | figure | value |")
        print("|---|---|---|---|")
        for hz in (10, 5):
            for key, figs in miss_offsets(data, seqs, hz, TrackerConfig()).items():
                for fig, v in figs.items():
                    print(f"| {hz} Hz | {key} | {fig} | {v:.2f} |", flush=True)
        return
    if args.misses:
        print("| ground-truth box | 10 Hz | 5 Hz |")
        print("|---|---|---|")
        per_rate = [misses(data, seqs, hz, TrackerConfig()) for hz in (10, 5)]
        totals = [sum(v for k, v in c.items() if k != "covered, by a coasting box") for c in per_rate]
        for key in MISS_CLASSES:
            cells = [f"{c[key]} ({100 * c[key] / max(n, 1):.1f} %)" for c, n in zip(per_rate, totals, strict=True)]
            print(f"| {key} | " + " | ".join(cells) + " |")
        print(f"| all | {totals[0]} | {totals[1]} |")
        return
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
