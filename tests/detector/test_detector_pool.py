"""Three detector worker processes over a real router share six sensors and take over a killed worker's."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import yaml
from detector_scene import Person, Room

from services.detector.ownership import owned_by
from shared import keys
from shared.codec import decode, encode
from shared.config import TransportConfig
from shared.messages import DetectionFrame, PointFrame
from shared.transport import open_transport

REPO = Path(__file__).resolve().parents[2]
SITE = "pooltest"
SENSORS = [f"s{i}" for i in range(6)]
WORKERS = ["w0", "w1", "w2"]
RATE_HZ = 10.0
WARMUP_S = 2.0  # first frames: imports and first detections may be slow; the ring skips frames meanwhile
KILL_AT_S = 5.0


def _site_yaml(tmp: Path) -> Path:
    sensors = [
        {
            "id": s,
            "model": "qt128",
            "source": {"kind": "kitti", "path": str(tmp)},
            "pose": {"position_m": [0.0, 0.0, 2.6], "rotation_deg": [0.0, 0.0, 0.0]},
        }
        for s in SENSORS
    ]
    path = tmp / "site.yaml"
    path.write_text(yaml.safe_dump({"site": SITE, "sensors": sensors}))
    return path


def _frame(points: np.ndarray, sensor: str, seq: int) -> bytes:
    now = time.time_ns()
    return encode(
        PointFrame(site=SITE, sensor=sensor, seq=seq, stamp_ns=now, received_ns=now, model="qt128", points=points)
    )


@pytest.mark.integration
def test_pool_shares_sensors_and_takes_over_a_killed_worker(router: str, tmp_path: Path) -> None:
    site = _site_yaml(tmp_path)
    room = Room(az_step_deg=2.0, el_step_deg=2.0)
    points = room.scan([Person(2.0, 1.0)])
    assert 2000 <= len(points) <= 8000  # a few thousand points per frame
    env = {
        **os.environ,
        "SPB_DETECT__METRICS__ENABLED": "false",
        "SPB_DETECT__BACKGROUND_DIR": str(tmp_path / "bg"),
        "SPB_DETECT__TRANSPORT__LEASE_MS": "1000",
        "SPB_DETECT__LOG__LEVEL": "WARNING",
    }
    procs = {
        w: subprocess.Popen(
            [
                sys.executable,
                "-m",
                "services.detector",
                "detect",
                "--site",
                str(site),
                "--connect",
                router,
                "--instance",
                w,
            ],
            cwd=REPO,
            env=env,
        )
        for w in WORKERS
    }
    cfg = TransportConfig(mode="client", connect=[router], connect_timeout_ms=5000, lease_ms=1000)
    try:
        with open_transport(cfg) as t:
            watch = t.liveliness_watch(keys.liveliness_pattern(SITE, "detector"))
            deadline = time.monotonic() + 30.0
            while len(watch.alive()) < 3 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert len(watch.alive()) == 3, f"workers did not come up: {watch.alive()}"
            time.sleep(1.0)  # let every worker see the others and subscribe
            sub = t.subscribe(keys.all_sensors_key(SITE, "detections"), "fifo", 10_000)
            pubs = {s: t.publisher(keys.points_key(SITE, s), "block") for s in SENSORS}
            victim = max(WORKERS, key=lambda w: len(owned_by(w, SENSORS, WORKERS)))
            moved = owned_by(victim, SENSORS, WORKERS)
            assert moved
            sent_at: dict[tuple[str, int], float] = {}
            kill_time = 0.0
            seq = 0
            t_start = time.monotonic()
            while time.monotonic() - t_start < KILL_AT_S + 5.0:
                tick = t_start + seq / RATE_HZ
                time.sleep(max(0.0, tick - time.monotonic()))
                if kill_time == 0.0 and time.monotonic() - t_start >= KILL_AT_S:
                    procs[victim].send_signal(signal.SIGKILL)
                    kill_time = time.monotonic()
                for s in SENSORS:
                    pubs[s].put(_frame(points, s, seq))
                    sent_at[(s, seq)] = time.monotonic()
                seq += 1
            time.sleep(1.0)
            got: dict[tuple[str, int], int] = defaultdict(int)
            first_seen: dict[tuple[str, int], float] = {}
            for sample in sub.drain():
                d = decode(sample.payload, DetectionFrame)
                got[(d.sensor, d.seq)] += 1
                first_seen.setdefault((d.sensor, d.seq), time.monotonic())
                assert d.boxes.shape[1] == 7 and d.features is not None
            sub.close()
            watch.close()
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs.values():
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
    # No frame is detected by two workers.
    dupes = {k: n for k, n in got.items() if n > 1}
    assert not dupes, f"frames detected twice: {sorted(dupes)[:10]}"
    kill_seq = int((kill_time - t_start) * RATE_HZ)
    lost_in_handover = {}
    for s in SENSORS:
        after = [q for q in range(kill_seq, seq) if (s, q) in got]
        assert after, f"sensor {s} got no detections after the kill"
        lost = [q for q in range(kill_seq, after[0])]
        lost_in_handover[s] = len(lost)
        if s in moved:
            # Taken over within 3 s of the kill (10 Hz: at most 30 frames lost).
            assert (after[0] - kill_seq) / RATE_HZ <= 3.0
    # Steady state before the kill: few frames skipped (a busy machine makes the ring skip some; they are counted
    # by the workers, not lost in a handover).
    before = [(s, q) for s in SENSORS for q in range(int(WARMUP_S * RATE_HZ), kill_seq - 2)]
    missing_before = [k for k in before if k not in got]
    print(
        f"\nhandover: moved sensors {sorted(moved)}, frames lost per sensor {lost_in_handover}; "
        f"skipped before the kill {len(missing_before)} of {len(before)}"
    )
    assert len(missing_before) <= len(before) * 0.2, f"lost before the kill: {missing_before[:10]}"
    assert sum(lost_in_handover[s] for s in moved) <= 30 * len(moved)
    assert all(lost_in_handover[s] <= 10 for s in SENSORS if s not in moved)
