"""Tracker service compute per slot, in one process (no network, no scheduling of other processes in the path).

Decodes each sensor's DetectionFrame (as ``handle_sample`` does) and feeds the service's own ``process_slot`` (fuse ->
Tracker.step -> TrackFrame -> publish on the in-memory transport) with K sensors x N people; prints per-slot wall and
CPU time p50/p99/mean, and the CPU of ``process_slot`` alone. Complements ``site_tracker_bench.py``,
whose figures include the transport and the machine's other load.

The default scene is the fused case the capacity target is about: 8 overlapping sensors around a 20 m x 20 m hall,
20 people, each box with a re-ID descriptor (27 values, as the geometric detector's) and the time the sensor's sweep
passed it (``time_offset_ns``), so every stage of the live path runs (fusion with box times, stage 1 with the
feature term, stage 2).

``--compare-ref DIR`` measures another checkout of the repository (e.g. ``git worktree add ../ref main``) in the same
run: the two trees alternate ``--rounds`` times, each in its own process, so that a change of the machine's load hits
both; it prints both figures, their ratio, and whether the two published TrackFrame streams are byte-identical
(sha256 over every payload, the ``published_ns`` wall-clock field zeroed).

    .venv/bin/python benchmarks/site_compute_bench.py [--sensors 8] [--people 20] [--slots 600]
        [--compare-ref DIR] [--rounds 3]
"""

from __future__ import annotations

import os

# The tracker multiplies many tiny matrices: BLAS worker threads only add contention on a shared machine.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import hashlib  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
# The tree under test: this checkout, or the one a --compare-ref run points its worker process at.
TREE = Path(os.environ.get("SPB_BENCH_TREE", str(REPO)))
sys.path.insert(0, str(TREE))

FEATURE_DIM = 27  # the geometric detector's descriptor length with its default options
PUBLISHED_FIELD = b"\xacpublished_ns"  # msgpack fixstr key of TrackFrame.published_ns


def sensor_positions(n: int, size_m: float) -> list[tuple[float, float]]:
    """``n`` sensors on a ring around the centre of a ``size_m`` square hall (and one in the middle from 5 on)."""
    c = size_m / 2
    ring = n - 1 if n >= 5 else n
    out = [
        (c + 0.4 * size_m * math.cos(2 * math.pi * i / ring), c + 0.4 * size_m * math.sin(2 * math.pi * i / ring))
        for i in range(ring)
    ]
    return out + [(c, c)] * (n - ring)


def zero_published_ns(payload: bytes) -> bytes:
    """The payload with the value of ``published_ns`` (the host clock at publication) zeroed."""
    i = payload.find(PUBLISHED_FIELD)
    if i < 0:
        return payload
    j = i + len(PUBLISHED_FIELD)
    head = payload[j]
    width = {0xCF: 8, 0xD3: 8, 0xCE: 4, 0xD2: 4, 0xCD: 2, 0xD1: 2, 0xCC: 1, 0xD0: 1}.get(head, 0)
    return payload[:j] + b"\x00" + payload[j + 1 + width :]


def measure(n_sensors: int, n_people: int, slots: int, warmup: int, seed: int) -> dict[str, Any]:
    """Run ``slots`` slots through the service of the tree under test; per-slot figures and the output hash."""
    from services.tracker.fusion import SensorFrame
    from services.tracker.service import TrackerService, TrackerServiceConfig
    from shared import keys
    from shared.codec import decode, encode
    from shared.config import MetricsConfig, SiteConfig
    from shared.messages import DetectionFrame
    from shared.transport_memory import MemoryBus, MemoryTransport
    from tests.synthetic import crowd

    size_m = 20.0
    xy = sensor_positions(n_sensors, size_m)
    walkers = crowd(n_people, (1.0, 1.0, size_m - 1.0, size_m - 1.0), seed=7)
    rng = np.random.default_rng(seed)
    looks = rng.normal(size=(n_people, FEATURE_DIM))
    looks /= np.linalg.norm(looks, axis=1, keepdims=True)
    site = SiteConfig.model_validate(
        {
            "site": "bench",
            "sensors": [
                {
                    "id": f"lidar{i}",
                    "model": "qt128",
                    "source": {"kind": "udp", "port": 2368 + i},
                    "pose": {"position_m": [p[0], p[1], 3.0]},
                }
                for i, p in enumerate(xy)
            ],
        }
    )
    bus = MemoryBus()
    transport = MemoryTransport(bus)
    svc = TrackerService(
        TrackerServiceConfig(checkpoint_path=None, metrics=MetricsConfig(enabled=False)), site, transport
    ).start()
    sub = transport.subscribe(keys.tracks_key("bench"), "fifo", 100_000)
    digest = hashlib.sha256()
    wall, cpu, slot_cpu, dets = [], [], [], []
    period_ns = 100_000_000
    epoch = 1_700_000_000_000_000_000
    try:
        for k in range(slots):
            t_s = k * 0.1
            payloads = []
            for i, (sx, sy) in enumerate(xy):
                rows, feats, offs = [], [], []
                for w in walkers:
                    p = w.position(t_s)
                    if p is None or math.hypot(p[0] - sx, p[1] - sy) > 16.0 or rng.random() < 0.05:
                        continue
                    nx, ny = rng.normal(0.0, 0.04, 2)
                    rows.append([p[0] + nx, p[1] + ny, 0.85, 0.5, 0.6, 1.7, w.heading_rad()])
                    feats.append(looks[w.pid] + rng.normal(0.0, 0.1, FEATURE_DIM))
                    # A spinning sensor passes a person at its azimuth: up to one rotation after the stamp.
                    az = math.atan2(p[1] - sy, p[0] - sx) % (2 * math.pi)
                    offs.append(int(az / (2 * math.pi) * period_ns))
                m = len(rows)
                msg = DetectionFrame(
                    site="bench",
                    sensor=f"lidar{i}",
                    seq=k,
                    stamp_ns=epoch + k * period_ns,
                    detector="synthetic",
                    boxes=np.array(rows, dtype=np.float32).reshape(m, 7),
                    scores=np.clip(rng.normal(0.85, 0.05, m), 0.3, 1.0).astype(np.float32),
                    features=np.array(feats, dtype=np.float32).reshape(m, FEATURE_DIM),
                    time_offset_ns=np.array(offs, dtype=np.uint32),
                    received_ns=epoch + k * period_ns,
                    inference_ms=0.0,
                )
                payloads.append(encode(msg))
            # Measured: what the service does per slot, the decode of each sensor's frame (handle_sample) included.
            w0, c0 = time.perf_counter(), time.process_time()
            frames = []
            for payload in payloads:
                msg = decode(payload, DetectionFrame)
                frames.append(SensorFrame(msg.sensor, msg.seq, msg.stamp_ns, msg.received_ns, msg.detections(True)))
            c_decoded = time.process_time()
            dets.append(sum(len(f.detections) for f in frames))
            svc.process_slot(frames)
            w1, c1 = time.perf_counter(), time.process_time()
            if k >= warmup:
                wall.append((w1 - w0) * 1e3)
                cpu.append((c1 - c0) * 1e3)
                slot_cpu.append((c1 - c_decoded) * 1e3)
            for smp in sub.drain():
                digest.update(zero_published_ns(bytes(smp.payload)))
        active = svc.m_tracks.labels("bench", "active")._value.get()
    finally:
        svc.close()
    return {
        "wall_ms": wall,
        "cpu_ms": cpu,
        "slot_cpu_ms": slot_cpu,
        "boxes": float(np.mean(dets)),
        "active": float(active),
        "sha256": digest.hexdigest(),
    }


