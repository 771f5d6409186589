"""The tracker service as a real process over a real router: two overlapping sensors, restart keeps IDs and counts."""

from __future__ import annotations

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
from scipy.optimize import linear_sum_assignment

from services.counting.core import ResetSchedule
from services.counting.service import CountingService, CountingServiceConfig
from shared import keys
from shared.codec import decode, encode
from shared.config import MetricsConfig, SiteConfig
from shared.messages import Health, TrackFrame
from shared.transport import open_transport
from tests.conftest import REPO_ROOT, client_config
from tests.synthetic import Scene, SimSensor, Walker

pytestmark = [pytest.mark.integration, pytest.mark.slow]

PERIOD_S = 0.1
SITE_DOC = {
    "site": "hq",
    "timezone": "UTC",
    "sensors": [
        {
            "id": "left",
            "model": "qt128",
            "source": {"kind": "udp", "port": 2368},
            "pose": {"position_m": [0.0, 0.0, 3.0], "rotation_deg": [0.0, 0.0, 0.0]},
        },
        {
            "id": "right",
            "model": "qt128",
            "source": {"kind": "udp", "port": 2369},
            "pose": {"position_m": [10.0, 0.0, 3.0], "rotation_deg": [0.0, 0.0, 180.0]},
        },
    ],
    # A line across the middle of the overlap, a -> b along +y: walking +x is "out", -x is "in".
    "lines": [{"id": "middle", "a": [5.0, -3.0], "b": [5.0, 3.0]}],
    "zones": [{"id": "east", "polygon": [[6.0, -3.0], [12.0, -3.0], [12.0, 3.0], [6.0, 3.0]]}],
}
WALKERS = [
    Walker(1, (-1.0, -1.5), (11.0, -1.5), 1.2, 0.0),
    Walker(2, (11.0, 1.5), (-1.0, 1.5), 1.2, 0.5),
    Walker(3, (-1.0, 0.0), (11.0, 0.0), 1.2, 1.5),
    Walker(4, (4.0, 3.5), (6.0, 3.5), 0.15, 0.0),  # lingers in the overlap, outside the line's extent
]
SENSORS = [SimSensor("left", (0.0, 0.0), 6.5, 0.05, 0.0, 0.0), SimSensor("right", (10.0, 0.0), 6.5, 0.05, 0.0, 0.02)]
SCENE_S = 12.5
RESTART_AT_S = 5.0


def start_tracker(tmp: Path, endpoint: str) -> subprocess.Popen[bytes]:
    (tmp / "site.yaml").write_text(yaml.safe_dump(SITE_DOC))
    cfg = {
        "transport": {"connect": [endpoint], "connect_timeout_ms": 5000, "lease_ms": 1000},
        "metrics": {"port": 0},
        "log": {"level": "INFO", "format": "json"},
        "checkpoint_path": str(tmp / "tracker.ckpt"),
        "checkpoint_period_s": 1.0,
    }
    (tmp / "tracker.yaml").write_text(yaml.safe_dump(cfg))
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    with open(tmp / "tracker.log", "ab") as log_file:
        return subprocess.Popen(
            [
                sys.executable,
                "-m",
                "services.tracker.cli",
                "--site",
                str(tmp / "site.yaml"),
                "--config",
                str(tmp / "tracker.yaml"),
            ],
            cwd=tmp,
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=log_file,
        )


def id_switches(frames: list[TrackFrame], epoch_ns: int, scene: Scene) -> tuple[list[str], int, dict[int, list[int]]]:
    """ID switches per the usual MOT definition (a person's matched track id changes) and duplicate tracks."""
    last: dict[int, int] = {}
    switches: list[str] = []
    duplicates = 0
    ids_of: dict[int, list[int]] = {}
    for f in frames:
        truth = scene.truth((f.stamp_ns - epoch_ns) / 1e9)
        active = [t for t in f.tracks if t.state == "active"]
        if not truth or not active:
            continue
        pids = list(truth)
        gt = np.array([truth[p] for p in pids])
        tr = np.array([t.box[:2] for t in active])
        d = np.hypot(gt[:, None, 0] - tr[None, :, 0], gt[:, None, 1] - tr[None, :, 1])
        rows, cols = linear_sum_assignment(np.where(d < 0.8, d, 1e6))
        matched = set()
        for r, c in zip(rows.tolist(), cols.tolist(), strict=True):
            if d[r, c] >= 0.8:
                continue
            pid, tid = pids[r], active[c].id
            matched.add(c)
            ids_of.setdefault(pid, [])
            if not ids_of[pid] or ids_of[pid][-1] != tid:
                ids_of[pid].append(tid)
            if pid in last and last[pid] != tid:
                t_s = (f.stamp_ns - epoch_ns) / 1e9
                switches.append(f"person {pid}: {last[pid]} -> {tid} at {t_s:.2f} s near {truth[pid]}")
            last[pid] = tid
        for c in range(len(active)):
            if c not in matched and d[:, c].min() < 1.0:
                duplicates += 1
    return switches, duplicates, ids_of


