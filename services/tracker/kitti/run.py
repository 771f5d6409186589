"""Run the tracker core over KITTI sequences and score the output (the offline twin of the live service)."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from services.tracker.core import TrackerConfig
from services.tracker.fusion import SensorFrame
from services.tracker.site import SiteTracker, SiteTrackerOptions
from shared.detections import Detections as SiteDetections
from shared.kitti.io import (
    Calibration,
    Detections,
    Labels,
    boxes_to_camera,
    camera_boxes_to_zup,
    camera_to_boxes,
    format_result_line,
    halve_rate,
    parse_label_lines,
    pointrcnn_score_to_probability,
    project_boxes_2d,
    read_calibration,
    read_detections,
    read_labels,
    read_sequence_lengths,
)
from shared.kitti.track_eval import FrameData, SequenceData, evaluate

FloatArray = npt.NDArray[np.float64]

REPO_ROOT = Path(__file__).resolve().parents[3]
DEFAULT_IMAGE_WH = (1242, 375)


def default_data_dir() -> Path:
    """``$SPBTRACK_KIT_DIR/data/kitti`` or ``<repo>/../shared/data/kitti``."""
    kit = Path(os.environ.get("SPBTRACK_KIT_DIR", REPO_ROOT.parent / "shared"))
    return kit / "data" / "kitti"


def list_sequences(data_dir: Path) -> list[str]:
    """Every sequence with a label file, sorted."""
    return sorted(p.stem for p in (data_dir / "labels").glob("*.txt"))


@dataclass
class SequenceInput:
    """Detections (our frame, probabilities), labels and calibration of one sequence at one rate."""

    name: str
    n_frames: int
    frame_period_ns: int
    calib: Calibration
    det_frame: npt.NDArray[np.int64]
    det_boxes: FloatArray  # (N, 7) our convention, LiDAR frame
    det_scores: FloatArray  # (N,) probabilities
    gt_frame: npt.NDArray[np.int64]
    gt_ids: npt.NDArray[np.int64]
    gt_types: list[str]
    gt_ignored: npt.NDArray[np.bool_]
    gt_cam: FloatArray
    gt_box2d: FloatArray


def load_sequence(data_dir: Path, name: str, hz: int, with_detections: bool = True) -> SequenceInput:
    """Read one sequence; ``hz`` 5 keeps even frames renumbered f -> f // 2.

    Without ``with_detections`` (scoring result files) the detection file is not read and may be absent.
    """
    if hz not in (10, 5):
        raise ValueError(f"hz must be 10 or 5, got {hz}")
    calib = read_calibration(data_dir / "calib" / f"{name}.txt")
    det_path = data_dir / "detections_pointrcnn_pedestrian" / f"{name}.txt"
    if with_detections:
        dets = read_detections(det_path)
    else:
        dets = Detections(frame=np.zeros(0, np.int64), cam=np.zeros((0, 7)), raw_score=np.zeros(0))
    labels = read_labels(data_dir / "labels" / f"{name}.txt")
    det_frame, det_cam, det_raw = dets.frame, dets.cam, dets.raw_score
    gt_frame = labels.frame
    lab_keep = np.ones(gt_frame.shape[0], dtype=bool)
    lengths: dict[str, int] = {}
    tsv = data_dir / "sequences.tsv"
    if tsv.exists():
        lengths = read_sequence_lengths(tsv)
    if name in lengths:
        n10 = lengths[name]
    else:
        last = max(int(det_frame.max(initial=-1)), int(gt_frame.max(initial=-1)))
        n10 = last + 1
    if hz == 5:
        dk, det_frame = halve_rate(det_frame)
        det_frame, det_cam, det_raw = det_frame[dk], det_cam[dk], det_raw[dk]
        lab_keep, gt_frame = halve_rate(gt_frame)
        n_frames = (n10 + 1) // 2
    else:
        n_frames = n10
    typ = [t for t, k in zip(labels.obj_type, lab_keep.tolist(), strict=True) if k]
    gt_ids = labels.track_id[lab_keep]
    gt_frame = gt_frame[lab_keep]
    ignored = (labels.truncated[lab_keep] > 0) | (labels.occluded[lab_keep] > 2)
    return SequenceInput(
        name=name,
        n_frames=n_frames,
        frame_period_ns=int(1e9 / hz),
        calib=calib,
        det_frame=det_frame,
        det_boxes=camera_to_boxes(det_cam, calib),
        det_scores=pointrcnn_score_to_probability(det_raw),
        gt_frame=gt_frame,
        gt_ids=gt_ids,
        gt_types=typ,
        gt_ignored=ignored,
        gt_cam=labels.cam[lab_keep],
        gt_box2d=labels.box2d[lab_keep],
    )


def parse_results(lines: list[str], where: str) -> Labels:
    """KITTI result lines (18 columns) -> the Pedestrian rows, as the published script loads them.

    Rows whose type does not contain "pedestrian" (case-insensitive) and rows with track id -1 are skipped; a
    track id twice in one frame is an error (the script refuses such files).
    """
    res = parse_label_lines(lines, where)
    ok = np.array(["pedestrian" in t.lower() for t in res.obj_type], dtype=bool).reshape(-1) & (res.track_id != -1)
    res = Labels(
        frame=res.frame[ok],
        track_id=res.track_id[ok],
        obj_type=[t for t, k in zip(res.obj_type, ok.tolist(), strict=True) if k],
        truncated=res.truncated[ok],
        occluded=res.occluded[ok],
        box2d=res.box2d[ok],
        cam=res.cam[ok],
        score=res.score[ok],
    )
    pairs = res.frame * (int(res.track_id.max(initial=0)) + 1) + res.track_id
    uniq, counts = np.unique(pairs, return_counts=True)
    if np.any(counts > 1):
        dup = int(uniq[counts > 1][0])
        n = int(res.track_id.max(initial=0)) + 1
        raise ValueError(f"{where}: track id {dup % n} occurs twice in frame {dup // n}")
    return res


def read_results(path: Path) -> Labels:
    """Read one sequence's KITTI result file (see :func:`parse_results`)."""
    return parse_results(path.read_text().splitlines(), str(path))


