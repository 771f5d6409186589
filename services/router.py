"""``spbtrack router``: a Zenoh router in this process, and ``spbtrack check``: a round trip through one.

The embedded default runs its router with the Python API; production runs the standalone ``eclipse/zenoh`` router
with ``deploy/zenoh/router.json5`` (TLS, mutual TLS, access control).
"""

from __future__ import annotations

import argparse
import logging
import threading
import time

import numpy as np
from pydantic import Field

from shared import keys
from shared.codec import decode, encode
from shared.config import ConfigError, LogConfig, ServiceSettings, TransportConfig, load_config
from shared.messages import PointFrame, Track, TrackFrame, TrackState
from shared.service import install_stop_handlers, setup_logging
from shared.transport import open_router, open_transport, router_locators

log = logging.getLogger(__name__)


class RouterConfig(ServiceSettings, env_prefix="SPB_ROUTER__"):
    """Config of the in-process router."""

    listen: list[str] = Field(
        default_factory=lambda: ["tcp/127.0.0.1:7447"],
        description="Endpoints to listen on (port 0 = any free)",
    )
    connect: list[str] = Field(default_factory=list, description="Other routers to link with (other buildings)")
    log: LogConfig = Field(default_factory=LogConfig, description="Logging")


def run_router(cfg: RouterConfig, stop: threading.Event, ready: threading.Event | None = None) -> list[str]:
    """Run a router until ``stop`` is set; returns the endpoints it listened on."""
    with open_router(cfg.listen, cfg.connect) as r:
        locators = router_locators(r)
        log.info("zenoh router listening on %s", ", ".join(locators), extra={"endpoints": ",".join(locators)})
        print(f"router listening on {' '.join(locators)}", flush=True)
        if ready is not None:
            ready.set()
        stop.wait()
    return locators


def cmd_router(args: argparse.Namespace) -> int:
    """``spbtrack router``: run a router until SIGINT/SIGTERM (the parser is in ``services.router_cli``)."""
    overrides: dict[str, object] = {}
    if args.listen:
        overrides["listen"] = args.listen
    if args.connect:
        overrides["connect"] = args.connect
    try:
        cfg = load_config(RouterConfig, args.config, overrides=overrides)
    except ConfigError as exc:
        print(exc)
        return 2
    setup_logging(cfg.log, "router")
    stop = threading.Event()
    install_stop_handlers(stop)
    run_router(cfg, stop)
    return 0


def round_trip(endpoint: str | None = None, frames: int = 20, points: int = 115_000) -> dict[str, float]:
    """Send PointFrames and a TrackFrame through a router and back; returns timing figures.

    Args:
        endpoint: router to use; None starts one in this process on a free loopback port.
        frames: number of PointFrames to send.
        points: points per frame.
    """
    rng = np.random.default_rng(0)
    cloud = rng.uniform(-20, 20, size=(points, 4)).astype(np.float32)

    def run(ep: str) -> dict[str, float]:
        client = TransportConfig(mode="client", connect=[ep], connect_timeout_ms=5000)
        with open_transport(client) as a, open_transport(client) as b:
            sub = b.subscribe(keys.points_key("demo", "lidar1"), channel="fifo", capacity=frames + 1)
            tsub = b.subscribe(keys.tracks_key("demo"), channel="fifo", capacity=4)
            time.sleep(0.3)
            pub = a.publisher(keys.points_key("demo", "lidar1"), congestion="block")
            tpub = a.publisher(keys.tracks_key("demo"), congestion="block")
            latencies = []
            t0 = time.perf_counter()
            for seq in range(frames):
                now = time.time_ns()
                msg = PointFrame(
                    site="demo",
                    sensor="lidar1",
                    seq=seq,
                    stamp_ns=now,
                    received_ns=now,
                    model="qt128",
                    points=cloud,
                )
                pub.put(encode(msg))
                sample = sub.recv(timeout_s=5.0)
                if sample is None:
                    raise RuntimeError(f"frame {seq} did not come back through the router at {ep}")
                back = decode(sample.payload, PointFrame)
                if back.seq != seq or not np.array_equal(back.points, cloud):
                    raise RuntimeError(f"frame {seq} came back altered")
                latencies.append((time.time_ns() - now) / 1e6)
            elapsed = time.perf_counter() - t0
            track = Track(
                id=1,
                state=TrackState.ACTIVE,
                box=(1.0, 2.0, 0.9, 0.6, 0.5, 1.75, 0.0),
                velocity_mps=(1.2, 0.0),
                acceleration_mps2=(0.0, 0.0),
                score=0.9,
                age_s=3.0,
                hits=30,
                since_update_s=0.0,
                sensors=["lidar1"],
            )
            tpub.put(encode(TrackFrame(site="demo", stamp_ns=time.time_ns(), tracks=[track])))
            ts = tsub.recv(timeout_s=5.0)
            if ts is None or decode(ts.payload, TrackFrame).tracks != [track]:
                raise RuntimeError("the TrackFrame did not come back intact")
        lat = np.asarray(latencies)
        return {
            "frames": float(frames),
            "points_per_frame": float(points),
            "frames_per_s": frames / elapsed,
            "latency_p50_ms": float(np.percentile(lat, 50)),
            "latency_max_ms": float(lat.max()),
        }

    if endpoint is not None:
        return run(endpoint)
    with open_router(["tcp/127.0.0.1:0"]) as r:
        return run(router_locators(r)[0])


def cmd_check(args: argparse.Namespace) -> int:
    """``spbtrack check``: a round trip of messages through a router, with its figures."""
    setup_logging(LogConfig(format="text", level="WARNING"), "check")
    print("starting a Zenoh router on 127.0.0.1 and sending PointFrames and a TrackFrame through it...")
    figures = round_trip(args.endpoint, frames=args.frames)
    print(
        f"ok: {int(figures['frames'])} PointFrames of {int(figures['points_per_frame'])} points and one TrackFrame "
        f"round-tripped intact; {figures['frames_per_s']:.0f} frames/s, latency p50 "
        f"{figures['latency_p50_ms']:.1f} ms, max {figures['latency_max_ms']:.1f} ms"
    )
    return 0


def cmd_schemas(args: argparse.Namespace) -> int:
    """``spbtrack schemas``: write the JSON Schemas of the messages and configs."""
    from services.cli import SERVICE_CONFIGS
    from shared.schemas import write_schemas

    for path in write_schemas(args.out, SERVICE_CONFIGS):
        print(path)
    return 0
