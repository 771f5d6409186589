"""The tracker service on the in-memory transport: slots out, bad and late inputs counted, checkpoint id safety."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from services.tracker.service import TrackerService, TrackerServiceConfig
from shared import keys
from shared.codec import decode, encode
from shared.config import MetricsConfig, SiteConfig
from shared.messages import DetectionFrame, TrackFrame
from shared.transport_memory import MemoryBus, MemoryTransport

SITE = SiteConfig.model_validate(
    {
        "site": "hq",
        "sensors": [
            {"id": "a", "model": "qt128", "source": {"kind": "udp", "port": 2368}},
            {"id": "b", "model": "qt128", "source": {"kind": "udp", "port": 2369}},
        ],
    }
)
PERIOD_NS = 100_000_000


def det(sensor: str, stamp_ns: int, xy: list[tuple[float, float]]) -> bytes:
    boxes = np.array([[x, y, 0.85, 0.5, 0.6, 1.7, 0.0] for x, y in xy], dtype=np.float32).reshape(-1, 7)
    return encode(
        DetectionFrame(
            site="hq",
            sensor=sensor,
            seq=0,
            stamp_ns=stamp_ns,
            detector="test",
            boxes=boxes,
            scores=np.full(len(xy), 0.9, dtype=np.float32),
            received_ns=stamp_ns,
            inference_ms=0.0,
        )
    )


def make(bus: MemoryBus, tmp_path: Path) -> TrackerService:
    cfg = TrackerServiceConfig(
        checkpoint_path=tmp_path / "ckpt", metrics=MetricsConfig(enabled=False), restore_id_gap=1000
    )
    return TrackerService(cfg, SITE, MemoryTransport(bus))


def run_slots(
    svc: TrackerService, pub_t: MemoryTransport, start_ns: int, n: int, people: list[tuple[float, float]]
) -> None:
    pubs = {s: pub_t.publisher(keys.detections_key("hq", s)) for s in ("a", "b")}
    for k in range(n):
        stamp = start_ns + k * PERIOD_NS
        for s in ("a", "b"):
            pubs[s].put(det(s, stamp + (5_000_000 if s == "b" else 0), [(x + 0.1 * k, y) for x, y in people]))
        svc.poll(0.01)


def test_slots_fuse_both_sensors_and_bad_inputs_are_counted(tmp_path: Path) -> None:
    bus = MemoryBus()
    svc = make(bus, tmp_path)
    out = MemoryTransport(bus)
    sub = out.subscribe(keys.tracks_key("hq"), "fifo", 1000)
    try:
        t0 = (time.time_ns() // PERIOD_NS) * PERIOD_NS
        run_slots(svc, out, t0, 10, [(0.0, 0.0), (3.0, 1.0)])
        frames = [decode(s.payload, TrackFrame) for s in sub.drain()]
        assert len(frames) == 10  # one TrackFrame per slot
        last = frames[-1]
        active = [t for t in last.tracks if t.state == "active"]
        assert sorted(t.id for t in active) == [1, 2]  # two sensors, two people, two tracks
        assert all(t.sensors == ["a", "b"] for t in active)
        assert svc.m_merged._value.get() == 20
        pub = out.publisher(keys.detections_key("hq", "a"))
        pub.put(b"not msgpack")
        pub.put(det("a", t0, [(0.0, 0.0)]))  # a slot long released: late
        out.publisher(keys.detections_key("hq", "zz")).put(det("zz", t0 + 20 * PERIOD_NS, [(0.0, 0.0)]))
        svc.poll(0.01)
        assert svc.drops["decode"] == 1 and svc.drops["late"] == 1 and svc.drops["unknown_sensor"] == 1
        snap = decode(out.get(keys.snapshot_key("hq"))[0], TrackFrame)
        assert snap.seq == frames[-1].seq
    finally:
        svc.close()


def test_unclean_restore_skips_ids_clean_restore_continues(tmp_path: Path) -> None:
    bus = MemoryBus()
    svc = make(bus, tmp_path)
    out = MemoryTransport(bus)
    t0 = (time.time_ns() // PERIOD_NS) * PERIOD_NS
    run_slots(svc, out, t0, 5, [(0.0, 0.0)])
    svc.checkpoint()  # a periodic checkpoint, then the process "dies"
    svc.close()

    def new_track_id(start_ns: int, people: list[tuple[float, float]]) -> tuple[int, list[int]]:
        again = make(bus, tmp_path)
        sub = out.subscribe(keys.tracks_key("hq"), "fifo", 1000)
        try:
            assert again.restored
            run_slots(again, out, start_ns, 3, people)
            frames = [decode(s.payload, TrackFrame) for s in sub.drain()]
            ids = sorted({t.id for f in frames for t in f.tracks})
            again.checkpoint(clean=True)  # an orderly stop
            return max(ids), ids
        finally:
            sub.close()
            again.close()

    newest, ids = new_track_id(t0 + 5 * PERIOD_NS, [(0.5, 0.0), (30.0, 30.0)])
    assert 1 in ids  # the person kept id 1 across the restart
    assert newest > 1000  # the newcomer's id skips past any id born after the checkpoint
    newest2, ids2 = new_track_id(t0 + 8 * PERIOD_NS, [(0.5, 0.0), (30.0, 30.0), (-20.0, 5.0)])
    assert newest in ids2 and newest2 == newest + 1  # after a clean stop ids simply continue


def test_a_damaged_checkpoint_never_leads_to_reused_ids(tmp_path: Path) -> None:
    (tmp_path / "ckpt").write_bytes(b"\x93 this is not a checkpoint")
    bus = MemoryBus()
    before_ms = time.time_ns() // 1_000_000
    svc = make(bus, tmp_path)
    out = MemoryTransport(bus)
    sub = out.subscribe(keys.tracks_key("hq"), "fifo", 1000)
    try:
        assert not svc.restored
        run_slots(svc, out, (time.time_ns() // PERIOD_NS) * PERIOD_NS, 5, [(0.0, 0.0)])
        ids = {t.id for s in sub.drain() for t in decode(s.payload, TrackFrame).tracks}
        assert ids and min(ids) >= before_ms  # past every id a previous instance could have published
    finally:
        svc.close()


def test_a_failing_step_costs_one_slot_not_the_service(tmp_path: Path) -> None:
    bus = MemoryBus()
    svc = make(bus, tmp_path)
    out = MemoryTransport(bus)
    sub = out.subscribe(keys.tracks_key("hq"), "fifo", 1000)
    real_step = svc.tracker.step
    calls = {"n": 0}

    def flaky_step(*args, **kwargs):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("injected failure")
        return real_step(*args, **kwargs)

    svc.tracker.step = flaky_step  # type: ignore[method-assign]
    try:
        t0 = (time.time_ns() // PERIOD_NS) * PERIOD_NS
        run_slots(svc, out, t0, 6, [(0.0, 0.0)])
        assert svc.drops["error"] == 2  # the slot's two frames
        assert len(sub.drain()) == 5
    finally:
        svc.close()
