"""``spbtrack ingest`` as a process, configured for TLS by its YAML file as in production, through the secure router.

A recorded QT128 capture is replayed by the real command with the ingestor's certificate; the detector's session
receives its PointFrames, health and liveliness token; the dashboard's session, not allowed raw points, gets none.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from shared import keys
from shared.codec import decode
from shared.messages import Health, PointFrame
from tests.deploy.secure_router import REPO_ROOT, SITE, Certs, Connect, wait_until

pytestmark = pytest.mark.integration

CAPTURE = REPO_ROOT / "tests" / "fixtures" / "hesai" / "qt128" / "qt128_dual_2scans.pcap"


def test_ingest_command_publishes_over_mutual_tls(
    connect: Connect, secure_router: str, pki: Certs, tmp_path: Path
) -> None:
    if not CAPTURE.is_file():
        pytest.skip(f"capture {CAPTURE} is not present")
    cert, key = pki[f"ingestor-{SITE}"]
    (tmp_path / "site.yaml").write_text(
        yaml.safe_dump(
            {
                "site": SITE,
                "sensors": [
                    {
                        "id": "lidar1",
                        "model": "qt128",
                        "source": {"kind": "pcap", "path": str(CAPTURE), "speed": 0.0, "loop": True},
                    }
                ],
            }
        )
    )
    (tmp_path / "ingest.yaml").write_text(
        yaml.safe_dump(
            {
                "site": str(tmp_path / "site.yaml"),
                "transport": {
                    "connect": [secure_router],
                    "connect_timeout_ms": 5000,
                    "tls_root_ca": str(pki["ca"][0]),
                    "tls_cert": str(cert),
                    "tls_key": str(key),
                },
                "metrics": {"enabled": False},
                "log": {"format": "json"},
            }
        )
    )
    detector, dashboard = connect("detector"), connect("dashboard")
    points = detector.subscribe(keys.all_sensors_key(SITE, "points"), capacity=10_000)
    snooped = dashboard.subscribe(keys.all_sensors_key(SITE, "points"), capacity=10_000)
    health = dashboard.subscribe(keys.all_sites_key("health"), capacity=1000)
    live = dashboard.liveliness_watch(keys.liveliness_pattern(SITE, "ingestor"))
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    with (tmp_path / "ingest.log").open("wb") as log_file:
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "ingest", "--config", str(tmp_path / "ingest.yaml")],
            cwd=tmp_path,
            env=env,
            stdout=log_file,
            stderr=subprocess.STDOUT,
        )
        try:
            assert wait_until(lambda: points.received >= 3 or proc.poll() is not None, 20.0)
            assert proc.poll() is None, (tmp_path / "ingest.log").read_text()[-3000:]
            assert wait_until(lambda: health.received > 0 and bool(live.alive()), 5.0)
        finally:
            proc.terminate()
            proc.wait(10)
    frames = [decode(s.payload, PointFrame) for s in points.drain()]
    assert frames and all(f.site == SITE and f.sensor == "lidar1" and len(f.points) > 0 for f in frames)
    assert {decode(s.payload, Health).service for s in health.drain()} == {"ingestor"}
    assert snooped.received == 0, "the dashboard received raw points"
