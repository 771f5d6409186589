"""Tracker service under load: 4 sensors x 50 people at 10 Hz over a real Zenoh router.

Runs a router in this process, the tracker service as its own process (``python -m services.tracker.cli``), and
publishes synthetic DetectionFrames of a crowd seen by four overlapping sensors in real time. Prints the tracker's
processing latency (newest input of a slot received -> its TrackFrame published) p50/p99, the input wait (the
sensors of one slot arriving apart), end-to-end latency (scan start -> published, and -> received here), per-stage
times and CPU time per published frame (from ``/proc/<pid>/stat``).

    .venv/bin/python benchmarks/site_tracker_bench.py --duration-s 30 [--phase-ms 25] [--people 50]
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from shared import keys  # noqa: E402
from shared.codec import decode, encode  # noqa: E402
from shared.config import TransportConfig  # noqa: E402
from shared.messages import DetectionFrame, Health, TrackFrame  # noqa: E402
from shared.transport import open_router, open_transport, router_locators  # noqa: E402
from tests.synthetic import Scene, SimSensor, crowd  # noqa: E402

SENSOR_XY = [(0.0, 0.0), (20.0, 0.0), (0.0, 20.0), (20.0, 20.0)]


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def scrape(port: int) -> dict[str, float]:
    """Sum and count of the per-stage histograms from the tracker's metrics endpoint."""
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
    out = {}
    for line in text.splitlines():
        if line.startswith("spb_tracker_stage_seconds_sum") or line.startswith("spb_tracker_stage_seconds_count"):
            name, value = line.rsplit(" ", 1)
            out[name] = float(value)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=30.0, help="measured run, seconds (after warm-up)")
    ap.add_argument("--warmup-s", type=float, default=5.0, help="warm-up, seconds")
    ap.add_argument("--people", type=int, default=50)
    ap.add_argument("--rate-hz", type=float, default=10.0)
    ap.add_argument("--phase-ms", type=float, default=0.0, help="scan phase step between sensors (0 = synchronised)")
    ap.add_argument("--window-ms", type=float, default=30.0, help="the tracker's reorder_window_ms")
    ap.add_argument("--delay-ms", type=float, default=100.0, help="scan start -> detections published, ms")
    args = ap.parse_args()

    period_s = 1.0 / args.rate_hz
    sensors = [
        SimSensor(f"lidar{i}", xy, range_m=16.0, noise_m=0.04, miss_rate=0.05, phase_s=i * args.phase_ms / 1e3)
        for i, xy in enumerate(SENSOR_XY)
    ]
    scene = Scene("bench", crowd(args.people, (1.0, 1.0, 19.0, 19.0), seed=7, speed_mps=1.2), sensors, seed=11)
    metrics_port = free_port()
    with tempfile.TemporaryDirectory() as tmp, open_router(["tcp/127.0.0.1:0"]) as router:
        endpoint = router_locators(router)[0]
        site = {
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
        cfg = {
            "transport": {"connect": [endpoint]},
            "metrics": {"port": metrics_port},
            "log": {"level": "WARNING"},
            "checkpoint_path": str(Path(tmp) / "ckpt.msgpack"),
            "rate_hz": args.rate_hz,
            "reorder_window_ms": args.window_ms,
        }
        (Path(tmp) / "site.yaml").write_text(yaml.safe_dump(site))
        (Path(tmp) / "track.yaml").write_text(yaml.safe_dump(cfg))
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "services.tracker.cli",
                "--site",
                str(Path(tmp) / "site.yaml"),
                "--config",
                str(Path(tmp) / "track.yaml"),
            ],
            cwd=tmp,
            env={**os.environ, "PYTHONPATH": str(REPO)},
            stdout=subprocess.DEVNULL,
        )
        try:
            with open_transport(TransportConfig(connect=[endpoint])) as t:
                tsub = t.subscribe(keys.tracks_key("bench"), "fifo", 100_000)
                hsub = t.subscribe("spb/bench/health/tracker/*", "fifo", 1000)
                pubs = {s.id: t.publisher(keys.detections_key("bench", s.id)) for s in sensors}
                deadline = time.monotonic() + 30
                while tsub.recv(0.2) is None:
                    if time.monotonic() > deadline or proc.poll() is not None:
                        raise RuntimeError("the tracker service did not come up")
                period_ns = int(period_s * 1e9)
                epoch = (time.time_ns() // period_ns + 2) * period_ns
                total_s = args.warmup_s + args.duration_s
                n_slots = int(total_s / period_s)
                cpu0 = frames0 = None
                t_meas0 = 0.0
                scrape0: dict[str, float] = {}
                received: list[tuple[int, int, int]] = []
                n_dets = 0
                for k in range(n_slots):
                    if cpu0 is None and k * period_s >= args.warmup_s:
                        tsub.drain()
                        cpu0, t_meas0 = cpu_s(proc.pid), time.monotonic()
                        frames0 = k
                        scrape0 = scrape(metrics_port)
                    # Each sensor's frame leaves when its scan (plus detection) is done.
                    for s in sensors:
                        ts = k * period_s + s.phase_s
                        send_at = epoch + int((ts + args.delay_ms / 1e3) * 1e9)
                        while time.time_ns() < send_at:
                            time.sleep(0.0005)
                        boxes, scores = scene.boxes(s, ts)
                        n_dets += len(boxes)
                        msg = DetectionFrame(
                            site="bench",
                            sensor=s.id,
                            seq=k,
                            stamp_ns=epoch + int(ts * 1e9),
                            detector="synthetic",
                            boxes=boxes,
                            scores=scores,
                            received_ns=time.time_ns(),
                            inference_ms=0.0,
                        )
                        pubs[s.id].put(encode(msg))
                    if cpu0 is not None:
                        for smp in tsub.drain():
                            f = decode(smp.payload, TrackFrame)
                            received.append((f.stamp_ns, f.published_ns, smp.received_ns))
                time.sleep(0.5)
                for smp in tsub.drain():
                    f = decode(smp.payload, TrackFrame)
                    received.append((f.stamp_ns, f.published_ns, smp.received_ns))
                cpu1, t_meas1 = cpu_s(proc.pid), time.monotonic()
                scrape1 = scrape(metrics_port)
                health = [decode(smp.payload, Health) for smp in hsub.drain()]
                last_tracks = decode(t.get(keys.snapshot_key("bench"), 3.0)[0], TrackFrame)
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(10)
    h = health[-1]
    published = len(received)
    arr = np.array(received, dtype=np.int64)
    e2e_pub = (arr[:, 1] - arr[:, 0]) / 1e6
    e2e_recv = (arr[:, 2] - arr[:, 0]) / 1e6
    active = sum(1 for tr in last_tracks.tracks if tr.state == "active")
    assert cpu0 is not None and frames0 is not None
    print(
        f"tracker service, {len(sensors)} sensors x {args.people} people at {args.rate_hz:g} Hz, "
        f"sensor phase step {args.phase_ms:g} ms, detections published {args.delay_ms:g} ms after scan start, "
        f"reorder window {args.window_ms:g} ms"
    )
    print(
        f"  measured {t_meas1 - t_meas0:.1f} s: {published} TrackFrames ({published / (t_meas1 - t_meas0):.1f} Hz), "
        f"{n_dets / n_slots / len(sensors):.1f} detections per sensor frame, {active} active tracks at the end"
    )
    print(
        f"  processing latency (newest input received -> published): p50 {h.latency_ms['processing_p50']:.2f} ms, "
        f"p99 {h.latency_ms['processing_p99']:.2f} ms  (target p99 <= 20 ms)"
    )
    print(f"  tracker step: p50 {h.latency_ms['step_p50']:.2f} ms, p99 {h.latency_ms['step_p99']:.2f} ms")
    for stage in ("decode", "fuse", "step", "publish"):
        key_sum = f'spb_tracker_stage_seconds_sum{{site="bench",stage="{stage}"}}'
        key_n = f'spb_tracker_stage_seconds_count{{site="bench",stage="{stage}"}}'
        n = scrape1.get(key_n, 0.0) - scrape0.get(key_n, 0.0)
        if n:
            print(
                f"    stage {stage:8s} mean {1e3 * (scrape1[key_sum] - scrape0.get(key_sum, 0.0)) / n:.2f} ms "
                f"over {int(n)} calls"
            )
    print(
        f"  end-to-end per input frame (its scan start -> published, tracker side): p50 "
        f"{h.latency_ms['end_to_end_p50']:.1f} ms, p99 {h.latency_ms['end_to_end_p99']:.1f} ms"
    )
    print(
        f"  end-to-end of the newest scan in a frame (-> published): p50 {np.percentile(e2e_pub, 50):.1f} ms, "
        f"p99 {np.percentile(e2e_pub, 99):.1f} ms; -> received by a subscriber: p50 "
        f"{np.percentile(e2e_recv, 50):.1f} ms, p99 {np.percentile(e2e_recv, 99):.1f} ms"
    )
    print(
        f"  CPU: {(cpu1 - cpu0) / max(published, 1) * 1e3:.2f} ms per published frame "
        f"({100 * (cpu1 - cpu0) / (t_meas1 - t_meas0):.0f} % of one core)"
    )
    print(f"  drops: {h.drops}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
