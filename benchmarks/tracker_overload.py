"""The tracker service under a flood of valid detections: does it keep publishing at its rate, close to real time?

Everything as in production: a Zenoh router process, the tracker as its own process (``spbtrack track``), a
flooding publisher process (the detectors' place) and this process as the observer (a dashboard's place). Two
readings of "2,400 detections/s" are measured:

* ``frames``: 2,400 DetectionFrames/s of a few boxes each (2 sensors x 1,200 Hz, 3 people): many frames per slot
  and sensor, so the tracker must shed (``superseded``, ``backlog``, ``queue``) and still release every slot;
* ``boxes``: 2,400 boxes/s (2 sensors x 10 Hz x 120 people of a crowd seen by both sensors): few frames, heavy slots.

Prints, per mode: TrackFrames/s received, the longest gap between two, lag (receive time minus the TrackFrame stamp)
p50/p99/max, the detections sent, the tracker's drops by reason from Prometheus and from its last health, frames
lost upstream, the health status seen, and the tracker's CPU use.

    .venv/bin/python benchmarks/tracker_overload.py --duration-s 60 [--mode frames|boxes|both] [--rate 2400]
"""

from __future__ import annotations

import argparse
import itertools
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from shared import keys  # noqa: E402
from shared.codec import decode, encode  # noqa: E402
from shared.config import TransportConfig  # noqa: E402
from shared.messages import Health, TrackFrame  # noqa: E402
from shared.transport import open_transport  # noqa: E402
from tests.faults.harness import Proc, RouterProc, transport_doc, wait_until, write_yaml  # noqa: E402
from tests.synthetic import Scene, SimSensor, Walker, crowd  # noqa: E402

SITE_DOC: dict[str, Any] = {
    "site": "hq",
    "timezone": "UTC",
    "sensors": [
        {
            "id": sid,
            "model": "qt128",
            "source": {"kind": "udp", "port": 2368 + i},
            "pose": {"position_m": [x, 0.0, 3.0], "rotation_deg": [0.0, 0.0, 0.0]},
        }
        for i, (sid, x) in enumerate((("left", 0.0), ("right", 20.0)))
    ],
}


