"""The whole pipeline in one process, deterministically: the tuning harness of ``spbtrack eval scene --offline``.

The same pure cores as the multi-process pipeline, in the same order, without Zenoh, codecs or wall-clock effects:

1. each sensor's pcap -> :class:`~services.ingestor.pipeline.Ingestor` (the ingest service's decoder and
   frame-cut options), stamped with the recorded **sensor** time (no replay shift), so a frame lines up with the
   ground truth exactly;
2. each frame -> the detector worker's own :class:`~services.detector.sensor.SensorDetector` of that sensor (the
   backend with the options it derives for the sensor's model, the sensor's site pose, box times);
3. every frame, received at its own stamp -> the tracker service's own :class:`~services.tracker.site.SiteTracker`
   (slots, fusion, :meth:`Tracker.step`, the published tracks and their life cycle);
4. each TrackFrame -> the counting core's :class:`~services.counting.core.SiteCounter`;
5. :func:`~services.demo.scene_eval.evaluate_run`.

Detections are cached per scene, backend and options as ``.npz`` files (steps 1-2 are most of the cost), so tuning
the tracker, the fusion or the counting reruns in seconds.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel

from services.counting.core import CountingOptions, SiteCounter
from services.demo.scene_eval import RunRecord, evaluate_run, format_summary
from services.detector.sensor import SensorDetector
from services.ingestor.pipeline import IngestFrame, Ingestor
from services.ingestor.service import PipelineOptions as IngestOptions
from services.ingestor.service import ingestor_config
from services.simulator.groundtruth import GroundTruth, GroundTruthError, load_ground_truth
from services.tracker.fusion import SensorFrame
from services.tracker.service import TrackerServiceConfig
from services.tracker.site import SiteTracker
from shared.config import ConfigError, PcapSource, SensorConfig, SiteConfig, load_config, load_site
from shared.detections import Detections
from shared.hesai.pcap import PcapReader
from shared.messages import Event, TrackFrame, TrackState

#: Bump when the cached detections of the same inputs would differ (a change of this module's detection step).
CACHE_VERSION = 3


@dataclass
class SensorDetections:
    """One sensor's detections over a whole recording, frame by frame.

    Attributes:
        sensor: sensor id.
        stamps_ns: (F,) scan stamps (sensor time).
        boxes: per frame, (M, 7) site-frame boxes.
        scores: per frame, (M,).
        features: per frame, (M, D) or None when the backend emits none.
        points: per frame, the number of points the detector was given.
        offsets_ns: per frame, (M,) time each box was seen minus the frame stamp, or None without point times.
    """

    sensor: str
    stamps_ns: list[int] = field(default_factory=list)
    boxes: list[npt.NDArray[np.float32]] = field(default_factory=list)
    scores: list[npt.NDArray[np.float32]] = field(default_factory=list)
    features: list[npt.NDArray[np.float32] | None] = field(default_factory=list)
    points: list[int] = field(default_factory=list)
    offsets_ns: list[npt.NDArray[np.uint32] | None] = field(default_factory=list)

    def save(self, path: Path) -> None:
        """Write to ``path`` (npz; atomically)."""
        counts = np.array([len(s) for s in self.scores], dtype=np.int64)
        arrays: dict[str, Any] = {
            "stamps_ns": np.array(self.stamps_ns, dtype=np.int64),
            "counts": counts,
            "points": np.array(self.points, dtype=np.int64),
            "boxes": np.concatenate(self.boxes) if self.boxes else np.zeros((0, 7), np.float32),
            "scores": np.concatenate(self.scores) if self.scores else np.zeros(0, np.float32),
        }
        if self.features and all(f is not None for f in self.features):
            arrays["features"] = np.concatenate([f for f in self.features if f is not None])
        if self.offsets_ns and all(o is not None for o in self.offsets_ns):
            arrays["offsets_ns"] = np.concatenate([o for o in self.offsets_ns if o is not None])
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez_compressed(tmp, **arrays)
        tmp.replace(path)

    def frame(self, i: int, box_times: bool = True) -> Detections:
        """Frame ``i``'s detections (with the per-box time offsets unless ``box_times`` is False)."""
        offsets = self.offsets_ns[i] if box_times and i < len(self.offsets_ns) else None
        return Detections(self.boxes[i], self.scores[i], self.features[i], offsets_ns=offsets)

    def append(self, stamp_ns: int, detections: Detections, points: int) -> None:
        """Add the next frame's detections (float32, as a detector emits them)."""
        self.stamps_ns.append(stamp_ns)
        self.boxes.append(np.asarray(detections.boxes, np.float32))
        self.scores.append(np.asarray(detections.scores, np.float32))
        f = detections.features
        self.features.append(None if f is None else np.asarray(f, np.float32))
        self.points.append(points)
        o = detections.offsets_ns
        self.offsets_ns.append(None if o is None else np.asarray(o, np.uint32))

    @staticmethod
    def load(path: Path, sensor: str) -> SensorDetections:
        """Read a file written by :meth:`save`."""
        with np.load(path) as z:
            counts = z["counts"]
            ends = np.cumsum(counts)
            starts = ends - counts
            boxes, scores = z["boxes"], z["scores"]
            feats = z["features"] if "features" in z.files else None
            offs = z["offsets_ns"] if "offsets_ns" in z.files else None
            out = SensorDetections(sensor, [int(s) for s in z["stamps_ns"]], points=[int(p) for p in z["points"]])
            for a, b in zip(starts.tolist(), ends.tolist(), strict=True):
                out.boxes.append(boxes[a:b])
                out.scores.append(scores[a:b])
                out.features.append(None if feats is None else feats[a:b])
                out.offsets_ns.append(None if offs is None else offs[a:b])
        return out


