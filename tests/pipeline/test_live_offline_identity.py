"""The live services and the offline evaluation run one pipeline: a recorded scene gives identical tracks.

The scene's frames go through the offline path (``run_offline``: ingest, SensorDetector, SiteTracker in one process)
and through the live detector worker and tracker service over a real Zenoh router, in lock-step: each PointFrame is
sent once the previous one's detections were published, and the tracker's loop turns (:meth:`TrackerService.poll`)
once per DetectionFrame, so no slot is ever released for lack of time (wall-clock speed plays no part). The live
stamps are the recorded ones shifted to the present by a whole number of slots (the tracker's clock window refuses
a year-old stamp), and so are the offline path's (the fusion's time averages round with the stamps' magnitude):
every DetectionFrame is the offline detections, and every TrackFrame, track for track, field for field, the
offline one.
"""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np

from services.demo.offline import ingest_frames, track_and_count
from services.detector.service import DetectorService, DetectorServiceConfig
from services.tracker.service import TrackerService, TrackerServiceConfig
from shared import keys
from shared.codec import decode, encode
from shared.config import MetricsConfig, load_site
from shared.messages import Clock, DetectionFrame, PointFrame, TrackFrame
from shared.transport import open_transport
from tests.conftest import OfflineScene, client_config

PERIOD_NS = 100_000_000


def _wait(cond: object, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():  # type: ignore[operator]
            return True
        time.sleep(0.02)
    return False


def test_live_services_in_lock_step_publish_the_offline_tracks(offline_scene: OfflineScene, router: str) -> None:
    site = load_site(offline_scene.scene / "site.yaml")
    dets = offline_scene.result.detections
    frames = sorted(
        ((fr.stamp_ns, s.id, fr) for s in site.sensors for fr in ingest_frames(s)), key=lambda x: (x[0], x[1])
    )
    # A whole number of slots (a multiple of 256 ns too: the stamps' float rounding in the fusion is unchanged).
    shift_ns = (time.time_ns() - frames[0][0] - 5_000_000_000) // PERIOD_NS * PERIOD_NS
    shifted = {k: dataclasses.replace(d, stamps_ns=[t + shift_ns for t in d.stamps_ns]) for k, d in dets.items()}
    offline, _, _ = track_and_count(site, shifted)
    lenient = {"ahead_s": 3600.0, "behind_s": 86_400.0, "jump_s": 3600.0}
    off = MetricsConfig(enabled=False)
    with (
        open_transport(client_config(router)) as t_det,
        open_transport(client_config(router)) as t_trk,
        open_transport(client_config(router)) as t_test,
    ):
        detector = DetectorService(
            DetectorServiceConfig(instance="w1", background_dir=None, metrics=off, clock=lenient), site, t_det
        )
        tracker = TrackerService(
            TrackerServiceConfig(
                checkpoint_path=None,
                metrics=off,
                reorder_window_ms=1000.0,
                sensor_timeout_s=600.0,
                idle_step_s=60.0,
                max_queue_age_s=60.0,
                max_lag_s=60.0,
                clock=lenient,
            ),
            site,
            t_trk,
        )
        tracks_sub = t_test.subscribe(keys.tracks_key(site.site), "fifo", 10_000)
        dets_sub = t_test.subscribe(keys.all_sensors_key(site.site, "detections"), "fifo", 10_000)
        pubs = {s.id: t_test.publisher(keys.points_key(site.site, s.id)) for s in site.sensors}
        tracker.start()
        thread = threading.Thread(target=detector.run, daemon=True)
        thread.start()
        live: list[TrackFrame] = []
        try:
            assert _wait(lambda: detector.owned == {s.id for s in site.sensors}, 20.0), detector.owned
            assert _wait(lambda: all(p.has_subscribers() for p in pubs.values()), 20.0)
            model = {s.id: s.model for s in site.sensors}
            for stamp, sensor, fr in frames:
                msg = PointFrame(
                    site=site.site,
                    sensor=sensor,
                    seq=fr.seq,
                    stamp_ns=stamp + shift_ns,
                    received_ns=time.time_ns(),
                    replay=True,
                    clock=Clock.SENSOR,
                    model=model[sensor],
                    points=fr.points,
                    time_offset_ns=fr.time_offset_ns,
                )
                pubs[sensor].put(encode(msg))
                got = dets_sub.recv(60.0)  # lock-step: the next frame once this one is detected
                assert got is not None, f"no detections for {sensor} frame {fr.seq}"
                det = decode(got.payload, DetectionFrame)
                assert (det.sensor, det.seq) == (sensor, fr.seq)
                i = dets[sensor].stamps_ns.index(stamp)
                assert np.array_equal(det.boxes, dets[sensor].boxes[i]), f"{sensor} frame {fr.seq}: other boxes"
                assert np.array_equal(det.scores, dets[sensor].scores[i])
                before = tracker.frames_in
                tracker.poll(10.0)  # one loop turn on this frame (waits for it to arrive)
                assert tracker.frames_in > before, f"the tracker did not receive {sensor} frame {fr.seq}"

            def collect() -> bool:
                tracker.poll(0.1)  # the last slot goes once its reorder window is over
                live.extend(decode(s.payload, TrackFrame) for s in tracks_sub.drain())
                return len(live) >= len(offline)

            assert _wait(collect, 30.0), f"{len(live)} live TrackFrames, {len(offline)} offline"
        finally:
            detector.ctx.stop.set()
            thread.join(timeout=10.0)
            detector.close()
            tracker.close()
    # (The recording's first slot holds three short frames per sensor: the stragglers are late on both paths.)
    assert detector.drops == {} and tracker.drops.get("late", 0) <= 4, (tracker.drops, detector.drops)
    assert len(offline) > 50 and sum(len(tf.tracks) for tf in offline) > 100  # a real scene, not an empty one
    for a, b in zip(offline, live[: len(offline)], strict=True):
        assert (b.stamp_ns, b.seq) == (a.stamp_ns, a.seq)
        assert b.tracks == a.tracks, f"TrackFrame {a.seq} differs"
