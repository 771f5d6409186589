"""CPU inference time of the pillars backend per QT128 frame, and the size of the shipped model.

Renders full single-return QT128 frames (every return, ceiling included) of the office and the lobby with people,
and times ``detect`` (pose, pillars, network, decoding, ROI features, NMS) after the backend's warm-up. Wall time
depends on what else runs on the machine; the process CPU time per frame (all threads) is printed too: divided by
the thread count it is the wall time the frame would take on otherwise idle cores with perfect parallel scaling.

    .venv/bin/python benchmarks/pillars_speed.py [--threads 2] [--frames 20] [--weights FILE]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

from services.detector.pillars.backend import PillarsDetector, shipped_weights_path
from services.detector.pillars.data import SimSource, render_source
from shared.geometry import Pose


def main(argv: list[str] | None = None) -> int:
    """Time the backend and print the figures."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    p.add_argument("--frames", type=int, default=10, help="frames per scene")
    p.add_argument("--weights", default=None, help="weights file (default: the shipped model)")
    p.add_argument("--grid-m", type=float, default=None, help="side of a square grid to try instead, m")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    options: dict[str, object] = {"weights": args.weights, "threads": args.threads}
    det = PillarsDetector(options)
    if args.grid_m:
        assert det._predictor is not None
        half = args.grid_m / 2
        net = det._predictor.net
        net.config = net.config.model_copy(update={"grid_min_m": (-half, -half), "grid_max_m": (half, half)})
    path = args.weights or shipped_weights_path()
    size_mb = __import__("os").path.getsize(path) / 1e6
    print(f"model {path}: {size_mb:.2f} MB; grid {det._predictor.net.config.grid_shape if det._predictor else '?'}; "
          f"threads {torch.get_num_threads()}; warm-up {det.warmup_ms:.0f} ms")  # fmt: skip
    for scene, people in (("office", 20), ("lobby", 40)):
        frames = render_source(
            SimSource(scene=scene, seed=4242, n_people=people, n_frames=args.frames, warmup_s=10.0),
            z_range_m=(-100.0, 100.0),
            half_extent_m=1000.0,
        )
        ms: list[float] = []
        cpu_ms: list[float] = []
        n_pts: list[int] = []
        for f in frames:
            sx, sy = float(f.sensor_xy[0]), float(f.sensor_xy[1])
            pts = f.points.copy()
            pts[:, 0] -= sx
            pts[:, 1] -= sy
            t0, c0 = time.perf_counter(), time.process_time()
            out = det.detect(pts, Pose((sx, sy, 0.0)), 0)
            ms.append((time.perf_counter() - t0) * 1e3)
            cpu_ms.append((time.process_time() - c0) * 1e3)
            n_pts.append(len(pts))
            assert len(out) >= 0
        a = np.asarray(ms)
        print(f"{scene:>7}: {np.mean(n_pts):.0f} points/frame, detect ms median {np.median(a):.1f} "
              f"p90 {np.percentile(a, 90):.1f} max {a.max():.1f}; CPU ms median {np.median(cpu_ms):.1f} "
              f"over {len(a)} frames")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