@dataclass
class OfflineResult:
    """What an offline run produced.

    Attributes:
        figures: :func:`~services.demo.scene_eval.evaluate_run` of the run.
        run: the run record that was scored.
        track_frames: every TrackFrame in order.
        events: every counting event in order.
        detections: per sensor, the detections fed to the fusion.
    """

    figures: dict[str, Any]
    run: RunRecord
    track_frames: list[TrackFrame]
    events: list[Event]
    detections: dict[str, SensorDetections]


def ingest_frames(sensor: SensorConfig, options: IngestOptions | None = None) -> list[IngestFrame]:
    """Every frame of a sensor's pcap through the ingest pipeline, stamped with the recorded sensor time."""
    if not isinstance(sensor.source, PcapSource):
        raise ValueError(f"sensor {sensor.id}: offline runs need a pcap source, got {sensor.source.kind}")
    cfg = ingestor_config(sensor, options or IngestOptions())
    cfg = cfg.model_copy(update={"clock": "sensor", "replay": False})
    ingestor = Ingestor(cfg)
    src = sensor.source
    frames: list[IngestFrame] = []
    for rec in PcapReader(src.path, src.udp_port, src.source_ip):
        frames.extend(ingestor.feed(rec.payload, rec.ts_ns))
    frames.extend(ingestor.flush())
    return frames


def _cache_key(sensor: SensorConfig, backend: str, opts: dict[str, Any], version: str) -> str:
    assert isinstance(sensor.source, PcapSource)
    st = Path(sensor.source.path).stat()
    body = json.dumps(
        {
            "v": CACHE_VERSION,
            "sensor": sensor.model_dump(mode="json"),
            "pcap_size": st.st_size,
            "pcap_mtime_ns": st.st_mtime_ns,
            "backend": backend,
            "version": version,
            "options": opts,
        },
        sort_keys=True,
        default=str,
    )
    return hashlib.sha256(body.encode()).hexdigest()[:16]


def detect_sensor(
    sensor: SensorConfig,
    backend: str = "geometric",
    options: dict[str, Any] | None = None,
    cache_dir: Path | None = None,
) -> SensorDetections:
    """One sensor's detections over its recording (read from ``cache_dir`` when cached there, else computed and
    cached)."""
    # The detector service's own per-sensor object, without a background file: the model is learned from the
    # recording's start, as in a fresh run.
    sd = SensorDetector(sensor, backend, options)
    try:
        path = None
        if cache_dir is not None:
            # The resolved config (defaults included) when the backend exposes it, so a changed default is a miss.
            config = getattr(sd.detector, "config", None)
            resolved = config.model_dump(mode="json") if isinstance(config, BaseModel) else sd.options
            key = _cache_key(sensor, backend, resolved, f"{sd.name}-{sd.version}")
            path = Path(cache_dir) / f"{sensor.id}-{backend}-{key}.npz"
            if path.is_file():
                return SensorDetections.load(path, sensor.id)
        out = SensorDetections(sensor.id)
        for fr in ingest_frames(sensor):
            det = sd.detect(fr.points, fr.stamp_ns, fr.time_offset_ns, fr.ring)
            out.append(fr.stamp_ns, det, int(fr.points.shape[0]))
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            out.save(path)
        return out
    finally:
        sd.close()


def run_slot(core: SiteTracker, frames: list[SensorFrame]) -> TrackFrame:
    """One slot through the site pipeline, as the tracker service runs it; the TrackFrame it would publish
    (``published_ns`` = the slot's stamp: offline there is no wall clock)."""
    step = core.step(frames)
    return core.frame(step, published_ns=step.stamp_ns)