def sequence_data(seq: SequenceInput, results: Labels) -> SequenceData:
    """Ground truth of ``seq`` and tracker rows ``results`` (camera boxes, 2D boxes, scores) per frame."""
    if results.frame.size and (results.frame.min() < 0 or results.frame.max() >= seq.n_frames):
        bad = int(results.frame.max() if results.frame.max() >= seq.n_frames else results.frame.min())
        raise ValueError(f"sequence {seq.name}: result frame {bad} outside 0..{seq.n_frames - 1}")
    t_order = np.argsort(results.frame, kind="stable")
    t_bounds = np.searchsorted(results.frame[t_order], np.arange(seq.n_frames + 1))
    gt_order = np.argsort(seq.gt_frame, kind="stable")
    g_bounds = np.searchsorted(seq.gt_frame[gt_order], np.arange(seq.n_frames + 1))
    frames: list[FrameData] = []
    for f in range(seq.n_frames):
        ti = t_order[t_bounds[f] : t_bounds[f + 1]]
        gi = gt_order[g_bounds[f] : g_bounds[f + 1]]
        types = [seq.gt_types[i] for i in gi.tolist()]
        ped = np.array(
            [t == "Pedestrian" and seq.gt_ids[i] != -1 for t, i in zip(types, gi.tolist(), strict=True)], dtype=bool
        )
        dc = np.array([t == "DontCare" for t in types], dtype=bool)
        gp = gi[ped] if gi.size else gi
        frames.append(
            FrameData(
                gt_ids=seq.gt_ids[gp],
                gt_ignored=seq.gt_ignored[gp],
                gt_boxes=camera_boxes_to_zup(seq.gt_cam[gp]),
                dc_boxes=seq.gt_box2d[gi[dc]] if gi.size else np.zeros((0, 4)),
                trk_ids=results.track_id[ti],
                trk_boxes=camera_boxes_to_zup(results.cam[ti]),
                trk_box2d=results.box2d[ti],
                trk_scores=results.score[ti],
            )
        )
    return SequenceData(seq.name, frames)


@dataclass
class SequenceOutput:
    """Tracker results of one sequence."""

    lines: list[str]
    data: SequenceData
    loop_s: float
    frames: int


