"""Tracking-loop speed over the KITTI val frames, and crowd scaling on synthetic people.

Usage: .venv/bin/python benchmarks/tracker_speed.py [--data DIR] [--repeat N]
Prints frames/s of the tracker loop alone (detections already in memory) and ms/frame for 10, 50, 200, 500
synthetic people walking in a 60 m x 60 m hall with detection noise, misses and clutter.
"""

from __future__ import annotations

import os

# The tracker multiplies many tiny matrices: BLAS worker threads only add contention on a shared machine.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from services.tracker.core import Tracker, TrackerConfig  # noqa: E402
from services.tracker.kitti.run import default_data_dir, list_sequences, load_sequence  # noqa: E402
from shared.detections import Detections  # noqa: E402


def kitti_loop_fps(data: Path, repeat: int) -> tuple[int, float, float]:
    """Frames, best-of-``repeat`` wall seconds and CPU seconds of the tracker loop over every sequence at 10 Hz.

    CPU time is printed too because the machines are shared: wall time under load overstates the cost.
    """
    seqs = [load_sequence(data, s, 10) for s in list_sequences(data)]
    per_frame = []
    for seq in seqs:
        order = np.argsort(seq.det_frame, kind="stable")
        f = seq.det_frame[order]
        bounds = np.searchsorted(f, np.arange(seq.n_frames + 1))
        b, s = seq.det_boxes[order], seq.det_scores[order]
        per_frame.append([(b[bounds[i] : bounds[i + 1]], s[bounds[i] : bounds[i + 1]]) for i in range(seq.n_frames)])
    frames = sum(len(p) for p in per_frame)
    best = best_cpu = float("inf")
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        for frames_of_seq in per_frame:
            tr = Tracker(TrackerConfig())
            for i, (b, s) in enumerate(frames_of_seq):
                tr.step(i * 100_000_000, Detections.of(b, s))
        best = min(best, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    return frames, best, best_cpu


def crowd_ms_per_frame(n_people: int, n_frames: int = 100, seed: int = 0) -> tuple[float, float]:
    """Mean wall and CPU ms per step for ``n_people`` walking people observed at 10 Hz."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0, 60, (n_people, 2))
    vel = rng.normal(0, 0.8, (n_people, 2))
    tr = Tracker(TrackerConfig())
    times, cpu = [], []
    for k in range(n_frames):
        pos += vel * 0.1
        vel += rng.normal(0, 0.05, vel.shape)
        seen = rng.random(n_people) > 0.1
        b = np.zeros((int(seen.sum()), 7))
        b[:, :2] = pos[seen] + rng.normal(0, 0.05, (b.shape[0], 2))
        b[:, 2] = 0.9
        b[:, 3:6] = [0.6, 0.7, 1.75]
        b[:, 6] = rng.uniform(-np.pi, np.pi, b.shape[0])
        clutter = np.zeros((max(1, n_people // 20), 7))
        clutter[:, :2] = rng.uniform(0, 60, (clutter.shape[0], 2))
        clutter[:, 2:6] = [0.9, 0.6, 0.7, 1.75]
        boxes = np.concatenate([b, clutter])
        scores = np.concatenate([rng.uniform(0.5, 1.0, b.shape[0]), rng.uniform(0.3, 0.6, clutter.shape[0])])
        t0, c0 = time.perf_counter(), time.process_time()
        tr.step(k * 100_000_000, Detections.of(boxes, scores))
        if k >= 10:
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    return 1e3 * float(np.mean(times)), 1e3 * float(np.mean(cpu))


def main() -> None:
    """Print both benchmarks."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", type=Path, default=None)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    data = args.data or default_data_dir()
    if (data / "labels").is_dir():
        frames, secs, cpu = kitti_loop_fps(data, args.repeat)
        print(
            f"KITTI val tracking loop: {frames} frames in {secs:.2f} s = {frames / secs:.0f} frames/s "
            f"(CPU {cpu:.2f} s = {frames / cpu:.0f} frames/s)"
        )
    else:
        print(f"KITTI data not found under {data}: skipping the loop benchmark")
    for n in (10, 50, 200, 500):
        wall, cpu = crowd_ms_per_frame(n)
        print(f"crowd {n:4d} people: {wall:7.2f} ms/frame (CPU {cpu:6.2f} ms)")


if __name__ == "__main__":
    main()
