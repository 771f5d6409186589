"""End-to-end tracking on held-out simulated recordings: MOTA and IDS with each detector, with and without FS.

Renders 10 Hz recordings (seeds never used in training) of every scene, runs the geometric and the pillars
detectors, feeds the tracker (site frame, real stamps) with and without the detectors' re-ID features (without,
the affinity is geometric only), and scores the *active* tracks against the simulator's ground truth with CLEAR MOT
by BEV centre distance (Hungarian per frame, a match within 0.5 m). People with fewer than 10 returns are
"ignored": a track on one is neither a true nor a false positive, and missing one costs nothing.

    .venv/bin/python benchmarks/pillars_tracking.py [--seconds 10] [--threads 2] [--json F]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import numpy.typing as npt
from scipy.optimize import linear_sum_assignment

from services.detector.pillars.data import FrameSample, SimSource, load_or_render
from services.detector.presets import with_preset
from services.detector.registry import create_detector
from services.tracker.core import Tracker, TrackerConfig
from shared.geometry import Pose

F64 = npt.NDArray[np.float64]
MATCH_M = 0.5
MIN_HITS = 10


def clear_mot(frames: list[FrameSample], tracks: list[list[tuple[int, F64]]]) -> dict[str, float]:
    """MOTA, IDS, FP, FN of one recording (active tracks only)."""
    n_gt = fp = fn = ids = tp = 0
    last_track: dict[int, int] = {}
    for f, trk in zip(frames, tracks, strict=True):
        seen = f.hits >= MIN_HITS
        gt = f.boxes[:, :2].astype(np.float64)
        gid = f.person_ids
        t_xy = np.array([b[:2] for _, b in trk]).reshape(-1, 2)
        t_id = [i for i, _ in trk]
        d = (
            np.hypot(t_xy[:, None, 0] - gt[None, :, 0], t_xy[:, None, 1] - gt[None, :, 1])
            if len(gt)
            else np.zeros((len(t_xy), 0))
        )
        matched_t: set[int] = set()
        matched_g: set[int] = set()
        if d.size:
            cost = np.where(d <= MATCH_M, d, 1e6)
            rows, cols = linear_sum_assignment(cost)
            for r, c in zip(rows, cols, strict=True):
                if cost[r, c] >= 1e6:
                    continue
                matched_t.add(int(r))
                matched_g.add(int(c))
                if seen[c]:
                    tp += 1
                    g = int(gid[c])
                    if g in last_track and last_track[g] != t_id[r]:
                        ids += 1
                    last_track[g] = t_id[r]
        fp += sum(1 for r in range(len(t_xy)) if r not in matched_t)
        fn += sum(1 for c in range(len(gt)) if seen[c] and c not in matched_g)
        n_gt += int(seen.sum())
    mota = 1.0 - (fn + fp + ids) / max(n_gt, 1)
    return {"mota": mota, "ids": ids, "fp": fp, "fn": fn, "tp": tp, "n_gt": n_gt}


def main(argv: list[str] | None = None) -> int:
    """Run both detectors and the tracker on the recordings and print the figures."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=10.0, help="length of each recording, s")
    p.add_argument("--seed", type=int, default=3000, help="seed of the recordings (one per scene)")
    p.add_argument("--weights", default=None, help="pillars weights (default: the shipped model)")
    p.add_argument("--cache-dir", default=None, help="cache of rendered frames")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--json", default=None, help="write the figures to this JSON file")
    p.add_argument("--backends", default="geometric,pillars", help="comma-separated backends to run")
    p.add_argument(
        "--f1-thresholds",
        default=None,
        help="per-backend tracker F1 thresholds, e.g. geometric=0.5,pillars=0.46 (the detector's best-F1 score on "
        "validation data, as the paper sets it); default: the tracker's default",
    )
    args = p.parse_args(argv)
    f1: dict[str, float] = {}
    if args.f1_thresholds:
        for item in args.f1_thresholds.split(","):
            key, _, value = item.partition("=")
            f1[key] = float(value)
    n = round(args.seconds * 10)
    recordings = []
    for i, (scene, people) in enumerate((("office", 14), ("lobby", 30), ("corridor", 8))):
        src = SimSource(scene=scene, seed=args.seed + i, n_people=people, n_frames=n, frame_spacing_s=0.1)
        recordings.append(load_or_render(src, Path(args.cache_dir) if args.cache_dir else None))
    detectors = {
        "geometric": lambda: create_detector("geometric", **with_preset("qt128")),
        "pillars": lambda: create_detector("pillars", weights=args.weights, threads=args.threads),
    }
    report: dict[str, dict[str, float]] = {}
    for name in args.backends.split(","):
        det = detectors[name]()
        per_rec = []
        for frames in recordings:
            outs = []
            for f in frames:
                sx, sy = float(f.sensor_xy[0]), float(f.sensor_xy[1])
                pts = f.points.copy()
                pts[:, 0] -= sx
                pts[:, 1] -= sy
                outs.append(det.detect(pts, Pose((sx, sy, 0.0)), 0))
            per_rec.append(outs)
        det.close()
        for use_fs in (False, True):
            totals = {"ids": 0.0, "fp": 0.0, "fn": 0.0, "tp": 0.0, "n_gt": 0.0}
            for frames, outs in zip(recordings, per_rec, strict=True):
                life = {"f1_threshold": f1[name]} if name in f1 else {}
                tracker = Tracker(TrackerConfig.model_validate({"life": life}))
                tracks: list[list[tuple[int, F64]]] = []
                for k, (f, d) in enumerate(zip(frames, outs, strict=True)):
                    feats = d.features if use_fs else None
                    out = tracker.step(k * 100_000_000, d.with_(features=feats), ego_xy_m=f.sensor_xy)
                    tracks.append([(t.id, np.asarray(t.box)) for t in out if t.state == "active"])
                m = clear_mot(frames, tracks)
                for key in totals:
                    totals[key] += m[key]
            mota = 1.0 - (totals["fn"] + totals["fp"] + totals["ids"]) / max(totals["n_gt"], 1.0)
            label = f"{name} {'with' if use_fs else 'without'} FS"
            report[label] = {"mota": mota, **totals}
            print(f"{label:>24}: MOTA {mota:.3f} IDS {totals['ids']:.0f} FP {totals['fp']:.0f} "
                  f"FN {totals['fn']:.0f} (GT {totals['n_gt']:.0f})")  # fmt: skip
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
