"""The detector worker on the in-memory transport: frames in, DetectionFrames out, bad input counted, skips."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from detector_scene import Person, Room

from services.detector.service import DetectorService, DetectorServiceConfig
from shared import keys
from shared.codec import decode, encode
from shared.config import SiteConfig
from shared.messages import DetectionFrame, PointFrame
from shared.transport_memory import MemoryBus, MemoryTransport

SITE = "unit"


def _site(tmp: Path) -> SiteConfig:
    return SiteConfig.model_validate(
        {
            "site": SITE,
            "sensors": [
                {
                    "id": sid,
                    "model": "qt128",
                    "source": {"kind": "kitti", "path": str(tmp)},
                    "pose": {"position_m": [0.0, 0.0, 2.6]},
                }
                for sid in ("a", "b")
            ],
        }
    )


def _frame(sensor: str, seq: int, points: np.ndarray, times: np.ndarray | None = None) -> bytes:
    now = time.time_ns()
    return encode(
        PointFrame(
            site=SITE,
            sensor=sensor,
            seq=seq,
            stamp_ns=now,
            received_ns=now,
            model="qt128",
            points=points,
            time_offset_ns=times,
        )
    )


def test_worker_detects_owned_sensors_counts_bad_frames_and_skips(tmp_path: Path) -> None:
    bus = MemoryBus()
    cfg = DetectorServiceConfig(
        instance="solo",
        metrics={"enabled": False},
        background_dir=tmp_path / "bg",
    )
    with MemoryTransport(bus) as worker_t, MemoryTransport(bus) as io:
        service = DetectorService(cfg, _site(tmp_path), worker_t).start()
        try:
            service.step()
            assert service.owned == {"a", "b"}  # the only worker owns every sensor
            out = io.subscribe(keys.all_sensors_key(SITE, "detections"), "fifo", 100)
            pub_a = io.publisher(keys.points_key(SITE, "a"))
            points = Room(az_step_deg=2.0, el_step_deg=2.0).scan([Person(2.0, 1.0)])
            pub_a.put(_frame("a", 7, points))
            assert service.step() == 1
            det = decode(out.recv(1.0).payload, DetectionFrame)  # type: ignore[union-attr]
            assert det.seq == 7 and det.sensor == "a" and det.detector == "geometric"
            assert det.boxes.shape[1] == 7 and det.features is not None
            assert det.time_offset_ns is None  # no point times, no box times
            # With point times (a sweep over 100 ms by azimuth), each box gets the time of its azimuth.
            az = np.arctan2(points[:, 1], points[:, 0])
            times = (((-az) % (2 * np.pi)) / (2 * np.pi) * 1e8).astype(np.uint32)
            pub_a.put(_frame("a", 8, points, times))
            assert service.step() == 1
            det = decode(out.recv(1.0).payload, DetectionFrame)  # type: ignore[union-attr]
            assert det.time_offset_ns is not None and det.time_offset_ns.shape == (len(det.boxes),)
            assert det.time_offset_ns.max() <= 1e8
            # Garbage is counted and dropped; the worker keeps going.
            pub_a.put(b"not a frame")
            service.step()
            assert service.decode_errors == 1
            # Three frames queued before one step: the ring keeps the newest, two are counted as skipped.
            for seq in (9, 10, 11):
                pub_a.put(_frame("a", seq, points))
            service.step()
            assert service.skipped == 2
            assert decode(out.recv(1.0).payload, DetectionFrame).seq == 11  # type: ignore[union-attr]
            health = service._health()
            assert health["drops"]["skipped"] == 2 and health["rates"]["owned_sensors"] == 2.0
            assert health["rates"]["frames_per_s"] > 0.0
        finally:
            service.close()


def test_a_joining_worker_takes_its_share_and_an_unknown_backend_is_refused(tmp_path: Path) -> None:
    bus = MemoryBus()
    site = _site(tmp_path)
    with MemoryTransport(bus) as ta, MemoryTransport(bus) as tb:
        a = DetectorService(DetectorServiceConfig(instance="wa", metrics={"enabled": False}), site, ta).start()
        try:
            a.step()
            assert a.owned == {"a", "b"}
            b = DetectorService(DetectorServiceConfig(instance="wb", metrics={"enabled": False}), site, tb).start()
            try:
                for _ in range(3):
                    a.step()
                    b.step()
                assert a.live_workers() == b.live_workers() == {"wa", "wb"}
                assert a.owned.isdisjoint(b.owned) and a.owned | b.owned == {"a", "b"}
            finally:
                b.close()
            a.step()
            assert a.owned == {"a", "b"}  # the leaver's sensors come back
        finally:
            a.close()
        with pytest.raises(ValueError, match=r"valid: geometric, geometric\+pointnet, pillars"):
            DetectorService(DetectorServiceConfig(instance="wc", backend="nope"), site, ta)


def test_relearn_request_restarts_the_owners_background(tmp_path: Path) -> None:
    from services.detector.service import background_path, request_relearn
    from shared.atomic import STATE_WRITER

    bus = MemoryBus()
    bg_dir = tmp_path / "bg"
    cfg = DetectorServiceConfig(
        instance="solo",
        metrics={"enabled": False},
        background_dir=bg_dir,
        relearn_check_s=0.01,
        detector={"background": {"learning_s": 0.3}},
    )
    points = Room(az_step_deg=2.0, el_step_deg=2.0).scan([])
    with MemoryTransport(bus) as worker_t, MemoryTransport(bus) as io:
        service = DetectorService(cfg, _site(tmp_path), worker_t).start()
        try:
            service.step()
            pub = io.publisher(keys.points_key(SITE, "a"))
            t0 = time.time_ns()
            for seq in range(6):
                now = t0 + seq * 100_000_000
                pub.put(
                    encode(
                        PointFrame(
                            site=SITE, sensor="a", seq=seq, stamp_ns=now, received_ns=now, model="qt128", points=points
                        )
                    )
                )
                service.step()
            det = service._detectors["a"].detector
            assert det.background is not None and det.background.learned  # type: ignore[attr-defined]
            assert STATE_WRITER.flush(10.0)  # the state writer's thread saves it when learning ends
            assert background_path(bg_dir, SITE, "a").exists()
            range_file = bg_dir / f"{SITE}-a.range.npz"  # the range image's state beside it (none without rings)
            range_file.write_bytes(b"old")
            request_relearn(bg_dir, SITE, ["a"])
            time.sleep(0.02)
            service.step()
            assert service.relearns == 1
            assert not det.background.learned  # type: ignore[attr-defined]
            assert not background_path(bg_dir, SITE, "a").exists()
            assert not range_file.exists()
        finally:
            service.close()


def test_documented_example_config_validates(tmp_path: Path) -> None:
    import re

    import yaml

    from services.detector.geometric import GeometricConfig
    from services.detector.presets import with_preset
    from shared.config import load_config

    doc = (Path(__file__).resolve().parents[2] / "docs" / "detector.md").read_text()
    block = re.search(r"```yaml\n(.*?)```", doc, re.S)
    assert block is not None
    path = tmp_path / "detect.yaml"
    path.write_text(block.group(1))
    cfg = load_config(DetectorServiceConfig, path)
    assert cfg.backend == "geometric" and cfg.input_capacity == 1
    GeometricConfig.model_validate(with_preset("qt128", dict(cfg.detector)))  # the detector options are valid too
    assert yaml.safe_load(block.group(1))["detector"]["max_range_m"] == 30.0


def test_bad_detector_options_fail_at_start(tmp_path: Path) -> None:
    from pydantic import ValidationError

    with MemoryTransport(MemoryBus()) as t, pytest.raises(ValidationError, match="max_range_m"):
        DetectorService(
            DetectorServiceConfig(instance="x", metrics={"enabled": False}, detector={"max_range_m": -1}),
            _site(tmp_path),
            t,
        )


def _stamped(sensor: str, seq: int, points: np.ndarray, stamp_ns: int) -> bytes:
    return encode(
        PointFrame(site=SITE, sensor=sensor, seq=seq, stamp_ns=stamp_ns, received_ns=stamp_ns, model="qt128",
                   points=points)
    )  # fmt: skip


def test_a_frame_from_the_future_is_dropped_as_clock_and_degrades_health(tmp_path: Path) -> None:
    bus = MemoryBus()
    cfg = DetectorServiceConfig(instance="solo", metrics={"enabled": False}, background_dir=None)
    with MemoryTransport(bus) as worker_t, MemoryTransport(bus) as io:
        service = DetectorService(cfg, _site(tmp_path), worker_t).start()
        try:
            service.step()
            out = io.subscribe(keys.all_sensors_key(SITE, "detections"), "fifo", 100)
            pub_a = io.publisher(keys.points_key(SITE, "a"))
            points = Room(az_step_deg=2.0, el_step_deg=2.0).scan([Person(2.0, 1.0)])
            pub_a.put(_stamped("a", 1, points, time.time_ns() + 86_400 * 10**9))  # one day ahead
            service.step()
            pub_a.put(_stamped("a", 2, points, time.time_ns() - 3_600 * 10**9))  # an hour old
            service.step()
            assert out.try_recv() is None  # neither is detected
            pub_a.put(_stamped("a", 3, points, time.time_ns()))
            service.step()
            assert decode(out.recv(1.0).payload, DetectionFrame).seq == 3  # type: ignore[union-attr]
            assert service.drops["clock"] == 2
            health = service._health()
            assert health["drops"]["clock"] == 2
            assert health["status"] == "degraded" and "sensor a clock" in health["detail"]
        finally:
            service.close()


def test_a_worker_that_did_not_run_drops_its_backlog_and_waits_for_its_token(tmp_path: Path) -> None:
    bus = MemoryBus()
    cfg = DetectorServiceConfig(
        instance="solo", metrics={"enabled": False}, background_dir=None, stall_s=0.2, resume_settle_s=0.3
    )
    with MemoryTransport(bus) as worker_t, MemoryTransport(bus) as io:
        service = DetectorService(cfg, _site(tmp_path), worker_t).start()
        try:
            service.step()
            out = io.subscribe(keys.all_sensors_key(SITE, "detections"), "fifo", 100)
            pub_a = io.publisher(keys.points_key(SITE, "a"))
            points = Room(az_step_deg=2.0, el_step_deg=2.0).scan([Person(2.0, 1.0)])
            service.step()
            time.sleep(0.5)  # off the CPU (as when stopped) for longer than stall_s
            pub_a.put(_stamped("a", 1, points, time.time_ns()))
            assert service.step() == 0  # the queued frame is stale
            assert service.stalls == 1 and service.drops["stale"] == 1
            assert "resuming" in service._health()["detail"]
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline and service._resumed_at is not None:
                service.step()
                time.sleep(0.01)
            assert service._resumed_at is None  # its token is seen again (memory bus: at once), settle passed
            assert out.try_recv() is None
            pub_a.put(_stamped("a", 2, points, time.time_ns()))
            assert service.step() == 1
            assert decode(out.recv(1.0).payload, DetectionFrame).seq == 2  # type: ignore[union-attr]
        finally:
            service.close()
