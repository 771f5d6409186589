"""Milliseconds per frame of the geometric detector on one core: a QT128-size frame and a KITTI frame.

The QT128-size frame is a ray-cast office (walls, floor, furniture boxes, 12 people) sampled at the QT128's
0.4 deg x 0.8 deg pattern, which gives about 110k points. The KITTI frame is read from the kit when present
(``../shared/data/kitti_seq0000`` beside the repo, or ``$SPBTRACK_KIT_DIR``). Run with one thread per library:
``OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 taskset -c 0 .venv/bin/python benchmarks/detector_speed.py``.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "detector"))

from detector_scene import Person, Room  # noqa: E402

from services.detector.geometric import GeometricConfig, GeometricDetector  # noqa: E402
from services.detector.presets import with_preset  # noqa: E402
from shared.geometry import Pose  # noqa: E402
from shared.kitti.sequence import read_bin  # noqa: E402


def _time(det: GeometricDetector, frames: list[np.ndarray], pose: Pose, repeat: int) -> tuple[float, float, float]:
    """Median and p95 wall time and median CPU time of this process, ms (CPU time is robust to a busy machine)."""
    det.detect(frames[0], pose, 0)  # warm-up
    wall, cpu = [], []
    for i in range(repeat):
        pts = frames[i % len(frames)]
        t0, c0 = time.perf_counter(), time.process_time()
        det.detect(pts, pose, (i + 1) * 100_000_000)
        wall.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    return float(np.median(wall)), float(np.percentile(wall, 95)), float(np.median(cpu))


def main() -> int:
    """Print the figures."""
    rng = np.random.default_rng(3)
    people = [Person(float(rng.uniform(-10, 10)), float(rng.uniform(-7, 7))) for _ in range(12)]
    for el_step_deg, static in ((0.8, False), (0.8, True), (0.55, True)):
        room = Room(half_x_m=12.0, half_y_m=9.0, az_step_deg=0.4, el_step_deg=el_step_deg, el_range_deg=(-52.0, 52.0))
        frames = [room.scan(people) for _ in range(3)]
        pose = Pose(position_m=room.sensor_m)
        opts = with_preset(
            "qt128",
            {
                "static_sensor": static,
                "background": {"learning_s": 0.05},
                "score": {"horizontal_resolution_deg": 0.4, "vertical_resolution_deg": el_step_deg},
            },
        )
        det = GeometricDetector(GeometricConfig.model_validate(opts))
        med, p95, cpu = _time(det, frames, pose, 30)
        label = "with background model" if static else "no background model"
        print(
            f"QT128-size frame ({len(frames[0])} points), {label}: median {med:.1f} ms, p95 {p95:.1f} ms "
            f"(CPU {cpu:.1f} ms)"
        )
    kit = Path(os.environ.get("SPBTRACK_KIT_DIR", REPO.parent / "shared")) / "data" / "kitti_seq0000" / "velodyne"
    if kit.is_dir():
        bins = sorted(kit.glob("*.bin"))[:30]
        kframes = [read_bin(p) for p in bins]
        det = GeometricDetector(GeometricConfig.model_validate(with_preset("kitti")))
        med, p95, cpu = _time(det, kframes, Pose(), 30)
        print(
            f"KITTI frame ({len(kframes[0])} points, front 90 deg crop): median {med:.1f} ms, p95 {p95:.1f} ms "
            f"(CPU {cpu:.1f} ms)"
        )
    else:
        print(f"KITTI frames not found at {kit}: skipped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
