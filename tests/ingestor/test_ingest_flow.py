"""Flow control over a real Zenoh router: replayed frames go out only as fast as their detections come back."""

from __future__ import annotations

import heapq
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from services.ingestor.flow import FlowControlOptions
from services.ingestor.service import IngestService, IngestServiceConfig
from shared import keys
from shared.codec import decode, encode
from shared.config import MetricsConfig, load_site
from shared.hesai.pcap import PcapWriter, read_udp_payloads
from shared.messages import DetectionFrame, Health, PointFrame
from shared.transport import Publisher, Transport, open_transport
from tests.conftest import client_config

pytestmark = pytest.mark.integration

QT128 = Path(__file__).resolve().parents[1] / "fixtures" / "hesai" / "qt128" / "qt128_dual_2scans.pcap"
REPO = Path(__file__).resolve().parents[2]


def _site(tmp_path: Path, sensors: tuple[str, ...], loop: bool, speed: float = 0.0) -> Path:
    site = {
        "site": "lab",
        "sensors": [
            {
                "id": sid,
                "model": "qt128",
                "clock": "sensor",
                "source": {"kind": "pcap", "path": str(QT128), "udp_port": 2368, "speed": speed, "loop": loop},
            }
            for sid in sensors
        ],
    }
    path = tmp_path / "site.yaml"
    path.write_text(yaml.safe_dump(site))
    return path


def _detection(frame: PointFrame) -> bytes:
    return encode(
        DetectionFrame(
            site=frame.site,
            sensor=frame.sensor,
            seq=frame.seq,
            stamp_ns=frame.stamp_ns,
            detector="test-consumer",
            boxes=np.zeros((0, 7), np.float32),
            scores=np.zeros(0, np.float32),
            received_ns=time.time_ns(),
            inference_ms=1.0,
        )
    )


class SlowDetector:
    """A consumer that answers each PointFrame with a DetectionFrame after a per-sensor delay."""

    def __init__(self, transport: Transport, delays_s: dict[str, float]) -> None:
        self.sub = transport.subscribe("spb/lab/*/points", "fifo", 256)
        self.pubs: dict[str, Publisher] = {
            s: transport.publisher(keys.detections_key("lab", s), "block") for s in delays_s
        }
        self.delays_s = delays_s
        self.frames: list[PointFrame] = []
        self.answered: dict[str, int] = dict.fromkeys(delays_s, -1)  # highest detection seq published
        self.ahead: list[int] = []  # seq of each received frame minus the highest detection seq answered then
        self.spread: list[int] = []  # frames received per sensor: max - min, after each frame
        self.others_ahead: list[int] = []  # seq of each received frame minus the other sensors' answered seqs

    def run(self, until: threading.Event, n_frames: int, timeout_s: float = 30.0) -> None:
        due: list[tuple[float, int, PointFrame]] = []
        counts = dict.fromkeys(self.delays_s, 0)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and min(counts.values()) < n_frames and not until.is_set():
            now = time.monotonic()
            while due and due[0][0] <= now:
                _, _, frame = heapq.heappop(due)
                self.pubs[frame.sensor].put(_detection(frame))
                self.answered[frame.sensor] = max(self.answered[frame.sensor], frame.seq)
            sample = self.sub.recv(0.002)
            if sample is None:
                continue
            frame = decode(sample.payload, PointFrame)
            self.frames.append(frame)
            self.ahead.append(frame.seq - self.answered[frame.sensor])
            others = [a for s, a in self.answered.items() if s != frame.sensor]
            self.others_ahead.append(frame.seq - min(others) if others else 0)
            counts[frame.sensor] += 1
            self.spread.append(max(counts.values()) - min(counts.values()))
            heapq.heappush(due, (time.monotonic() + self.delays_s[frame.sensor], len(self.frames), frame))


def _service_config(router: str, **flow: object) -> IngestServiceConfig:
    return IngestServiceConfig(
        transport=client_config(router),
        metrics=MetricsConfig(enabled=False),
        instance="ing-flow",
        flow_control=FlowControlOptions(**flow),
    )


def _ingest_against(
    router: str, site: Path, config: Path, delay_s: float, n_frames: int, timeout_s: float = 30.0
) -> tuple[SlowDetector, str]:
    """`spbtrack ingest` of sensor qt-a against a :class:`SlowDetector` answering after ``delay_s``, until it has
    ``n_frames`` frames; the consumer and the ingest's stderr (the process must exit 0 on SIGTERM)."""
    with open_transport(client_config(router)) as t:
        consumer = SlowDetector(t, {"qt-a": delay_s})
        time.sleep(0.3)
        env = {**os.environ, "SPB_INGEST__METRICS__ENABLED": "false"}
        cmd = [sys.executable, "-m", "services", "ingest", "--site", str(site), "--config", str(config)]
        proc = subprocess.Popen([*cmd, "--connect", router], cwd=REPO, env=env, stderr=subprocess.PIPE)
        try:
            consumer.run(threading.Event(), n_frames=n_frames, timeout_s=timeout_s)
            proc.send_signal(signal.SIGTERM)
            code = proc.wait(timeout=15)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        err = proc.stderr.read().decode() if proc.stderr else ""
        assert code == 0, err
    return consumer, err


