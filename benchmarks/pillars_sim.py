"""Held-out simulated scenes: person AP (BEV centre distance 0.5 m) and re-ID separation, pillars vs geometric.

Renders validation sources from seeds never used in training (every scene, sensors at jittered heights, tilts and
headings), runs both backends through the shared detector interface, and prints AP, the best-F1 operating point,
and for re-ID the cosine between embeddings of the same person in different frames of a recording vs different
people (mean of each, and the AUC: the chance that a same-person pair scores above a different-person pair).

With ``--street-seeds N`` the backends also run on N held-out generated streets (``shared/sim/street.py``, seeds
2000..; HDL-64E pattern from a car's height; the ``kitti`` preset; pillars is skipped there: it is an indoor model).
``geometric+pointnet`` (and ``geometric+pointnet:network``, its classifier's score alone) is the geometric backend's
boxes re-scored by the cluster classifier; it sees the sensor at its true height above the floor (as trained), where
the other rows put the sensor's pose on the floor as the figures recorded before were measured (``geometric:true-
height`` runs the geometric backend the same way).

    .venv/bin/python benchmarks/pillars_sim.py [--seeds 3] [--frames 10] [--json out.json] [--threads 2]
        [--backends geometric,pillars,geometric+pointnet] [--street-seeds 6]
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import numpy.typing as npt

from services.detector.base import Detector
from services.detector.pillars.data import FrameSample, default_sources, load_or_render
from services.detector.presets import with_preset
from services.detector.registry import create_detector
from shared.geometry import Pose
from shared.kitti.detect_eval import CENTRE_05, Accumulator, match_frame, summarise

F64 = npt.NDArray[np.float64]


def street_samples(seed: int, n_frames: int) -> list[FrameSample]:
    """Held-out street frames as samples (the road at z = 0 below the sensor, reflectivity in [0, 1] as KITTI's)."""
    from shared.sim.street import render_street

    out = []
    for i, f in enumerate(render_street(seed, n_frames)):
        pts = f.points.copy()
        pts[:, 2] += f.sensor_height_m
        pts[:, 3] /= 255.0
        boxes = f.boxes.copy()
        boxes[:, 2] += f.sensor_height_m
        ids = np.arange(len(f.boxes), dtype=np.int64) + 1000 * i
        out.append(FrameSample(pts, np.zeros(2), boxes, f.hits, ids, f"street_{seed}", f.sensor_height_m))
    return out


def run_detector(detector: Detector, frame: FrameSample, true_height: bool = False) -> tuple[F64, F64, F64 | None]:
    """Boxes, scores and features of one sample (points given relative to the sensor, gravity-aligned).

    By default the sensor's pose is put on the floor (z = 0, as the figures recorded before were measured); with
    ``true_height`` at its real height above the floor (when the sample knows it).
    """
    sx, sy = float(frame.sensor_xy[0]), float(frame.sensor_xy[1])
    sz = float(frame.sensor_z_m) if true_height and np.isfinite(frame.sensor_z_m) else 0.0
    pts = frame.points.copy()
    pts[:, 0] -= sx
    pts[:, 1] -= sy
    pts[:, 2] -= sz
    det = detector.detect(pts, Pose((sx, sy, sz)), 0)
    feats = None if det.features is None else det.features.astype(np.float64)
    return det.boxes.astype(np.float64), det.scores.astype(np.float64), feats


def reid_figures(samples: list[tuple[str, int, int, F64]]) -> dict[str, float]:
    """Same- vs different-person cosine over pairs from different frames of one source."""
    same: list[float] = []
    diff: list[float] = []
    by_source: dict[str, list[tuple[int, int, F64]]] = {}
    for src, frame, pid, feat in samples:
        by_source.setdefault(src, []).append((frame, pid, feat))
    for items in by_source.values():
        feats = np.stack([f for _, _, f in items])
        frames = np.array([fr for fr, _, _ in items])
        pids = np.array([p for _, p, _ in items])
        cos = feats @ feats.T
        other_frame = frames[:, None] != frames[None, :]
        upper = np.triu(np.ones_like(cos, dtype=bool), 1) & other_frame
        same_mask = upper & (pids[:, None] == pids[None, :])
        diff_mask = upper & (pids[:, None] != pids[None, :])
        same.extend(cos[same_mask].tolist())
        diff.extend(cos[diff_mask].tolist())
    if not same or not diff:
        return {"same_mean": float("nan"), "different_mean": float("nan"), "auc": float("nan"), "pairs_same": 0}
    s, d = np.asarray(same), np.asarray(diff)
    rng = np.random.default_rng(0)
    ds = rng.choice(d, size=min(len(d), 200_000), replace=False)
    # AUC via ranks: P(same > different) + 0.5 P(equal).
    allv = np.concatenate([s, ds])
    ranks = np.argsort(np.argsort(allv, kind="stable"), kind="stable") + 1.0
    auc = (ranks[: len(s)].sum() - len(s) * (len(s) + 1) / 2) / (len(s) * len(ds))
    return {"same_mean": float(s.mean()), "different_mean": float(d.mean()), "auc": float(auc),
            "pairs_same": len(s), "pairs_different": len(d)}  # fmt: skip


def evaluate(name: str, detect: Callable[[FrameSample], tuple[F64, F64, F64 | None]], frames: list[FrameSample],
             min_hits: int) -> dict[str, object]:  # fmt: skip
    """AP / best F1 and re-ID figures of one backend."""
    acc = Accumulator()
    reid: list[tuple[str, int, int, F64]] = []
    ms: list[float] = []
    for k, f in enumerate(frames):
        boxes, scores, feats = detect(f)
        seen = f.hits >= min_hits
        gt, hidden = f.boxes[seen].astype(np.float64), f.boxes[~seen].astype(np.float64)
        tp, ignored = match_frame(boxes, scores, gt, hidden, CENTRE_05)
        acc.add(scores, tp, ignored, int(seen.sum()))
        if feats is not None and len(boxes) and len(gt):
            d = np.hypot(boxes[:, None, 0] - gt[None, :, 0], boxes[:, None, 1] - gt[None, :, 1])
            ids = f.person_ids[seen]
            for j in range(len(gt)):
                i = int(np.argmin(d[:, j]))
                if d[i, j] <= 0.5 and f.hits[seen][j] >= 30:
                    reid.append((f.source, k, int(ids[j]), feats[i]))
    res = summarise(acc, CENTRE_05, (0.1, 0.3, 0.5, 0.7))
    out: dict[str, object] = {
        "backend": name,
        "ap": res.ap,
        "n_gt": res.n_gt,
        "frames": res.n_frames,
        "best_f1": res.best_f1.__dict__,
        "reid": reid_figures(reid),
    }
    del ms
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the comparison and print it."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, default=3, help="held-out seeds per scene (seeds 2000..)")
    p.add_argument("--frames", type=int, default=10, help="frames per source (1 s apart)")
    p.add_argument("--min-hits", type=int, default=10, help="people with fewer returns are ignored")
    p.add_argument("--weights", default=None, help="pillars weights (default: the shipped model)")
    p.add_argument("--cache-dir", default=None, help="cache of rendered frames")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--json", default=None, help="write the figures to this JSON file")
    p.add_argument("--backends", default="geometric,pillars", help="comma-separated backends to run")
    p.add_argument("--options", default=None, help="JSON of extra pillars backend options (e.g. roi_scale)")
    p.add_argument("--pointnet-weights", default=None, help="cluster classifier weights (default: the shipped one)")
    p.add_argument("--street-seeds", type=int, default=0, help="also score this many held-out streets (2000..)")
    p.add_argument("--street-frames", type=int, default=4, help="frames per held-out street")
    args = p.parse_args(argv)
    sources = default_sources(range(2000, 2000 + args.seeds), args.frames)
    frames: list[FrameSample] = []
    for src in sources:
        frames.extend(load_or_render(src, Path(args.cache_dir) if args.cache_dir else None))
    print(f"{len(frames)} held-out frames from {len(sources)} sources", file=sys.stderr)
    street: list[FrameSample] = []
    for seed in range(2000, 2000 + args.street_seeds):
        street.extend(street_samples(seed, args.street_frames))
    if street:
        print(f"{len(street)} held-out street frames from {args.street_seeds} streets", file=sys.stderr)
    results = []
    for name in args.backends.split(","):
        for label, data, preset in (("rooms", frames, "qt128"), ("streets", street, "kitti")):
            if not data or (label == "streets" and name == "pillars"):
                continue
            base, _, variant = name.partition(":")
            true_height = variant == "true-height" or label == "streets"
            if base == "pillars":
                extra = json.loads(args.options) if args.options else {}
                det = create_detector("pillars", weights=args.weights, threads=args.threads, **extra)
            elif base == "geometric+pointnet":
                true_height = True  # trained with the sensor at its height
                score = "network" if variant == "network" else "fused"
                det = create_detector("geometric+pointnet", geometric=with_preset(preset), score=score,
                                      weights=args.pointnet_weights, threads=args.threads)  # fmt: skip
            else:
                det = create_detector(base, **with_preset(preset))
            run = functools.partial(run_detector, det, true_height=true_height)
            res = evaluate(name, run, data, args.min_hits)
            res["data"] = label
            results.append(res)
            det.close()
    for r in results:
        bf = r["best_f1"]
        reid = r["reid"]
        assert isinstance(bf, dict) and isinstance(reid, dict)
        print(
            f"{r['data']:>7} {r['backend']:>28}: AP@0.5m {r['ap']:.4f}  "
            f"best F1 {bf['f1']:.3f} at {bf['threshold']:.2f} "
            f"(recall {bf['recall']:.3f}, precision {bf['precision']:.3f}, FP/frame {bf['fp_per_frame']:.2f})  "
            f"re-ID cos same {reid['same_mean']:.3f} diff {reid['different_mean']:.3f} AUC {reid['auc']:.3f}"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