def flood_main(endpoint: str, mode: str, rate: float, duration_s: float) -> None:
    """The flooding publisher (run in its own process): valid DetectionFrames stamped now."""
    sensors = [SimSensor("left", (0.0, 0.0), 100.0, 0.05), SimSensor("right", (20.0, 0.0), 100.0, 0.05)]
    if mode == "frames":
        walkers = [Walker(i, (1.0 + 3 * i, -5.0), (1.0 + 3 * i, 5.0), 0.05) for i in range(3)]
        frames_per_s = rate
    else:
        walkers = crowd(120, (0.0, -15.0, 20.0, 15.0), seed=1, duration_s=duration_s + 30)
        frames_per_s = 20.0
    scene = Scene("hq", walkers, sensors, seed=2)
    cfg = TransportConfig(mode="client", connect=[endpoint], connect_timeout_ms=10000, lease_ms=1000)
    with open_transport(cfg) as t:
        pubs = {s.id: t.publisher(keys.detections_key("hq", s.id), congestion="drop") for s in sensors}
        time.sleep(1.0)
        epoch = time.time_ns()
        start = time.monotonic()
        n = boxes = 0
        while time.monotonic() - start < duration_s:
            now = time.time_ns()
            for msg in scene.frames((now - epoch) / 1e9, epoch, now):
                pubs[msg.sensor].put(encode(msg.model_copy(update={"stamp_ns": now})))
                n += 1
                boxes += len(msg.boxes)
            ahead = n / frames_per_s - (time.monotonic() - start)
            if ahead > 0:
                time.sleep(ahead)
        elapsed = time.monotonic() - start
        print(f"FLOOD {n} {boxes} {elapsed:.3f}", flush=True)


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_mode(folder: Path, mode: str, rate: float, duration_s: float) -> None:
    """One measurement: router, tracker, flooder, observer."""
    router = RouterProc(folder / "router").start()
    tracker_dir = folder / "tracker"
    tracker_dir.mkdir(parents=True)
    write_yaml(tracker_dir / "site.yaml", SITE_DOC)
    write_yaml(
        tracker_dir / "tracker.yaml",
        {
            "transport": transport_doc(router.endpoint),
            "metrics": {"port": 0},
            "log": {"level": "INFO", "format": "json"},
            "checkpoint_path": str(tracker_dir / "tracker.ckpt"),
            "health_period_s": 1.0,
        },
    )
    tracker = Proc("tracker", ["track", "--site", "site.yaml", "--config", "tracker.yaml"], tracker_dir).start()
    frames: list[tuple[int, TrackFrame]] = []
    health: list[Health] = []
    stop = threading.Event()
    try:
        tracker.metrics_port(60.0)
        cfg = TransportConfig(mode="client", connect=[router.endpoint], connect_timeout_ms=10000, lease_ms=1000)
        with open_transport(cfg) as t:
            tsub = t.subscribe(keys.tracks_key("hq"), "fifo", 1_000_000)
            hsub = t.subscribe("spb/hq/health/tracker/*", "fifo", 100_000)

            def observe() -> None:
                while not stop.is_set():
                    s = tsub.recv(0.05)
                    while s is not None:
                        frames.append((s.received_ns, decode(s.payload, TrackFrame)))
                        s = tsub.try_recv()
                    health.extend(decode(h.payload, Health) for h in hsub.drain())

            th = threading.Thread(target=observe, daemon=True)
            th.start()
            wait_until(lambda: len(frames) >= 5, 60.0, "the tracker's first TrackFrames")
            cpu0 = cpu_s(tracker.pid)
            flooder = subprocess.Popen(
                [
                    sys.executable,
                    __file__,
                    "--flood",
                    router.endpoint,
                    "--mode",
                    mode,
                    "--rate",
                    str(rate),
                    "--duration-s",
                    str(duration_s),
                ],
                env={**os.environ, "PYTHONPATH": str(REPO)},
                stdout=subprocess.PIPE,
                text=True,
            )
            time.sleep(1.0)  # the flooder connects and waits a second
            t_start = time.time_ns()
            out, _ = flooder.communicate(timeout=duration_s + 120)
            t_end = time.time_ns()
            cpu1 = cpu_s(tracker.pid)
            time.sleep(2.0)
            stop.set()
            th.join(5)
            metrics = tracker.metrics()
    finally:
        tracker.stop()
        router.kill()
    sent = next((line.split() for line in out.splitlines() if line.startswith("FLOOD")), ["FLOOD", "0", "0", "1"])
    n_sent, boxes_sent, flood_s = int(sent[1]), int(sent[2]), float(sent[3])
    during = [(r, f) for r, f in frames if t_start <= r <= t_end]
    span_s = (t_end - t_start) / 1e9
    times = [t_start, *(r for r, _ in during), t_end]
    gaps = np.diff(times) / 1e9
    lags = np.array([(r - f.stamp_ns) / 1e9 for r, f in during]) if during else np.array([np.inf])
    prom = {
        dict(lbl)["reason"]: int(v)
        for (name, lbl), v in metrics.items()
        if name == "spb_tracker_dropped_inputs_total" and v > 0
    }
    lost = sum(int(v) for (name, _), v in metrics.items() if name == "spb_tracker_upstream_lost_frames_total")
    inputs = sum(int(v) for (name, _), v in metrics.items() if name == "spb_tracker_inputs_total")
    in_flood = [h for h in health if t_start <= h.stamp_ns <= t_end]
    last = in_flood[-1] if in_flood else None
    statuses = sorted({h.status.value for h in health if t_start <= h.stamp_ns <= t_end})
    print(f"== mode {mode}: {n_sent / flood_s:.0f} DetectionFrames/s, {boxes_sent / flood_s:.0f} boxes/s sent")
    print(f"   for {flood_s:.1f} s ({n_sent} frames, {boxes_sent} boxes)")
    print(f"   TrackFrames received during the flood: {len(during)} = {len(during) / span_s:.2f} Hz")
    print(f"   longest gap between TrackFrames: {gaps.max():.3f} s")
    seqs = sorted(f.seq for _, f in frames)
    missing = sum(b - a - 1 for a, b in itertools.pairwise(seqs) if b > a + 1)
    print(f"   TrackFrames published but not received here (seq gaps): {missing} of {len(seqs) + missing}")
    p50, p99 = np.percentile(lags, [50, 99])
    print(f"   lag (received - stamp): p50 {p50:.3f} s, p99 {p99:.3f} s, max {lags.max():.3f} s")
    print(f"   tracker inputs accepted {inputs}; drops (Prometheus) {prom}; upstream lost {lost}")
    final = health[-1] if health else None
    print(f"   drops (health after the flood) {final.drops if final else None}")
    print(f"   health status during the flood: {statuses}; its last detail: {last.detail if last else ''!r}")
    print(f"   tracker CPU {(cpu1 - cpu0) / span_s * 100:.0f} % of one core")


def main() -> None:
    """Parse the arguments and run the chosen measurements (or the flooder role)."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration-s", type=float, default=60.0)
    ap.add_argument("--mode", choices=["frames", "boxes", "both"], default="both")
    ap.add_argument("--rate", type=float, default=2400.0, help="DetectionFrames/s of the 'frames' mode")
    ap.add_argument("--flood", metavar="ENDPOINT", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.flood:
        flood_main(args.flood, args.mode, args.rate, args.duration_s)
        return
    modes = ["frames", "boxes"] if args.mode == "both" else [args.mode]
    for mode in modes:
        with tempfile.TemporaryDirectory(prefix="spb-overload-") as tmp:
            run_mode(Path(tmp), mode, args.rate, args.duration_s)


if __name__ == "__main__":
    main()
