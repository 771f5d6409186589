"""``spbtrack eval detector``: detection figures on a labelled KITTI sequence with LiDAR frames.

Runs a detector backend (or reads a KITTI detection file) over every frame and prints, within the camera field of
view, pedestrian and cyclist recall, precision, false positives per frame and AP, by BEV centre distance (0.5 m)
and by 3D IoU (0.25), at several score thresholds and at the threshold that maximises F1. ``--json`` writes the
pedestrian figures by centre distance at the best-F1 threshold under ``recall``, ``precision``, ``fp_per_frame``,
``ap``, ``threshold`` (and the same with a ``_cyclist`` suffix), all fractions in [0, 1], plus ``details``.
The parser is :mod:`services.detector.eval_parser` (``--help`` imports no numpy); this is the handler.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from services.detector.base import Detector
from services.detector.presets import backend_options
from services.detector.registry import create_detector
from shared.geometry import Pose
from shared.kitti.detect_eval import (
    CENTRE_05,
    IOU3D_025,
    Accumulator,
    ClassResult,
    fit_platt,
    match_frame,
    reliability,
    summarise,
)
from shared.kitti.detect_eval import in_camera_fov as _in_fov
from shared.kitti.sequence import KittiSequence, read_bin, read_kitti_detections

F64 = npt.NDArray[np.float64]

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_DATA = Path("..") / "shared" / "data" / "kitti_seq0000"
THRESHOLDS = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
CLASSES: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    # class -> (its label kinds, related person kinds whose matches are ignored)
    "pedestrian": (("Pedestrian",), ("Cyclist", "Person", "Person_sitting")),
    "cyclist": (("Cyclist",), ("Pedestrian", "Person", "Person_sitting")),
}


def resolve_data_dir(path: str | None) -> Path:
    """``--data`` as given (relative to the working directory), else the kit's sequence: under
    ``$SPBTRACK_KIT_DIR`` when set, otherwise ``../shared`` beside the repo."""
    if path:
        return Path(path)
    kit = os.environ.get("SPBTRACK_KIT_DIR")
    if kit:
        return Path(kit) / "data" / "kitti_seq0000"
    return (REPO_ROOT / DEFAULT_DATA).resolve()


def evaluate_sequence(
    seq: KittiSequence,
    detect: Callable[[int, Path], tuple[F64, F64]],
    image_wh: tuple[int, int] = (1242, 375),
    ignore_related: bool = False,
) -> tuple[dict[str, dict[str, ClassResult]], dict[str, float]]:
    """Run ``detect(frame, bin_path) -> (boxes (M, 7) LiDAR frame, scores (M,))`` over the sequence and score it.

    With ``ignore_related`` a detection on a person of the other class (a cyclist when scoring pedestrians) is
    ignored; without it (the reference protocol, as the PointRCNN figures in the kit are counted) it is a false
    positive.
    """
    accs = {c: {k.kind: Accumulator() for k in (CENTRE_05, IOU3D_025)} for c in CLASSES}
    crits = {CENTRE_05.kind: CENTRE_05, IOU3D_025.kind: IOU3D_025}
    det_total = 0
    t_total_s = 0.0
    for path in seq.frames:
        frame = seq.frame_index(path)
        t0 = time.perf_counter()
        boxes, scores = detect(frame, path)
        t_total_s += time.perf_counter() - t0
        fov = _in_fov(boxes, seq.calib.lidar_to_rect, seq.calib.project_rect, image_wh)
        boxes, scores = boxes[fov], scores[fov]
        det_total += len(boxes)
        for cls, (kinds, related) in CLASSES.items():
            gt = seq.boxes(frame, kinds)
            rel = seq.boxes(frame, related) if ignore_related else np.zeros((0, 7))
            for kind, crit in crits.items():
                tp, ign = match_frame(boxes, scores, gt, rel, crit)
                accs[cls][kind].add(scores, tp, ign, len(gt))
    results = {c: {k: summarise(a, crits[k], THRESHOLDS) for k, a in per.items()} for c, per in accs.items()}
    n = max(len(seq.frames), 1)
    stats = {
        "frames": float(len(seq.frames)),
        "detections_per_frame": det_total / n,
        "ms_per_frame": 1e3 * t_total_s / n,
    }
    return results, stats


def detector_callable(detector: Detector) -> Callable[[int, Path], tuple[F64, F64]]:
    """Adapt a detector (identity pose, 10 Hz stamps) to :func:`evaluate_sequence`."""

    def run(frame: int, path: Path) -> tuple[F64, F64]:
        det = detector.detect(read_bin(path), Pose(), frame * 100_000_000)
        return det.boxes.astype(np.float64), det.scores.astype(np.float64)

    return run


def file_callable(seq: KittiSequence, path: Path) -> Callable[[int, Path], tuple[F64, F64]]:
    """Adapt a KITTI detection file (raw scores mapped by a logistic) to :func:`evaluate_sequence`."""
    dets = read_kitti_detections(path, seq.calib)

    def run(frame: int, _path: Path) -> tuple[F64, F64]:
        boxes, raw = dets.get(frame, (np.zeros((0, 7)), np.zeros(0)))
        return boxes, 1.0 / (1.0 + np.exp(-raw))

    return run


def _print_report(results: dict[str, dict[str, ClassResult]], stats: dict[str, float], out: Any) -> None:
    print(
        f"frames {stats['frames']:.0f}  detections/frame in FOV {stats['detections_per_frame']:.1f}  "
        f"{stats['ms_per_frame']:.1f} ms/frame",
        file=out,
    )
    for cls, per in results.items():
        for res in per.values():
            b = res.best_f1
            print(
                f"\n{cls} by {res.criterion}: {res.n_gt} GT boxes, AP {res.ap:.3f}, "
                f"best F1 {b.f1:.3f} at score >= {b.threshold:.3f} (recall {b.recall:.3f}, precision "
                f"{b.precision:.3f}, FP/frame {b.fp_per_frame:.2f}); max recall at <= 3 FP/frame "
                f"{res.max_recall_at_3_fp:.3f}"
                + (
                    f" (score >= {res.at_3_fp.threshold:.3f}, {res.at_3_fp.fp_per_frame:.2f} FP/frame)"
                    if res.at_3_fp is not None
                    else ""
                ),
                file=out,
            )
            print("  threshold  recall  precision  FP/frame   TP    FP", file=out)
            for p in res.points:
                print(
                    f"  {p.threshold:9.2f}  {p.recall:6.3f}  {p.precision:9.3f}  {p.fp_per_frame:8.2f}  "
                    f"{p.tp:4d}  {p.fp:4d}",
                    file=out,
                )


def summary_json(results: dict[str, dict[str, ClassResult]], stats: dict[str, float]) -> dict[str, Any]:
    """The JSON document: the headline keys (pedestrian, centre distance, best F1), cyclist keys, details."""
    doc: dict[str, Any] = {}
    for cls, suffix in (("pedestrian", ""), ("cyclist", "_cyclist")):
        res = results[cls][CENTRE_05.kind]
        doc[f"recall{suffix}"] = res.best_f1.recall
        doc[f"precision{suffix}"] = res.best_f1.precision
        doc[f"fp_per_frame{suffix}"] = res.best_f1.fp_per_frame
        doc[f"ap{suffix}"] = res.ap
        doc[f"threshold{suffix}"] = res.best_f1.threshold
    doc["details"] = {
        "stats": stats,
        **{f"{cls}_{kind}": res.as_dict() for cls, per in results.items() for kind, res in per.items()},
    }
    return doc


def run_eval(args: argparse.Namespace) -> int:
    """Entry point of ``spbtrack eval detector``."""
    data = resolve_data_dir(args.data)
    try:
        seq = KittiSequence.open(data)
    except (OSError, ValueError) as exc:
        print(f"error: cannot read {data}: {exc}", file=sys.stderr)
        return 2
    if args.detections:
        detect = file_callable(seq, Path(args.detections))
        close: Callable[[], None] = lambda: None  # noqa: E731
    else:
        options = backend_options(args.backend, "kitti", json.loads(args.options) if args.options else None)
        try:
            detector = create_detector(args.backend, **options)
        except ValueError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        detect = detector_callable(detector)
        close = detector.close
    try:
        results, stats = evaluate_sequence(seq, detect, ignore_related=args.ignore_related)
    finally:
        close()
    _print_report(results, stats, sys.stdout)
    outcomes = results["pedestrian"][CENTRE_05.kind].outcomes
    if outcomes is not None and outcomes.scores:
        a, b = fit_platt(outcomes.scores, outcomes.true_positive)
        bins = reliability(outcomes.scores, outcomes.true_positive)
        print("\nscore calibration (pedestrians, centre distance): mean score / share true / count per bin:")
        print("  " + "; ".join(f"{m:.2f} / {t:.3f} / {n}" for m, t, n in bins))
        print(f"  Platt fit on this data: a={a:.3f} b={b:.3f} (compose with the configured score.platt)")
    if args.json:
        Path(args.json).write_text(json.dumps(summary_json(results, stats), indent=2) + "\n")
    return 0