@pytest.mark.parametrize("stop_signal", [signal.SIGTERM, signal.SIGKILL], ids=["sigterm", "sigkill"])
def test_two_sensors_one_identity_and_restart_keeps_ids_and_counts(
    router: str, tmp_path: Path, stop_signal: signal.Signals
) -> None:
    site = SiteConfig.model_validate(SITE_DOC)
    scene = Scene("hq", WALKERS, SENSORS, seed=3)
    frames: list[TrackFrame] = []
    health: list[Health] = []
    proc = start_tracker(tmp_path, router)
    try:
        with open_transport(client_config(router)) as t:
            tsub = t.subscribe(keys.tracks_key("hq"), "fifo", 10_000)
            hsub = t.subscribe("spb/hq/health/tracker/*", "fifo", 1000)
            counting = CountingService(
                CountingServiceConfig(
                    state_path=tmp_path / "counts.json",
                    history_path=tmp_path / "h.sqlite",
                    metrics=MetricsConfig(enabled=False),
                    reset=ResetSchedule(period="never"),  # a run across midnight must not zero the totals
                ),
                [site],
                t,
            )
            stop_count = threading.Event()
            counter_thread = threading.Thread(target=counting.run, args=(stop_count,), daemon=True)
            counter_thread.start()
            pubs = {s.id: t.publisher(keys.detections_key("hq", s.id)) for s in SENSORS}
            deadline = time.monotonic() + 20
            while tsub.recv(0.2) is None:  # the tracker publishes (idle) frames once it is up
                assert time.monotonic() < deadline and proc.poll() is None, "tracker did not come up"
            period_ns = int(PERIOD_S * 1e9)
            epoch_ns = (time.time_ns() // period_ns + 2) * period_ns
            restarted_at = None
            k = 0
            while k * PERIOD_S <= SCENE_S:
                t_s = k * PERIOD_S
                send_at = epoch_ns + int((t_s + 0.12) * 1e9)  # a scan is complete and detected ~120 ms later
                while time.time_ns() < send_at:
                    time.sleep(0.001)
                now = time.time_ns()
                for msg in scene.frames(t_s, epoch_ns, now):
                    pubs[msg.sensor].put(encode(msg))
                if restarted_at is None and t_s >= RESTART_AT_S:
                    proc.send_signal(stop_signal)
                    assert proc.wait(10) == (0 if stop_signal == signal.SIGTERM else -signal.SIGKILL)
                    proc = start_tracker(tmp_path, router)
                    restarted_at = t_s
                    # Catch the scene up with the wall clock: frames during the downtime are lost, as live.
                    k = int(((time.time_ns() - epoch_ns) / 1e9 - 0.12) / PERIOD_S)
                k += 1
            time.sleep(1.0)
            frames = [decode(s.payload, TrackFrame) for s in tsub.drain()]
            health = [decode(s.payload, Health) for s in hsub.drain()]
            snap = t.get(keys.snapshot_key("hq"), timeout_s=3.0)
            stop_count.set()
            counter_thread.join(5)
            counts = counting.counts()
            counting.close()
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            proc.wait(10)
    log_text = (tmp_path / "tracker.log").read_text()
    assert "checkpoint restored" in log_text, log_text[-2000:]
    scene_frames = [f for f in frames if f.stamp_ns >= epoch_ns]
    assert len(scene_frames) > 0.5 * SCENE_S / PERIOD_S
    switches, duplicates, ids_of = id_switches(scene_frames, epoch_ns, Scene("hq", WALKERS, SENSORS))
    assert set(ids_of) == {1, 2, 3, 4}
    gap_s = max(np.diff([f.stamp_ns for f in scene_frames])) / 1e9
    around = [
        f"{(f.stamp_ns - epoch_ns) / 1e9:.2f}: "
        + "; ".join(
            f"{t.id} {t.state} ({t.box[0]:.2f}, {t.box[1]:.2f}) v=({t.velocity_mps[0]:.2f}, "
            f"{t.velocity_mps[1]:.2f}) {t.sensors}"
            for t in f.tracks
        )
        for f in scene_frames
        if RESTART_AT_S - 0.3 <= (f.stamp_ns - epoch_ns) / 1e9 <= RESTART_AT_S + gap_s + 0.5
    ]
    assert switches == [], (
        f"ID switches: {switches}; ids {ids_of}; longest gap in the output {gap_s:.1f} s\n" + "\n".join(around)
    )
    assert duplicates <= 2, f"{duplicates} duplicate tracks"
    assert sorted(len(v) for v in ids_of.values()) == [1, 1, 1, 1]
    # Both sensors fused into one track in the overlap.
    assert any(sorted(t.sensors) == ["left", "right"] for f in scene_frames for t in f.tracks)
    # Counting across the restart: 1 and 3 walk +x (out), 2 walks -x (in); 4 passes beside the line.
    assert counts["sites"]["hq"]["lines"]["middle"] == {"in": 1, "out": 2}
    assert counts["sites"]["hq"]["zones"]["east"]["enters"] == 3  # 2 starts inside
    # Health and the snapshot queryable.
    assert health and all(h.service == "tracker" for h in health)
    ok = [h for h in health if h.status == "ok" and h.rates.get("frames_in", 0) > 0]
    assert ok and "processing_p99" in ok[-1].latency_ms
    assert snap and decode(snap[0], TrackFrame).site == "hq"
