"""End-to-end ingest rate: pcap replay (as fast as possible, looping) -> decode -> PointFrame -> Zenoh -> subscriber.

A router runs in this process on loopback; the ingest service (one QT128 sensor replaying the real capture) and
a subscriber are clients of it, also in this process (so the figure includes encoding, the router hop and
decoding the messages on the receiving side, all sharing this machine's cores). Prints the packet rate carried end
to end as a multiple of the QT128's real time (9,000 packets/s dual return = 10 turns/s). The capture holds two
turns, so every loop also yields two partial frames: frames/s counts them, turns/s does not.

    .venv/bin/python benchmarks/ingest_e2e.py [--seconds 5] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from pathlib import Path

from services.ingestor.service import IngestService, IngestServiceConfig
from shared import keys
from shared.codec import decode
from shared.config import MetricsConfig, PcapSource, SensorConfig, SiteConfig, TransportConfig
from shared.messages import PointFrame
from shared.transport import open_router, open_transport, router_locators

CAPTURE = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "hesai" / "qt128" / "qt128_dual_2scans.pcap"


def main(argv: list[str] | None = None) -> int:
    """Run the measurement and print the figures."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=5.0, help="measurement time")
    p.add_argument("--json", type=Path, help="write the figures here")
    args = p.parse_args(argv)
    site = SiteConfig(
        site="bench",
        sensors=[
            SensorConfig(
                id="qt",
                model="qt128",
                clock="host",
                source=PcapSource(path=CAPTURE, speed=0.0, loop=True),
            )
        ],
    )
    with open_router(["tcp/127.0.0.1:0"]) as router:
        endpoint = router_locators(router)[0]
        tcfg = TransportConfig(connect=[endpoint], connect_timeout_ms=5000)
        cfg = IngestServiceConfig(transport=tcfg, metrics=MetricsConfig(enabled=False), instance="bench")
        with open_transport(tcfg) as sub_t, open_transport(tcfg) as pub_t:
            sub = sub_t.subscribe(keys.points_key("bench", "qt"), "fifo", 64)
            time.sleep(0.3)
            service = IngestService(cfg, site, pub_t)
            frames = points = 0
            latency_ms: list[float] = []
            threading.Thread(target=service.run, daemon=True).start()
            while sub.recv(5.0) is None:
                pass  # wait for the first frame, then measure
            st = service.states["qt"]
            assert st.ingestor is not None
            packets0 = st.ingestor.counters.packets
            t0 = time.monotonic()
            while time.monotonic() - t0 < args.seconds:
                sample = sub.recv(1.0)
                if sample is None:
                    continue
                msg = decode(sample.payload, PointFrame)
                frames += 1
                points += msg.points.shape[0]
                latency_ms.append((time.time_ns() - msg.received_ns) / 1e6)
            elapsed = time.monotonic() - t0
            packets = st.ingestor.counters.packets - packets0
            service.close()
    latency_ms.sort()
    res = {
        "frames_per_s": frames / elapsed,
        "packets_per_s": packets / elapsed,
        "turns_per_s": packets / elapsed / 900.0,
        "x_real_time_packets": packets / elapsed / 9000.0,
        "points_per_frame": points / max(frames, 1),
        "publish_to_receive_ms_p50": latency_ms[len(latency_ms) // 2] if latency_ms else float("nan"),
        "publish_to_receive_ms_p99": latency_ms[int(len(latency_ms) * 0.99)] if latency_ms else float("nan"),
    }
    print(
        f"pcap -> PointFrame -> Zenoh -> subscriber: {res['packets_per_s']:.0f} packets/s = "
        f"{res['x_real_time_packets']:.1f}x real time ({res['turns_per_s']:.1f} turns/s; {res['frames_per_s']:.1f} "
        f"frames/s incl. partial ones, {res['points_per_frame']:.0f} points/frame), "
        f"frame complete -> received p50 {res['publish_to_receive_ms_p50']:.1f} ms, "
        f"p99 {res['publish_to_receive_ms_p99']:.1f} ms"
    )
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