def test_an_ingest_process_waits_for_slow_detections(router: str, tmp_path: Path) -> None:
    """`spbtrack ingest` with flow control: every frame once, in order, never more than N ahead of detections."""
    n = 2
    config = tmp_path / "ingest.yaml"
    config.write_text(yaml.safe_dump({"flow_control": {"max_in_flight_frames": n, "timeout_s": 10.0}}))
    site = _site(tmp_path, ("qt-a",), loop=True)  # 3 frames per pass, replayed as fast as possible
    consumer, _ = _ingest_against(router, site, config, delay_s=0.03, n_frames=15)
    seqs = [f.seq for f in consumer.frames]
    assert len(seqs) >= 15
    assert seqs == list(range(len(seqs)))  # each published once, in order, none skipped
    assert max(consumer.ahead) <= n  # never more than N frames published and not yet detected
    assert max(consumer.ahead) == n  # ... and the window is used (no stricter lock-step than asked)
    stamps = [f.stamp_ns for f in consumer.frames]
    assert stamps == sorted(stamps)  # across the loops too


def test_a_real_time_replay_held_far_behind_by_flow_control_loses_nothing(router: str, tmp_path: Path) -> None:
    """At speed 1 with a detector far slower than the sensor, flow control holds the replay more than 2 s behind
    its schedule; unlike a stalled replay it skips nothing (the hold is on purpose): every frame once, in order."""
    payloads, stamps = read_udp_payloads(QT128)
    span_ns = stamps[-1] - stamps[0] + 1_000_000
    capture = tmp_path / "long.pcap"
    with PcapWriter(capture) as w:  # the fixture six times over: 1.2 s at the recorded rate
        for k in range(6):
            for payload, ts in zip(payloads, stamps, strict=True):
                w.write_udp(payload, ts + k * span_ns)
    site = {
        "site": "lab",
        "sensors": [{"id": "qt-a", "model": "qt128", "clock": "host",
                     "source": {"kind": "pcap", "path": str(capture), "udp_port": 2368, "speed": 1.0}}],
    }  # fmt: skip
    site_file = tmp_path / "site.yaml"
    site_file.write_text(yaml.safe_dump(site))
    config = tmp_path / "ingest.yaml"
    config.write_text(yaml.safe_dump({"flow_control": {"max_in_flight_frames": 1, "timeout_s": 10.0}}))
    # 0.4 s more than the scan period a frame: 3.2 s behind the recording by the eighth
    consumer, err = _ingest_against(router, site_file, config, delay_s=0.5, n_frames=9, timeout_s=40.0)
    assert [f.seq for f in consumer.frames] == list(range(len(consumer.frames))), err
    assert len(consumer.frames) >= 9
    assert "behind its schedule" not in err  # nothing skipped


def test_a_missing_detection_times_out_and_is_counted(router: str, tmp_path: Path) -> None:
    site = load_site(_site(tmp_path, ("qt-a",), loop=False))
    cfg = _service_config(router, max_in_flight_frames=1, timeout_s=0.3)
    cfg = cfg.model_copy(update={"exit_at_end": True})
    with open_transport(client_config(router)) as sub_t, open_transport(cfg.transport) as pub_t:
        frames_sub = sub_t.subscribe(keys.points_key("lab", "qt-a"), "fifo", 16)
        health_sub = sub_t.subscribe(keys.health_key("lab", "ingestor", "ing-flow"), "fifo", 64)
        time.sleep(0.3)
        service = IngestService(cfg, site, pub_t)
        t0 = time.monotonic()
        service.run()  # nobody answers: frame 1 and 2 wait 0.3 s each, then go out anyway
        elapsed = time.monotonic() - t0
        service.close()
        time.sleep(0.3)
        got = [decode(s.payload, PointFrame).seq for s in frames_sub.drain()]
        healths = [decode(s.payload, Health) for s in health_sub.drain()]
    assert got == [0, 1, 2]
    assert elapsed >= 0.55
    assert service.states["qt-a"].flow_timeouts == 2
    assert healths[-1].drops["qt-a.flow_timeouts"] == 2


def test_replayed_sensors_stay_in_step_under_flow_control(router: str, tmp_path: Path) -> None:
    """Sensor b's detector is slower: sensor a waits for it instead of running ahead in recorded time."""
    site = load_site(_site(tmp_path, ("qt-a", "qt-b"), loop=True))
    cfg = _service_config(router, max_in_flight_frames=1, timeout_s=10.0, max_lead_s=0.05)
    with open_transport(client_config(router)) as sub_t, open_transport(cfg.transport) as pub_t:
        consumer = SlowDetector(sub_t, {"qt-a": 0.0, "qt-b": 0.04})
        time.sleep(0.3)
        service = IngestService(cfg, site, pub_t)
        assert len(set(service.replay_clocks.values())) == 1  # one replay clock for both recordings
        service.start()
        try:
            consumer.run(service.ctx.stop, n_frames=10)
        finally:
            service.close()
    by_sensor = {s: [f for f in consumer.frames if f.sensor == s] for s in ("qt-a", "qt-b")}
    assert len(by_sensor["qt-b"]) >= 10
    for frames in by_sensor.values():
        assert [f.seq for f in frames] == list(range(len(frames)))
    assert max(consumer.spread) <= 2  # a never gets more than a frame or two ahead of b
    # scan k of a sensor goes out only once the other sensor's scan k - 1 is detected (the tracker's slot k - 1
    # is complete before slot k begins)
    assert max(consumer.others_ahead) <= 1
    # one shared replay clock: the same recorded scan has the same stamp on both sensors
    pairs = zip(by_sensor["qt-a"], by_sensor["qt-b"], strict=False)
    assert all(a.stamp_ns == b.stamp_ns for a, b in pairs)
    assert all(st.flow_timeouts == 0 for st in service.states.values())
