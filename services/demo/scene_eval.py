"""Accuracy of a pipeline run against a generated scene's ground truth, in the site frame.

Tracking: the ``active`` tracks of every TrackFrame are matched to the ground-truth people of the frame at the
same scan time, once by BEV centre distance (a match needs <= 0.5 m) and once by 3D IoU (>= 0.25), and scored
with the same CLEAR-MOT and HOTA code as the KITTI evaluation (HOTA's similarity for the distance variant is
``1 - d / 0.5 m``). People with fewer than ``min_points`` returns over all sensors in a frame (out of every
sensor's view, or hidden) are ignored in that frame: a track on them is neither a false positive nor a match.

Counting: the line crossings the counting service published are compared per line and direction with the
ground-truth crossings; ``count_error_pct`` is the sum over lines and directions of ``|counted - true|`` divided
by the number of true crossings. Zone occupancy: the mean absolute difference between the published occupancy
and the ground truth, per zone, over the frames where both exist.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from services.simulator.groundtruth import GroundTruth, GroundTruthFrame
from shared.boxes import iou3d_matrix
from shared.kitti.track_eval import FrameData, SequenceData, clear_metrics, hota_metrics

FloatArray = npt.NDArray[np.float64]

#: Matching radius of the distance variant, metres.
CENTRE_DISTANCE_M = 0.5
#: Matching threshold of the IoU variant.
MIN_IOU_3D = 0.25


@dataclass
class RunRecord:
    """What a pipeline run published, in scan time (replay offset removed).

    Attributes:
        tracks: per ground-truth frame index, the active tracks ``(ids (T,), boxes (T, 7), scores (T,))``.
        crossings: counted line crossings ``(line, direction)``.
        occupancy: per zone, ``{frame index: count}``.
    """

    tracks: dict[int, tuple[npt.NDArray[np.int64], FloatArray, FloatArray]] = field(default_factory=dict)
    crossings: list[tuple[str, str]] = field(default_factory=list)
    occupancy: dict[str, dict[int, int]] = field(default_factory=dict)


def _frame_data(
    gt_frame: GroundTruthFrame,
    trk: tuple[npt.NDArray[np.int64], FloatArray, FloatArray] | None,
    metric: str,
    min_points: int,
) -> FrameData:
    gt_ids = gt_frame.ids
    gt_boxes = gt_frame.boxes
    ignored = ~gt_frame.visible(min_points)
    if trk is None:
        trk = (np.zeros(0, np.int64), np.zeros((0, 7)), np.zeros(0))
    ids, boxes, scores = trk
    if metric == "distance":
        if len(gt_ids) and len(ids):
            d = np.linalg.norm(gt_boxes[:, None, :2] - boxes[None, :, :2], axis=2)
            sim = np.clip(1.0 - d / CENTRE_DISTANCE_M, 0.0, 1.0)
        else:
            sim = np.zeros((len(gt_ids), len(ids)))
    else:
        sim = iou3d_matrix(gt_boxes, boxes) if len(gt_ids) and len(ids) else np.zeros((len(gt_ids), len(ids)))
    # No image here: 2D boxes tall enough that the KITTI 25 px rule never applies, and no DontCare regions.
    box2d = np.tile(np.array([0.0, 0.0, 100.0, 100.0]), (len(ids), 1))
    return FrameData(
        gt_ids=gt_ids,
        gt_ignored=ignored,
        gt_boxes=gt_boxes,
        dc_boxes=np.zeros((0, 4)),
        trk_ids=ids.astype(np.int64),
        trk_boxes=boxes,
        trk_box2d=box2d,
        trk_scores=scores,
        iou=sim,
    )


def tracking_metrics(gt: GroundTruth, run: RunRecord, metric: str, min_points: int = 10) -> dict[str, float]:
    """HOTA, MOTA, IDS, recall, precision (percent; IDS a count) for ``metric`` in {"distance", "iou"}."""
    if metric not in ("distance", "iou"):
        raise ValueError(f"metric must be 'distance' or 'iou', got {metric!r}")
    frames = [_frame_data(fr, run.tracks.get(k), metric, min_points) for k, fr in enumerate(gt.frames)]
    seq = [SequenceData(name=str(gt.meta.get("site", "scene")), frames=frames)]
    min_sim = 1e-9 if metric == "distance" else MIN_IOU_3D
    res = clear_metrics(seq, None, min_sim)
    hota = hota_metrics(seq, min_sim)
    return {
        "hota": 100 * hota["hota"],
        "deta": 100 * hota["deta"],
        "assa": 100 * hota["assa"],
        "mota": 100 * res.mota,
        "motp": 100 * res.motp,
        "ids": int(res.ids),
        "frag": int(res.frag),
        "recall": 100 * res.recall,
        "precision": 100 * res.precision,
        "tp": int(res.tp),
        "fp": int(res.fp),
        "fn": int(res.fn),
        "num_gt": int(res.n_gt),
    }


def counting_metrics(gt: GroundTruth, run: RunRecord) -> dict[str, Any]:
    """Per-line and per-direction counts against the ground truth, ``count_error_pct`` and zone occupancy error."""
    true = Counter((c.line, c.direction) for c in gt.crossings)
    counted = Counter(run.crossings)
    per_line: dict[str, dict[str, int]] = {}
    err = 0
    for line in sorted(set(gt.meta.get("lines", [])) | {k[0] for k in true} | {k[0] for k in counted}):
        row: dict[str, int] = {}
        for direction in ("in", "out"):
            row[f"true_{direction}"] = true[(line, direction)]
            row[f"counted_{direction}"] = counted[(line, direction)]
            err += abs(true[(line, direction)] - counted[(line, direction)])
        per_line[line] = row
    n_true = sum(true.values())
    occupancy_mae: dict[str, float] = {}
    for zone in gt.meta.get("zones", []):
        published = run.occupancy.get(zone, {})
        diffs = [abs(published[k] - gt.frames[k].occupancy.get(zone, 0)) for k in published if k < len(gt.frames)]
        if diffs:
            occupancy_mae[zone] = float(np.mean(diffs))
    return {
        "count_error_pct": 100.0 * err / n_true if n_true else (0.0 if err == 0 else 100.0),
        "true_crossings": n_true,
        "counted_crossings": sum(counted.values()),
        "lines": per_line,
        "zone_occupancy_mae": occupancy_mae,
    }


def evaluate_run(gt: GroundTruth, run: RunRecord) -> dict[str, Any]:
    """Every figure of a run: the distance variant at the top level (``hota``, ``mota``, ``recall``,
    ``precision`` in percent, ``ids`` a count), the IoU variant under ``iou``, and the counting figures."""
    dist = tracking_metrics(gt, run, "distance")
    out: dict[str, Any] = dict(dist)
    out["iou"] = tracking_metrics(gt, run, "iou")
    out.update(counting_metrics(gt, run))
    out["frames_evaluated"] = len(run.tracks)
    out["frames_total"] = len(gt.frames)
    return out


def format_summary(fig: dict[str, Any]) -> str:
    """The accuracy summary printed at the end of a run."""
    iou = fig["iou"]
    lines = [
        "accuracy against the ground truth (site frame, active tracks):",
        f"  by BEV centre distance <= 0.5 m: MOTA {fig['mota']:.1f}  HOTA {fig['hota']:.1f}  IDS {fig['ids']}  "
        f"recall {fig['recall']:.1f}  precision {fig['precision']:.1f}",
        f"  by 3D IoU >= 0.25:               MOTA {iou['mota']:.1f}  HOTA {iou['hota']:.1f}  IDS {iou['ids']}  "
        f"recall {iou['recall']:.1f}  precision {iou['precision']:.1f}",
        f"  line crossings: counted {fig['counted_crossings']} of {fig['true_crossings']} true, "
        f"count error {fig['count_error_pct']:.1f} %",
    ]
    for line, row in fig["lines"].items():
        lines.append(f"    {line}: in {row['counted_in']}/{row['true_in']}, out {row['counted_out']}/{row['true_out']}")
    if fig["zone_occupancy_mae"]:
        zones = ", ".join(f"{z} {v:.2f}" for z, v in fig["zone_occupancy_mae"].items())
        lines.append(f"  zone occupancy mean absolute error (persons): {zones}")
    lines.append(f"  frames with published tracks: {fig['frames_evaluated']} of {fig['frames_total']}")
    return "\n".join(lines)
