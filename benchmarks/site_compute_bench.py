"""Tracker service compute per slot, in one process (no network, no scheduling of other processes in the path).

Feeds the service's own ``process_slot`` (fuse -> Tracker.step -> TrackFrame -> publish on the in-memory transport)
with 4 sensors x N people and prints per-slot wall and CPU time p50/p99/max. Complements
``site_tracker_bench.py``, whose figures include the transport and the machine's other load.

    .venv/bin/python benchmarks/site_compute_bench.py [--people 50] [--slots 600]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services.tracker.fusion import SensorFrame  # noqa: E402
from services.tracker.service import TrackerService, TrackerServiceConfig  # noqa: E402
from shared.config import MetricsConfig, SiteConfig  # noqa: E402
from shared.detections import Detections  # noqa: E402
from shared.transport_memory import MemoryBus, MemoryTransport  # noqa: E402
from tests.synthetic import Scene, SimSensor, crowd  # noqa: E402

SENSOR_XY = [(0.0, 0.0), (20.0, 0.0), (0.0, 20.0), (20.0, 20.0)]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--people", type=int, default=50)
    ap.add_argument("--slots", type=int, default=600, help="slots of 100 ms (the first 50 are warm-up)")
    args = ap.parse_args()
    sensors = [SimSensor(f"lidar{i}", xy, 16.0, 0.04, 0.05) for i, xy in enumerate(SENSOR_XY)]
    scene = Scene("bench", crowd(args.people, (1.0, 1.0, 19.0, 19.0), seed=7), sensors, seed=11)
    site = SiteConfig.model_validate(
        {
            "site": "bench",
            "sensors": [
                {
                    "id": s.id,
                    "model": "qt128",
                    "source": {"kind": "udp", "port": 2368 + i},
                    "pose": {"position_m": [s.xy[0], s.xy[1], 3.0]},
                }
                for i, s in enumerate(sensors)
            ],
        }
    )
    svc = TrackerService(
        TrackerServiceConfig(checkpoint_path=None, metrics=MetricsConfig(enabled=False)),
        site,
        MemoryTransport(MemoryBus()),
    ).start()
    wall, cpu, dets = [], [], []
    epoch = time.time_ns() // 10**8 * 10**8
    try:
        for k in range(args.slots):
            frames = []
            for s in sensors:
                boxes, scores = scene.boxes(s, k * 0.1)
                dets_k = Detections.of(boxes, scores)
                frames.append(SensorFrame(s.id, k, epoch + k * 100_000_000, time.time_ns(), dets_k))
            dets.append(sum(len(f.detections) for f in frames))
            w0, c0 = time.perf_counter(), time.process_time()
            svc.process_slot(frames)
            w1, c1 = time.perf_counter(), time.process_time()
            if k >= 50:
                wall.append((w1 - w0) * 1e3)
                cpu.append((c1 - c0) * 1e3)
        active = svc.m_tracks.labels("bench", "active")._value.get()
    finally:
        svc.close()
    w, c = np.array(wall), np.array(cpu)
    print(
        f"process_slot, 4 sensors x {args.people} people ({np.mean(dets):.0f} boxes per slot before merging), "
        f"{len(w)} slots, {active:.0f} active tracks at the end"
    )
    print(f"  wall ms: p50 {np.percentile(w, 50):.2f}  p99 {np.percentile(w, 99):.2f}  max {w.max():.2f}")
    print(f"  CPU ms:  p50 {np.percentile(c, 50):.2f}  p99 {np.percentile(c, 99):.2f}  mean {c.mean():.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
