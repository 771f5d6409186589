"""KITTI sequence 0000 (real Velodyne points): the learned backends next to the geometric one and PointRCNN.

The pillars model is trained on simulated indoor QT128 frames only; KITTI is an outdoor street seen by a
Velodyne HDL-64E on a car, so this measures the sim-to-real (and indoor-to-outdoor, sensor-to-sensor) gap. The
backend is configured for KITTI: floor 1.73 m below the sensor, reflectance scaled from [0, 1] to 0..255, and a grid
from 0 to 40 m ahead and 20 m to each side (the camera's field of view, where the labels are).

    .venv/bin/python benchmarks/pillars_kitti.py [--data ../shared/data/kitti_seq0000] [--threads 2] [--json F]
        [--only ROW,ROW] [--pointnet-weights F] [--speed]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import numpy.typing as npt

from services.detector.eval_cli import detector_callable, evaluate_sequence, file_callable, resolve_data_dir
from services.detector.presets import backend_options, with_preset
from services.detector.registry import create_detector
from shared.geometry import Pose
from shared.kitti.sequence import KittiSequence, read_bin

KITTI_NETWORK_GRID = {"grid_min_m": (0.0, -20.0), "grid_max_m": (40.0, 20.0)}
F64 = npt.NDArray[np.float64]
Run = Callable[[int, Path], tuple[F64, F64]]


def rescored_by_pillars(geometric: Run, pillars: Run, radius_m: float = 0.5, floor: float = 0.02) -> Run:
    """Geometric boxes scored ``sqrt(geometric * p)``, ``p`` the best pillars score within ``radius_m`` (BEV) of the
    box centre, ``floor`` when there is none (the pillars backend returns nothing below 0.02)."""

    def run(frame: int, path: Path) -> tuple[F64, F64]:
        boxes, scores = geometric(frame, path)
        pboxes, pscores = pillars(frame, path)
        best = np.full(len(boxes), floor)
        if len(boxes) and len(pboxes):
            d = np.hypot(boxes[:, None, 0] - pboxes[None, :, 0], boxes[:, None, 1] - pboxes[None, :, 1])
            near = np.where(d <= radius_m, pscores[None, :], 0.0).max(axis=1)
            best = np.maximum(best, near)
        return boxes, np.sqrt(scores * best)

    return run


def speed(seq: KittiSequence, threads: int, step: int = 5, repeats: int = 2) -> int:
    """Median wall and CPU ms per frame of geometric and geometric+pointnet, run alternately on every ``step``-th
    frame (so both see the same machine load); prints their CPU ratio."""
    frames = [read_bin(path) for path in seq.frames[::step]]
    dets = {
        "geometric": create_detector("geometric", **with_preset("kitti")),
        "geometric+pointnet": create_detector(
            "geometric+pointnet", **backend_options("geometric+pointnet", "kitti", {"threads": threads})
        ),
    }
    wall: dict[str, list[float]] = {k: [] for k in dets}
    cpu: dict[str, list[float]] = {k: [] for k in dets}
    for _ in range(repeats):
        for pts in frames:
            for name, det in dets.items():
                t0, c0 = time.perf_counter(), time.process_time()
                det.detect(pts, Pose(), 0)
                wall[name].append(time.perf_counter() - t0)
                cpu[name].append(time.process_time() - c0)
    for name in dets:
        print(f"{name:>20}: {len(wall[name])} frames, median wall {1e3 * np.median(wall[name]):.1f} ms, "
              f"CPU {1e3 * np.median(cpu[name]):.1f} ms")  # fmt: skip
    ratio = np.median(cpu["geometric+pointnet"]) / np.median(cpu["geometric"])
    print(f"CPU ratio geometric+pointnet / geometric: {ratio:.2f}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Evaluate and print pedestrian figures (BEV centre distance 0.5 m, camera field of view)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", default=None, help="KITTI sequence folder (default: the kit's kitti_seq0000)")
    p.add_argument("--weights", default=None, help="pillars weights (default: the shipped model)")
    p.add_argument("--pointnet-weights", default=None, help="cluster classifier weights (default: the shipped one)")
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--only", default=None, help="comma-separated rows to run (default: all)")
    p.add_argument("--speed", action="store_true", help="only time geometric vs geometric+pointnet, interleaved")
    p.add_argument("--intensity-gain", type=float, default=255.0, help="KITTI reflectance [0, 1] is multiplied by this")
    p.add_argument("--json", default=None, help="write the figures to this JSON file")
    args = p.parse_args(argv)
    data = resolve_data_dir(args.data)
    if not data.is_dir():
        print(f"skipped: no KITTI sequence at {data}", file=sys.stderr)
        return 0
    seq = KittiSequence.open(data)
    if args.speed:
        return speed(seq, args.threads)
    from services.detector.pillars.backend import PillarsDetector

    def pillars() -> Run:
        base = PillarsDetector({"weights": args.weights, "warmup_frames": 0})
        assert base._predictor is not None
        network = base._predictor.net.config.model_copy(update=KITTI_NETWORK_GRID).model_dump()
        base.close()
        det = create_detector("pillars", weights=args.weights, threads=args.threads, floor_z_m=-1.73,
                              intensity_gain=args.intensity_gain, network=network)  # fmt: skip
        return detector_callable(det)

    def geometric() -> Run:
        return detector_callable(create_detector("geometric", **with_preset("kitti")))

    def pointnet(score: str) -> Callable[[], Run]:
        opts = {"weights": args.pointnet_weights, "threads": args.threads, "score": score}
        return lambda: detector_callable(create_detector("geometric+pointnet", **backend_options(
            "geometric+pointnet", "kitti", opts)))  # fmt: skip

    builders: dict[str, Callable[[], Run]] = {
        "pillars": pillars,
        "geometric": geometric,
        "geometric+pointnet": pointnet("fused"),
        "geometric+pointnet (network)": pointnet("network"),
        "geometric x pillars": lambda: rescored_by_pillars(geometric(), pillars()),
    }
    ref = data / "pointrcnn_pedestrian_0000.txt"
    if ref.is_file():
        builders["pointrcnn"] = lambda: file_callable(seq, ref)
    if args.only:
        wanted = args.only.split(",")
        unknown = [w for w in wanted if w not in builders]
        if unknown:
            print(f"error: unknown rows {unknown}; valid: {', '.join(builders)}", file=sys.stderr)
            return 2
        builders = {k: v for k, v in builders.items() if k in wanted}
    report: dict[str, dict[str, object]] = {}
    for name, build in builders.items():
        results, stats = evaluate_sequence(seq, build())
        ped = results["pedestrian"]["centre"]
        pts = {f"{p.threshold:g}": (p.tp, p.recall, p.fp_per_frame) for p in ped.points}
        bf = ped.best_f1
        report[name] = {
            "ap": ped.ap,
            "n_gt": ped.n_gt,
            "best_f1": bf.__dict__,
            "max_recall_at_3_fp_per_frame": ped.max_recall_at_3_fp,
            "ms_per_frame": stats["ms_per_frame"],
            "thresholds": pts,
        }
        print(f"{name:>28}: AP {ped.ap:.3f}; best F1 at {bf.threshold:.2f}: {bf.tp}/{ped.n_gt} found "
              f"(recall {bf.recall:.3f}) at {bf.fp_per_frame:.2f} FP/frame; max recall at <= 3 FP/frame "
              f"{ped.max_recall_at_3_fp:.3f}; {stats['ms_per_frame']:.0f} ms/frame")  # fmt: skip
        for t, (tp, r, fp) in pts.items():
            print(f"{'':>28}  score >= {t:>4}: {tp}/{ped.n_gt} (recall {r:.3f}) at {fp:.2f} FP/frame")
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