def track_and_count(
    site: SiteConfig,
    detections: dict[str, SensorDetections],
    tracker_cfg: TrackerServiceConfig | None = None,
    counting: CountingOptions | None = None,
) -> tuple[list[TrackFrame], list[Event], list[tuple[int, dict[str, int]]]]:
    """Fuse, track and count: the tracker service's :class:`SiteTracker` with every frame on time (each
    received at its own stamp), then the counting core.

    Returns the TrackFrames, the counting events, and per TrackFrame the zone occupancy ``(stamp_ns, {zone:
    count})``.
    """
    cfg = tracker_cfg or TrackerServiceConfig()
    core = SiteTracker(site, cfg)
    counter = SiteCounter(site, counting)
    expected = set(detections)
    inputs = sorted((stamp, sensor, i) for sensor, d in detections.items() for i, stamp in enumerate(d.stamps_ns))
    track_frames: list[TrackFrame] = []
    events: list[Event] = []
    occupancy: list[tuple[int, dict[str, int]]] = []

    def run(frames: list[SensorFrame]) -> None:
        tf = run_slot(core, frames)
        track_frames.append(tf)
        events.extend(counter.process(tf))
        occupancy.append((tf.stamp_ns, {o.zone: o.count for o in counter.occupancy(tf.stamp_ns)}))

    for seq, (stamp, sensor, i) in enumerate(inputs):
        core.push(SensorFrame(sensor, seq, stamp, stamp, detections[sensor].frame(i, cfg.box_times)))
        for frames in core.pop_ready(stamp, expected):
            run(frames)
    for frames in core.pop_ready(2**62, expected):
        run(frames)
    return track_frames, events, occupancy


def to_run(
    gt: GroundTruth, track_frames: list[TrackFrame], events: list[Event], occupancy: list[tuple[int, dict[str, int]]]
) -> RunRecord:
    """The run record of an offline run (stamps are sensor time: no offset to remove)."""
    run = RunRecord()
    for tf in track_frames:
        fr = gt.frame_at(tf.stamp_ns)
        if fr is None:
            continue
        act = [t for t in tf.tracks if t.state == TrackState.ACTIVE]
        run.tracks[fr.frame] = (
            np.array([t.id for t in act], dtype=np.int64),
            np.array([t.box for t in act], dtype=np.float64).reshape(-1, 7),
            np.array([t.score for t in act], dtype=np.float64),
        )
    run.crossings = [(e.line, e.direction) for e in events if e.line and e.direction]
    for stamp, counts in occupancy:
        fr = gt.frame_at(stamp)
        if fr is not None:
            for zone, n in counts.items():
                run.occupancy.setdefault(zone, {})[fr.frame] = n
    return run


def run_offline(
    scene_dir: Path | str,
    backend: str = "geometric",
    detector: dict[str, Any] | None = None,
    tracker_cfg: TrackerServiceConfig | None = None,
    counting: CountingOptions | None = None,
    cache_dir: Path | None = None,
    site: SiteConfig | None = None,
) -> OfflineResult:
    """Run the whole pipeline offline on a generated scene and score it.

    Args:
        scene_dir: a folder written by ``spbtrack simulate``.
        backend: detector backend name.
        detector: backend options (merged over the sensor model's preset, as the detector service does).
        tracker_cfg: the tracker service's config (tracker core options, rate, fusion).
        counting: counting rules.
        cache_dir: folder of cached detections (None: no cache).
        site: the site config to use instead of ``<scene_dir>/site.yaml``.
    """
    scene = Path(scene_dir)
    gt = load_ground_truth(scene)
    site = site or load_site(scene / "site.yaml")
    dets = {s.id: detect_sensor(s, backend, detector, cache_dir) for s in site.sensors}
    frames, events, occupancy = track_and_count(site, dets, tracker_cfg, counting)
    run = to_run(gt, frames, events, occupancy)
    return OfflineResult(evaluate_run(gt, run), run, frames, events, dets)


def offline_command(args: argparse.Namespace, out: TextIO = sys.stdout) -> int:
    """``spbtrack eval scene DIR --offline``: print the summary (and write ``--json``); 0, or 1/2 on errors."""
    from services.counting.service import CountingServiceConfig
    from services.detector.service import DetectorServiceConfig

    try:
        # Like the detector service: the config file (if any), then the environment (SPB_DETECT__...).
        det_cfg = load_config(DetectorServiceConfig, args.detect_config)
        backend = det_cfg.backend if args.detect_config else args.backend
        det_opts = dict(det_cfg.detector)
        track_cfg = load_config(TrackerServiceConfig, args.track_config)
        counting = load_config(CountingServiceConfig, args.count_config).counting if args.count_config else None
        t0 = time.perf_counter()
        res = run_offline(
            args.scene_dir,
            backend,
            det_opts,
            track_cfg,
            counting,
            Path(args.cache_dir) if args.cache_dir else None,
        )
    except (ConfigError, GroundTruthError) as exc:
        print(f"spbtrack eval scene: {exc}", file=sys.stderr)
        return 2
    except (OSError, ValueError) as exc:
        print(f"spbtrack eval scene: {exc}", file=sys.stderr)
        return 1
    print(format_summary(res.figures), file=out)
    print(f"offline run: {len(res.track_frames)} track frames in {time.perf_counter() - t0:.1f} s", file=out)
    if args.json:
        Path(args.json).write_text(json.dumps(res.figures, indent=2) + "\n", encoding="utf-8")
    return 0
