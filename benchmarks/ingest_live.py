"""What a live sensor costs the ingest: N QT128 sensors sending UDP at real time, per wake interval.

The capacity benchmark replays recordings inside the ingest process; a deployed box receives them from the network
instead. Here a separate sender process (its CPU is not counted: on a real site the sensors send) replays the first
``--seconds`` of N distinct capacity recordings at the recorded rate, each to its own UDP port on loopback, and one
ingest service in this process receives them (``UdpSource`` sensors, an in-memory transport with one subscriber
per sensor, so the figure is the receive, decode and publish path without the Zenoh hop). For each of
``--wake-ms`` (the service's ``wake_interval_ms``; 0 = read as soon as a datagram is there, as before that option
existed), alternately for ``--rounds`` rounds, it prints the CPU of the receiving threads per frame published (from
/proc, user + system), their context switches per frame, and the datagrams lost (UDP sequence gaps: a receiver that
sleeps too long overflows its socket buffer).

    PYTHONPATH=$PWD .venv/bin/python benchmarks/ingest_live.py [--sensors 4] [--seconds 10] [--wake-ms 0,2,10]

The recordings are those of ``benchmarks/capacity.py`` (run it once to generate them).
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ingest_stages import _load, _thread_stats, head_of_capture, sensor_pcaps  # noqa: E402

SENDER = """
import socket, sys, time
from services.ingestor.replay_clock import ReplayClock
from services.ingestor.sources import first_record_ns, replay_pcap_merged, PcapReplay
ports = [int(p) for p in sys.argv[1].split(",")]
files = sys.argv[2:]
clock = ReplayClock(1.0)
for f in files:
    clock.add_recording(first_record_ns(f))
replays = [PcapReplay(f, clock=clock) for f in files]
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
for k, burst, error in replay_pcap_merged(replays, wake_interval_s=0.0005):
    if error is not None:
        raise error
    if burst is not None:
        for payload in burst.payloads:
            sock.sendto(payload, ("127.0.0.1", ports[k]))
"""


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def measure(pcaps: list[Path], wake_ms: float) -> dict[str, float]:
    """One ingest service receiving every file of ``pcaps`` over UDP from a sender process: the receiving threads'
    CPU and context switches per frame published, frames and datagrams lost."""
    from services.ingestor.service import IngestService, IngestServiceConfig
    from shared.config import MetricsConfig, SensorConfig, SiteConfig, UdpSource
    from shared.transport_memory import MemoryBus, MemoryTransport

    ports = [_free_udp_port() for _ in pcaps]
    sensors = [SensorConfig(id=f"qt{k}", model="qt128", clock="host",
                            source=UdpSource(bind_host="127.0.0.1", port=port, source_ip="127.0.0.1"))
               for k, port in enumerate(ports)]  # fmt: skip
    site = SiteConfig(site="bench", sensors=sensors)
    scfg = IngestServiceConfig(metrics=MetricsConfig(enabled=False), instance="bench", wake_interval_ms=wake_ms)
    bus = MemoryBus()
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    with MemoryTransport(bus) as sub_t, MemoryTransport(bus) as pub_t:
        subs = [sub_t.subscribe(f"spb/bench/{s.id}/points", "ring", 4) for s in sensors]
        service = IngestService(scfg, site, pub_t)
        service.start()
        time.sleep(0.5)  # sockets bound
        base: dict[int, tuple[float, int]] = {}
        for t in service._threads:
            if t.native_id is not None and (c := _thread_stats(t.native_id)) is not None:
                base[t.native_id] = c
        frames0 = sum(st.frames for st in service.states.values())
        sender = subprocess.Popen([sys.executable, "-c", SENDER, ",".join(map(str, ports)), *map(str, pcaps)], env=env)
        sender.wait()
        time.sleep(1.0)  # the last frames flush (idle_flush_s 0.5 s)
        cpu = switches = 0.0
        for t in service._threads:
            if t.native_id in base and (c := _thread_stats(t.native_id)) is not None:
                cpu += c[0] - base[t.native_id][0]
                switches += c[1] - base[t.native_id][1]
        frames = sum(st.frames for st in service.states.values()) - frames0
        lost = sum(st.ingestor.counters.lost_packets for st in service.states.values() if st.ingestor is not None)
        service.ctx.stop.set()
        service.join()
        service.close()
        for sub in subs:
            sub.close()
    if sender.returncode != 0:
        raise SystemExit(f"the sender failed (exit {sender.returncode})")
    n = max(frames, 1)
    return {"cpu_ms": cpu * 1e3 / n, "switches": switches / n, "frames": float(frames), "lost": float(lost)}


def main(argv: list[str] | None = None) -> int:
    """Print the figures."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sensors", type=int, default=4, help="sensors sending at once")
    p.add_argument("--seconds", type=float, default=10.0, help="use the first seconds of each recording")
    p.add_argument("--wake-ms", default="0,2,10", help="wake intervals to compare, ms, comma-separated")
    p.add_argument("--rounds", type=int, default=2, help="alternating rounds")
    args = p.parse_args(argv)
    wakes = [float(x) for x in args.wake_ms.split(",")]
    with tempfile.TemporaryDirectory(prefix="spbtrack-live-") as tmp:
        heads = []
        for k, src in enumerate(sensor_pcaps(args.sensors)):
            head = Path(tmp) / f"head{k}.pcap"
            head_of_capture(src, args.seconds, head)
            heads.append(head)
        runs: dict[float, list[dict[str, float]]] = {w: [] for w in wakes}
        loads = [_load()]
        for _ in range(args.rounds):
            for w in wakes:
                runs[w].append(measure(heads, w))
            loads.append(_load())
    print(f"{args.sensors} sensors x {args.seconds:g} s over UDP at real time into one ingest process; receiving "
          f"threads, per frame published; {args.rounds} alternating rounds")  # fmt: skip
    print(f"  load average before and after each round: {' | '.join(loads)}")
    for key in ("cpu_ms", "switches", "frames", "lost"):
        print(f"  {key}:")
        for w in wakes:
            vals = [r[key] for r in runs[w]]
            each = " ".join(f"{v:.2f}" for v in vals)
            print(f"    wake {w:4g} ms  median {statistics.median(vals):8.2f}   runs {each}")
        if key in ("cpu_ms", "switches"):
            for w in wakes[1:]:
                ratios = [o[key] / max(b[key], 1e-9) for b, o in zip(runs[wakes[0]], runs[w], strict=True)]
                print(f"    wake {w:g} / wake {wakes[0]:g} per round: {' '.join(f'{x:.2f}' for x in ratios)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
