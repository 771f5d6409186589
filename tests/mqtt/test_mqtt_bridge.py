"""The MQTT bridge end to end: a real router, a real counting process, the bridge as a real process, a real
mosquitto broker and a real MQTT client; broker restart, unclean exit, bad input, credentials and TLS."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import paho.mqtt.client as mqtt
import pytest

from services.mqtt.topics import MqttLayout
from shared import keys
from shared.codec import encode
from shared.config import SiteConfig
from shared.messages import Event, EventKind, Occupancy, Track, TrackFrame, TrackState
from shared.transport import Transport, open_transport
from tests.conftest import REPO_ROOT, client_config
from tests.faults.harness import Proc, free_port, transport_doc, wait_until, write_yaml
from tests.mqtt.broker import Mosquitto

pytestmark = pytest.mark.integration

SITE_DOC: dict[str, Any] = {
    "site": "hq",
    "timezone": "UTC",
    "lines": [{"id": "middle", "a": [5.0, -3.0], "b": [5.0, 3.0]}],
    "zones": [{"id": "east", "polygon": [[6.0, -3.0], [12.0, -3.0], [12.0, 3.0], [6.0, 3.0]], "limit": 5}],
}


class Listener:
    """A real MQTT client subscribed to everything; keeps the last message (and its retain flag) per topic."""

    def __init__(self, port: int, **tls: Any) -> None:
        self.messages: dict[str, tuple[bytes, bool]] = {}
        self.history: list[tuple[str, bytes]] = []
        self.lock = threading.Lock()
        self.client = mqtt.Client(callback_api_version=mqtt.CallbackAPIVersion.VERSION2, client_id="")
        if tls:
            self.client.tls_set(**tls)
        self.client.on_message = self._on_message
        self.client.on_connect = lambda c, u, f, rc, p: c.subscribe([("spbtrack/#", 1), ("homeassistant/#", 1)])
        self.client.connect("127.0.0.1", port)
        self.client.loop_start()

    def _on_message(self, client: mqtt.Client, userdata: Any, msg: mqtt.MQTTMessage) -> None:
        with self.lock:
            self.messages[msg.topic] = (bytes(msg.payload), bool(msg.retain))
            self.history.append((msg.topic, bytes(msg.payload)))

    def get(self, topic: str) -> bytes | None:
        with self.lock:
            m = self.messages.get(topic)
        return None if m is None else m[0]

    def json(self, topic: str) -> Any:
        raw = self.get(topic)
        return None if raw is None else json.loads(raw)

    def close(self) -> None:
        self.client.loop_stop()
        self.client.disconnect()


def track_frame(stamp_ns: int, seq: int, x: float) -> bytes:
    t = Track(
        id=7,
        state=TrackState.ACTIVE,
        box=(x, 0.0, 0.85, 0.5, 0.5, 1.7, 0.0),
        velocity_mps=(1.0, 0.0),
        acceleration_mps2=(0.0, 0.0),
        score=0.9,
        age_s=1.0,
        hits=10,
        since_update_s=0.0,
    )
    return encode(TrackFrame(site="hq", stamp_ns=stamp_ns, seq=seq, tracks=[t]))


@pytest.fixture
def site_file(tmp_path: Path) -> Path:
    return write_yaml(tmp_path / "site.yaml", SITE_DOC)


def start_counting(tmp_path: Path, router: str, site_file: Path, api_port: int) -> Proc:
    cfg = {
        "transport": transport_doc(router),
        "metrics": {"port": 0},
        "log": {"level": "INFO", "format": "json"},
        "api": {"port": api_port},
    }
    write_yaml(tmp_path / "counting.yaml", cfg)
    return Proc("counting", ["count", "--site", str(site_file), "--config", str(tmp_path / "counting.yaml")], tmp_path)


def start_bridge(tmp_path: Path, router: str, site_file: Path, broker_port: int, **extra: Any) -> Proc:
    cfg: dict[str, Any] = {
        "transport": transport_doc(router),
        "metrics": {"port": 0},
        "log": {"level": "INFO", "format": "json"},
        "broker": {"host": "127.0.0.1", "port": broker_port, "reconnect_min_s": 0.5, "reconnect_max_s": 1.0},
        **extra,
    }
    write_yaml(tmp_path / "mqtt.yaml", cfg)
    return Proc("mqtt", ["mqtt", "--site", str(site_file), "--config", str(tmp_path / "mqtt.yaml")], tmp_path)


@pytest.fixture
def zenoh(router: str) -> Iterator[Transport]:
    with open_transport(client_config(router)) as t:
        yield t


def walk_across(t: Transport, frames: int = 40) -> None:
    """One person walks +x across the line at x = 5 into the zone east (x >= 6), at 10 Hz, stamped now."""
    pub = t.publisher(keys.tracks_key("hq"), congestion="drop")
    for i in range(frames):
        pub.put(track_frame(time.time_ns(), i + 1, 2.0 + 6.0 * i / (frames - 1)))
        time.sleep(0.1)
    for i in range(10):  # stays at x = 8
        pub.put(track_frame(time.time_ns(), frames + i + 1, 8.0))
        time.sleep(0.1)


def test_counts_occupancy_events_and_discovery_reach_mqtt_and_survive_a_broker_restart(
    tmp_path: Path, router: str, zenoh: Transport, broker: Mosquitto, site_file: Path
) -> None:
    layout = MqttLayout(SiteConfig.model_validate(SITE_DOC))
    api_port = free_port()
    counting = start_counting(tmp_path, router, site_file, api_port).start()
    # The bridge reads the line totals from the counting API.
    bridge = start_bridge(
        tmp_path, router, site_file, broker.port, counts={"url": f"http://127.0.0.1:{api_port}", "poll_s": 1.0}
    ).start()
    listener = Listener(broker.port)
    try:
        wait_until(lambda: listener.get(layout.status_topic) == b"online", 30, "the bridge online")
        topics = [p.topic for p in layout.discovery()]
        wait_until(lambda: all(listener.get(t) is not None for t in topics), 10, "every discovery config")
        disc = json.loads(listener.get("homeassistant/sensor/spbtrack_hq_middle_in/config") or b"{}")
        assert disc["state_topic"] == "spbtrack/hq/lines/middle/counts"
        assert disc["availability_topic"] == "spbtrack/hq/status"
        assert disc["state_class"] == "total_increasing"

        walk_across(zenoh)
        occ = wait_until(
            lambda: (o := listener.json(layout.occupancy_topic("east"))) and o["count"] == 1 and o,
            20,
            "occupancy 1 in east",
        )
        assert occ["track_ids"] == [7] and occ["limit"] == 5
        counts = wait_until(
            lambda: (c := listener.json(layout.line_topic("middle"))) and c["out"] + c["in"] == 1 and c,
            20,
            "one crossing of middle",
        )
        assert counts == {"in": 0, "out": 1, "period": counts["period"]}
        ev = wait_until(lambda: listener.json(layout.event_topic("line_cross")), 10, "the line_cross event")
        assert ev["line"] == "middle" and ev["direction"] == "out" and ev["track_id"] == 7
        assert listener.messages[layout.line_topic("middle")][1] is False  # live delivery, not a retained replay

        # The broker restarts without persistence: every retained message is gone; the bridge reconnects and
        # publishes the current state again, so a client connecting afterwards gets it at once.
        listener.close()
        broker.kill()
        broker.start()
        late = Listener(broker.port)
        try:
            wait_until(lambda: late.get(layout.status_topic) == b"online", 30, "the bridge back online")
            wait_until(lambda: late.json(layout.line_topic("middle")) == counts, 15, "line totals after restart")
            wait_until(
                lambda: (o := late.json(layout.occupancy_topic("east"))) and o["count"] == 1, 15, "occupancy after"
            )
            assert late.get("homeassistant/sensor/spbtrack_hq_east_occupancy/config") is not None
            assert bridge.metric("spb_mqtt_connects_total") >= 2
        finally:
            late.close()
    finally:
        bridge.stop()
        counting.stop()


def test_bad_messages_are_counted_and_an_unclean_exit_leaves_the_will(
    tmp_path: Path, router: str, zenoh: Transport, broker: Mosquitto, site_file: Path
) -> None:
    layout = MqttLayout(SiteConfig.model_validate(SITE_DOC))
    bridge = start_bridge(tmp_path, router, site_file, broker.port, counts={"url": None}).start()
    listener = Listener(broker.port)
    try:
        wait_until(lambda: listener.get(layout.status_topic) == b"online", 30, "the bridge online")
        occ_pub = zenoh.publisher(keys.occupancy_key("hq", "east"), congestion="drop")
        ev_pub = zenoh.publisher(keys.event_key("hq", EventKind.ZONE_ENTER), congestion="drop")
        occ_pub.put(b"\x93garbage")
        occ_pub.put(encode(Occupancy(site="other", stamp_ns=time.time_ns(), zone="east", count=3)))
        occ_pub.put(encode(Occupancy(site="hq", stamp_ns=time.time_ns(), zone="east", count=2, track_ids=[1, 2])))
        ev_pub.put(
            encode(Event(site="hq", stamp_ns=time.time_ns(), kind=EventKind.ZONE_ENTER, zone="east", track_id=2))
        )
        wait_until(lambda: (o := listener.json(layout.occupancy_topic("east"))) and o["count"] == 2, 15, "good data")
        wait_until(lambda: listener.json(layout.event_topic("zone_enter")), 10, "the zone_enter event")
        wait_until(lambda: bridge.metric("spb_mqtt_dropped_total", reason="decode") == 1, 10, "decode drop counted")
        assert bridge.metric("spb_mqtt_dropped_total", reason="site") == 1
        bridge.kill()  # SIGKILL: the broker publishes the will
        wait_until(lambda: listener.get(layout.status_topic) == b"offline", 30, "the will 'offline'")
    finally:
        listener.close()
        bridge.stop()


def test_credentials_and_tls_are_used(tmp_path: Path, router: str, zenoh: Transport, site_file: Path) -> None:
    from tests.mqtt.broker import MOSQUITTO

    if MOSQUITTO is None:
        pytest.skip("mosquitto is not installed")
    certs = tmp_path / "certs"
    subprocess.run(
        [
            sys.executable,
            str(REPO_ROOT / "deploy" / "certs" / "make-certs.py"),
            "--site",
            "hq",
            "--out",
            str(certs),
            "--router-ip",
            "127.0.0.1",
            "--router-dns",
            "localhost",
        ],
        check=True,
        capture_output=True,
    )
    passwd = tmp_path / "passwd"
    passwd.write_text("")
    subprocess.run(["mosquitto_passwd", "-b", str(passwd), "spb", "s3cret-pw"], check=True, capture_output=True)
    b = Mosquitto(
        tmp_path / "tls-broker",
        password_file=passwd,
        tls=(certs / "ca.pem", certs / "router.pem", certs / "router-key.pem"),
    ).start()
    layout = MqttLayout(SiteConfig.model_validate(SITE_DOC))
    try:
        tls_block = {"tls": True, "ca_file": str(certs / "ca.pem")}
        wrong_dir = tmp_path / "wrong"
        wrong_dir.mkdir()
        write_yaml(
            wrong_dir / "mqtt.yaml",
            {
                "transport": transport_doc(router),
                "metrics": {"port": 0},
                "log": {"format": "json"},
                "counts": {"url": None},
                "broker": {"host": "localhost", "port": b.port, **tls_block, "username": "spb"},
            },
        )
        wrong = Proc(
            "mqtt",
            ["mqtt", "--site", str(site_file), "--config", str(wrong_dir / "mqtt.yaml")],
            wrong_dir,
            env={"SPB_MQTT__BROKER__PASSWORD": "not-the-password"},
        ).start()
        good_dir = tmp_path / "good"
        good_dir.mkdir()
        write_yaml(
            good_dir / "mqtt.yaml",
            {
                "transport": transport_doc(router),
                "metrics": {"port": 0},
                "log": {"format": "json"},
                "counts": {"url": None},
                "broker": {"host": "localhost", "port": b.port, **tls_block, "username": "spb"},
            },
        )
        good = Proc(
            "mqtt",
            ["mqtt", "--site", str(site_file), "--config", str(good_dir / "mqtt.yaml")],
            good_dir,
            env={"SPB_MQTT__BROKER__PASSWORD": "s3cret-pw"},
        ).start()
        try:
            client = mqtt.Client(callback_api_version=mqtt.CallbackAPIVersion.VERSION2)
            client.tls_set(ca_certs=str(certs / "ca.pem"))
            client.username_pw_set("spb", "s3cret-pw")
            seen: dict[str, bytes] = {}
            client.on_message = lambda c, u, m: seen.__setitem__(m.topic, bytes(m.payload))
            client.on_connect = lambda c, u, f, rc, p: c.subscribe("spbtrack/#", 1)
            client.connect("localhost", b.port)
            client.loop_start()
            try:
                wait_until(lambda: seen.get(layout.status_topic) == b"online", 30, "the TLS bridge online")
                assert good.metric("spb_mqtt_connected") == 1
                assert wrong.metric("spb_mqtt_connected") == 0
                assert "s3cret-pw" not in good.log_text() and "not-the-password" not in wrong.log_text()
            finally:
                client.loop_stop()
                client.disconnect()
        finally:
            good.stop()
            wrong.stop()
    finally:
        b.kill()


def test_a_bad_config_is_a_clear_error(tmp_path: Path, site_file: Path) -> None:
    write_yaml(tmp_path / "bad.yaml", {"broker": {"password": "x"}})
    proc = subprocess.run(
        [sys.executable, "-m", "services", "mqtt", "--site", str(site_file), "--config", str(tmp_path / "bad.yaml")],
        capture_output=True,
        text=True,
        timeout=60,
        env={"PYTHONPATH": str(REPO_ROOT), "PATH": "/usr/bin:/bin"},
    )
    assert proc.returncode == 2
    assert "password given without username" in proc.stdout + proc.stderr
    proc = subprocess.run(
        [sys.executable, "-m", "services", "mqtt", "--site", str(site_file), "--broker", "nohost"],
        capture_output=True,
        text=True,
        timeout=60,
        env={"PYTHONPATH": str(REPO_ROOT), "PATH": "/usr/bin:/bin"},
    )
    assert proc.returncode == 2 and "HOST:PORT" in proc.stdout + proc.stderr
