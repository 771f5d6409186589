"""The fault harness itself: a router process that can be killed and restarted on its port."""

from __future__ import annotations

from pathlib import Path

from shared.config import TransportConfig
from shared.transport import open_transport
from tests.faults.harness import RouterProc, wait_until


def test_a_router_process_can_be_killed_and_restarted_on_the_same_port(tmp_path: Path) -> None:
    r = RouterProc(tmp_path).start()
    try:
        cfg = TransportConfig(mode="client", connect=[r.endpoint], connect_timeout_ms=5000, lease_ms=1000)
        with open_transport(cfg) as t:
            sub = t.subscribe("spb/x/y", "fifo", 10)
            pub = t.publisher("spb/x/y", congestion="drop")
            pub.put(b"one")
            assert sub.recv(5.0) is not None
            r.kill()
            r.start()

            def delivered() -> bool:
                pub.put(b"two")
                return sub.recv(0.2) is not None

            wait_until(delivered, 30.0, "delivery through the restarted router")
    finally:
        r.kill()