def _summary(cpu: np.ndarray, wall: np.ndarray) -> str:
    return (
        f"CPU ms p50 {np.percentile(cpu, 50):.3f} p99 {np.percentile(cpu, 99):.3f} mean {cpu.mean():.3f}; "
        f"wall ms p50 {np.percentile(wall, 50):.3f} p99 {np.percentile(wall, 99):.3f}"
    )


def _run_worker(tree: Path, args: argparse.Namespace) -> dict[str, Any]:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker"]
    cmd += ["--sensors", str(args.sensors), "--people", str(args.people), "--slots", str(args.slots)]
    cmd += ["--warmup", str(args.warmup), "--seed", str(args.seed)]
    env = {**os.environ, "SPB_BENCH_TREE": str(tree), "PYTHONPATH": str(tree)}
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    result: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
    return result


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sensors", type=int, default=8)
    ap.add_argument("--people", type=int, default=20)
    ap.add_argument("--slots", type=int, default=600, help="slots of 100 ms")
    ap.add_argument("--warmup", type=int, default=50, help="first slots left out of the figures")
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--compare-ref", type=Path, default=None, help="another checkout to measure in the same run")
    ap.add_argument("--rounds", type=int, default=3, help="alternating runs per tree with --compare-ref")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        print(json.dumps(measure(args.sensors, args.people, args.slots, args.warmup, args.seed)))
        return 0
    trees = {"this tree": REPO}
    if args.compare_ref is not None:
        trees = {"reference": args.compare_ref.resolve(), "this tree": REPO}
    rounds = args.rounds if args.compare_ref is not None else 1
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in trees}
    for _ in range(rounds):
        for name, tree in trees.items():
            runs[name].append(_run_worker(tree, args))
    first = runs["this tree"][0]
    print(
        f"per slot: decode of {args.sensors} DetectionFrames + process_slot; {args.sensors} sensors x {args.people} "
        f"people ({first['boxes']:.0f} boxes per slot before merging), {args.slots - args.warmup} slots x {rounds} "
        f"round(s), {first['active']:.0f} active tracks at the end, load average {os.getloadavg()[0]:.1f}"
    )
    means: dict[str, tuple[float, float]] = {}
    for name, rs in runs.items():
        cpu = np.concatenate([r["cpu_ms"] for r in rs])
        wall = np.concatenate([r["wall_ms"] for r in rs])
        # The mean of the per-round means: each round counts once, whatever the load did within it.
        means[name] = (
            float(np.mean([np.mean(r["cpu_ms"]) for r in rs])),
            float(np.mean([np.mean(r["slot_cpu_ms"]) for r in rs])),
        )
        per_round = ", ".join(f"{np.mean(r['cpu_ms']):.3f}" for r in rs)
        print(f"  {name:9s}: {_summary(cpu, wall)}; CPU mean per round {per_round}")
        print(f"  {'':9s}  of which process_slot (fuse, track, publish): CPU mean {means[name][1]:.3f} ms")
    if args.compare_ref is not None:
        hashes = {r["sha256"] for rs in runs.values() for r in rs}
        new, ref = means["this tree"], means["reference"]
        print(
            f"  CPU per slot this tree / reference: {new[0] / ref[0]:.3f} with decode, {new[1] / ref[1]:.3f} "
            f"process_slot alone; TrackFrames byte-identical: {'yes' if len(hashes) == 1 else 'NO'} "
            f"({sorted(hashes)[0][:16]})"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