def track_sequence(
    seq: SequenceInput, config: TrackerConfig, image_wh: tuple[int, int] = DEFAULT_IMAGE_WH
) -> SequenceOutput:
    """Track one sequence; keep the tracks the live service would publish as active, inside the camera view."""
    # The site pipeline of the live tracker service, one sensor, one frame per slot (no merging, no box times).
    core = SiteTracker("kitti", SiteTrackerOptions(tracker=config, box_times=False))
    order = np.argsort(seq.det_frame, kind="stable")
    det_frame = seq.det_frame[order]
    boxes, scores = seq.det_boxes[order], seq.det_scores[order]
    bounds = np.searchsorted(det_frame, np.arange(seq.n_frames + 1))
    per_frame_tracks: list[tuple[list[int], FloatArray, list[float]]] = []
    t0 = time.perf_counter()
    for f in range(seq.n_frames):
        a, b = bounds[f], bounds[f + 1]
        stamp = f * seq.frame_period_ns
        dets = SiteDetections.of(boxes[a:b], scores[a:b])
        outs = core.step([SensorFrame("kitti", f, stamp, stamp, dets)]).tracks
        act = [o for o in outs if o.state == "active"]
        per_frame_tracks.append(
            (
                [o.id for o in act],
                np.array([o.box for o in act], dtype=np.float64).reshape(-1, 7),
                [o.score for o in act],
            )
        )
    loop_s = time.perf_counter() - t0

    lines: list[str] = []
    for f in range(seq.n_frames):
        ids, bx, sc = per_frame_tracks[f]
        cam = boxes_to_camera(bx, seq.calib)
        box2d, valid = project_boxes_2d(cam, seq.calib, image_wh)
        ids_a = np.array(ids, dtype=np.int64)[valid]
        cam_v, box2d_v = cam[valid], box2d[valid]
        sc_a = np.array(sc, dtype=np.float64)[valid]
        for i in range(ids_a.shape[0]):
            lines.append(format_result_line(f, int(ids_a[i]), box2d_v[i], cam_v[i], float(sc_a[i])))
    # Score exactly what is written (boxes to 4 decimals, scores to 6), so that scoring the written files with
    # ``--results-in`` gives the same figures bit for bit, under either evaluator.
    data = sequence_data(seq, parse_results(lines, f"tracker output of {seq.name}"))
    return SequenceOutput(lines=lines, data=data, loop_s=loop_s, frames=seq.n_frames)


@dataclass
class KittiRun:
    """Metrics and timing of one evaluation run."""

    metrics: dict[str, float]
    loop_s: float
    frames: int
    results: dict[str, list[str]]


def run_kitti(
    data_dir: Path,
    seqs: list[str],
    hz: int,
    config: TrackerConfig | None = None,
    image_wh: tuple[int, int] = DEFAULT_IMAGE_WH,
    with_hota: bool = True,
    evaluator: str = "rule",
    per_sequence: bool = False,
) -> KittiRun:
    """Track and evaluate the given sequences (``evaluator``: "rule" or "published-script")."""
    cfg = config or TrackerConfig()
    outs = [track_sequence(load_sequence(data_dir, s, hz), cfg, image_wh) for s in seqs]
    metrics = evaluate([o.data for o in outs], with_hota=with_hota, evaluator=evaluator, per_sequence=per_sequence)
    return KittiRun(
        metrics=metrics,
        loop_s=sum(o.loop_s for o in outs),
        frames=sum(o.frames for o in outs),
        results={s: o.lines for s, o in zip(seqs, outs, strict=True)},
    )


def score_results(
    data_dir: Path,
    seqs: list[str],
    hz: int,
    results_dir: Path,
    with_hota: bool = True,
    evaluator: str = "rule",
    per_sequence: bool = False,
) -> KittiRun:
    """Score a folder of KITTI result files (``NNNN.txt`` per sequence, any tracker) against the labels.

    At ``hz`` 5 the labels are halved (even frames renumbered f -> f // 2) and the result files are expected in
    that numbering already, as a tracker run on the halved detections writes them.
    """
    data: list[SequenceData] = []
    frames = 0
    for s in seqs:
        path = results_dir / f"{s}.txt"
        if not path.is_file():
            raise ValueError(f"no result file for sequence {s} in {results_dir}")
        seq = load_sequence(data_dir, s, hz, with_detections=False)
        data.append(sequence_data(seq, read_results(path)))
        frames += seq.n_frames
    metrics = evaluate(data, with_hota=with_hota, evaluator=evaluator, per_sequence=per_sequence)
    return KittiRun(metrics=metrics, loop_s=0.0, frames=frames, results={})
