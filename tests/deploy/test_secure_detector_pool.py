"""The detector pool shares a site's sensors through the secure router, and an outsider cannot join it.

Two real detector workers (each its own session with the detector certificate) find each other by liveliness
through the router's ACL and split the sensors. An ingestor session declaring a token in the detector pool (which
would make the workers hand it sensors whose frames would then never be detected) is dropped by the router.
"""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from services.detector.service import DetectorService, DetectorServiceConfig
from shared import keys
from shared.config import MetricsConfig, SiteConfig
from tests.deploy.secure_router import SITE, Connect, wait_until

pytestmark = pytest.mark.integration

SENSORS = [f"lidar{i}" for i in range(6)]


def test_workers_split_the_sensors_and_a_forged_worker_is_ignored(connect: Connect, tmp_path: Path) -> None:
    site = SiteConfig.model_validate(
        {
            "site": SITE,
            "sensors": [
                {"id": s, "model": "qt128", "source": {"kind": "udp", "port": 2368 + i}} for i, s in enumerate(SENSORS)
            ],
        }
    )
    # The forged worker joins first, so the real workers would count it from their start.
    connect("ingestor").liveliness_token(keys.liveliness_key(SITE, "detector", "forged"))
    workers = [
        DetectorService(
            DetectorServiceConfig(instance=name, background_dir=tmp_path / name, metrics=MetricsConfig(enabled=False)),
            site,
            connect("detector"),
        )
        for name in ("w1", "w2")
    ]
    threads = [threading.Thread(target=w.run, daemon=True) for w in workers]
    for th in threads:
        th.start()
    try:

        def settled() -> bool:
            owned = [w.owned for w in workers]
            return all(w.live_workers() == {"w1", "w2"} for w in workers) and sorted(owned[0] | owned[1]) == sorted(
                SENSORS
            )

        assert wait_until(settled, 10.0), [(w.live_workers(), w.owned) for w in workers]
        owned = [w.owned for w in workers]
    finally:
        for w in workers:
            w.ctx.stop.set()
        for th in threads:
            th.join(5.0)
        for w in workers:
            w.close()
    assert not owned[0] & owned[1], owned
    assert owned[0] and owned[1], owned  # six sensors over two workers: both get some
