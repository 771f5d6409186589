"""MQTT bridge round trip: an Occupancy published on Zenoh -> seen by an MQTT client, against the broker alone.

Runs a Zenoh router and the bridge in this process, Debian's mosquitto as its own process on a free loopback port,
and one MQTT client. Each sample publishes an Occupancy with a new count on Zenoh and waits for the client to
receive it on ``spbtrack/<site>/zones/<zone>/occupancy``; the baseline publishes straight to the broker with a
second MQTT client (the broker's own round trip). Prints p50 / p99 / max of both and their ratio.

    .venv/bin/python benchmarks/mqtt_latency.py --samples 300
"""

from __future__ import annotations

import argparse
import shutil
import socket
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import paho.mqtt.client as mqtt

from services.mqtt.bridge import BrokerConfig, CountsApiConfig, MqttBridge, MqttBridgeConfig
from shared import keys
from shared.codec import encode
from shared.config import MetricsConfig, SiteConfig, TransportConfig
from shared.messages import Occupancy
from shared.transport import open_router, open_transport, router_locators

SITE = SiteConfig.model_validate(
    {"site": "bench", "zones": [{"id": "hall", "polygon": [[0.0, 0.0], [5.0, 0.0], [5.0, 5.0], [0.0, 5.0]]}]}
)
TOPIC = "spbtrack/bench/zones/hall/occupancy"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_broker(folder: Path) -> tuple[subprocess.Popen[bytes], int]:
    exe = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
    port = free_port()
    conf = folder / "mosquitto.conf"
    conf.write_text(f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\nuser root\n")
    proc = subprocess.Popen([exe, "-c", str(conf)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    for _ in range(200):
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return proc, port
        except OSError:
            time.sleep(0.05)
    raise RuntimeError("mosquitto did not start")


class Receiver:
    """An MQTT client that notes the arrival time of each payload it waits for."""

    def __init__(self, port: int, topic: str) -> None:
        self.arrived: dict[bytes, int] = {}
        self.cond = threading.Condition()
        self.client = mqtt.Client(callback_api_version=mqtt.CallbackAPIVersion.VERSION2)
        self.client.on_connect = lambda c, u, f, rc, p: c.subscribe(topic, 1)
        self.client.on_message = self._on_message
        self.client.connect("127.0.0.1", port)
        self.client.loop_start()

    def _on_message(self, client: mqtt.Client, userdata: object, msg: mqtt.MQTTMessage) -> None:
        with self.cond:
            self.arrived[bytes(msg.payload)] = time.perf_counter_ns()
            self.cond.notify_all()

    def wait_for(self, pred: object, timeout_s: float = 5.0) -> int | None:
        deadline = time.monotonic() + timeout_s
        with self.cond:
            while True:
                for payload, t in self.arrived.items():
                    if callable(pred) and pred(payload):
                        del self.arrived[payload]
                        return t
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self.cond.wait(left)


def summary(name: str, ms: list[float]) -> str:
    a = np.asarray(ms)
    p50, p99 = np.percentile(a, 50), np.percentile(a, 99)
    return f"{name:<28} n={len(a):4d}  p50 {p50:6.2f} ms  p99 {p99:6.2f} ms  max {a.max():6.2f} ms"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=300)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp, open_router(["tcp/127.0.0.1:0"]) as router:
        broker, port = start_broker(Path(tmp))
        endpoint = router_locators(router)[0]
        tcfg = TransportConfig(mode="client", connect=[endpoint], connect_timeout_ms=5000, lease_ms=1000)
        try:
            with open_transport(tcfg) as bt, open_transport(tcfg) as pt:
                cfg = MqttBridgeConfig(
                    transport=tcfg,
                    metrics=MetricsConfig(enabled=False),
                    broker=BrokerConfig(port=port),
                    counts=CountsApiConfig(url=None),
                    discovery=False,
                )
                bridge = MqttBridge(cfg, SITE, bt)
                runner = threading.Thread(target=bridge.run, daemon=True)
                runner.start()
                rx = Receiver(port, TOPIC)
                pub = pt.publisher(keys.occupancy_key("bench", "hall"), congestion="drop")
                time.sleep(1.0)
                bridged: list[float] = []
                for i in range(1, args.samples + 1):
                    t0 = time.perf_counter_ns()
                    pub.put(encode(Occupancy(site="bench", stamp_ns=time.time_ns(), zone="hall", count=i)))
                    t1 = rx.wait_for(lambda p, i=i: p.startswith(f'{{"count":{i},'.encode()))
                    if t1 is not None:
                        bridged.append((t1 - t0) / 1e6)
                    time.sleep(0.02)
                bridge.ctx.stop.set()
                runner.join(timeout=5)
                bridge.close()
                base_rx = Receiver(port, "bench/direct")
                direct = mqtt.Client(callback_api_version=mqtt.CallbackAPIVersion.VERSION2)
                direct.connect("127.0.0.1", port)
                direct.loop_start()
                time.sleep(0.5)
                baseline: list[float] = []
                for i in range(1, args.samples + 1):
                    payload = f"direct-{i}".encode()
                    t0 = time.perf_counter_ns()
                    direct.publish("bench/direct", payload, qos=1)
                    t1 = base_rx.wait_for(lambda p, payload=payload: p == payload)
                    if t1 is not None:
                        baseline.append((t1 - t0) / 1e6)
                    time.sleep(0.02)
                direct.loop_stop()
                print(summary("zenoh -> bridge -> client", bridged))
                print(summary("broker alone (baseline)", baseline))
                print(
                    f"ratio p50 {np.percentile(bridged, 50) / np.percentile(baseline, 50):.2f}x, "
                    f"lost {args.samples - len(bridged)} bridged / {args.samples - len(baseline)} baseline"
                )
        finally:
            broker.kill()
            broker.wait()


if __name__ == "__main__":
    main()
