"""The handlers of ``spbtrack demo`` (the whole pipeline on the embedded default) and ``spbtrack eval scene``.

What the demo does is told in :mod:`services.demo.parser`, beside the two parsers, which ``--help`` imports
without this module (numpy, the pipeline, the simulator).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from services.demo.inputs import RecordingError, log_tail
from services.demo.parser import KITTI_MIN_SCORE, KITTI_TRACKER_PRESET  # the demo's settings live by its parser
from services.demo.pipeline import Pipeline, PipelineOptions
from services.demo.scene_eval import RunRecord, evaluate_run, format_summary, tracking_metrics
from services.demo.truth import (
    KittiTruth,
    LabelError,
    LiveScore,
    SceneTruth,
    find_kitti_labels,
    live_text,
    score_frames,
    shown_people,
    summary_text,
)
from services.simulator.groundtruth import GroundTruth, GroundTruthError, load_ground_truth
from shared.atomic import build_dir_atomically
from shared.config import ConfigError, KittiSource, PcapSource, SensorConfig, SiteConfig
from shared.messages import TrackFrame, TrackState


def cache_dir() -> Path:
    """The user's cache folder for generated scenes: ``$SPBTRACK_CACHE_DIR`` or ``$XDG_CACHE_HOME/spbtrack``."""
    env = os.environ.get("SPBTRACK_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "spbtrack"


def cached_scene(scene: str, people: int, duration_s: float, seed: int, out: TextIO = sys.stdout) -> Path:
    """A generated scene from the cache, generating it first when missing (atomically: a half-written scene
    is never reused)."""
    from services.simulator.generate import GENERATOR_VERSION, SimulationOptions, generate

    name = f"{scene}-p{people}-d{duration_s:g}-s{seed}-g{GENERATOR_VERSION}"
    target = cache_dir() / "scenes" / name
    if (target / "ground_truth" / "scene.json").is_file():
        print(f"reusing the generated scene {target}", file=out, flush=True)
        return target
    print(f"generating the {scene} scene ({people} people, {duration_s:g} s) into {target} ...", file=out, flush=True)
    options = SimulationOptions(scene=scene, people=people, duration_s=duration_s, seed=seed)
    return build_dir_atomically(target, lambda tmp: generate(options, tmp))


def _single_sensor_site(sensor: SensorConfig, site: str, run_dir: Path) -> Path:
    import yaml

    cfg = SiteConfig(site=site, sensors=[sensor])
    path = run_dir / "input-site.yaml"
    path.write_text(yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False), encoding="utf-8")
    return path


def _status_line(p: Pipeline, t0: float, score: LiveScore | None = None, min_score: float = 0.0) -> str:
    rec = p.record
    tf = p.latest_tracks()
    people = 0 if tf is None else len(shown_people(tf.tracks, min_score))
    zones = ", ".join(f"{z} {o.count}" for z, o in sorted(rec.occupancy.items()))
    lines = ", ".join(
        f"{line} in {rec.in_count.get(line, 0)} out {rec.out_count.get(line, 0)}"
        for line in [x.id for x in p.site.lines]
    )
    parts = [f"t={time.monotonic() - t0:5.1f}s", f"people in view {people}"]
    if score is not None:
        score.update(rec.track_frames)
        parts.append(live_text(score.tally, score.latest, "labelled"))
    if zones:
        parts.append(f"zones: {zones}")
    if lines:
        parts.append(f"lines: {lines}")
    parts.append("lost: " + ", ".join(f"{stage} {sum(r.values())}" for stage, r in p.losses().items()))
    degraded = p.degraded()
    if degraded:
        parts.append("degraded: " + "; ".join(f"{k} ({v})" for k, v in degraded.items()))
    return " | ".join(parts)


#: Frames with published tracks below this fraction of the scene's frames make the summary warn.
MIN_TRACKED_FRACTION = 0.98


def format_losses(
    losses: dict[str, dict[str, int]], fig: dict[str, Any] | None = None, degraded: dict[str, str] | None = None
) -> str:
    """The summary's part on losses: what each stage dropped (by reason), and a warning when the accuracy
    figures are affected (any detect, track or count loss, or tracks missing from frames of the scene)."""
    lines = ["inputs dropped per stage (from each service's health):"]
    for stage, reasons in losses.items():
        total = sum(reasons.values())
        detail = ", ".join(f"{k} {v}" for k, v in sorted(reasons.items()))
        lines.append(f"  {stage:<7} {total:>6}" + (f"  ({detail})" if detail else ""))
    causes = []
    lost = {st: sum(r.values()) for st, r in losses.items() if st != "ingest" and sum(r.values()) > 0}
    if lost:
        causes.append("frames were dropped at " + ", ".join(f"{st} ({n})" for st, n in lost.items()))
    if sum(losses.get("ingest", {}).values()) > 0:
        causes.append(f"the ingest dropped {sum(losses['ingest'].values())} inputs")
    if fig is not None and fig.get("frames_total"):
        missing = fig["frames_total"] - fig["frames_evaluated"]
        if fig["frames_evaluated"] < MIN_TRACKED_FRACTION * fig["frames_total"]:
            causes.append(f"{missing} of {fig['frames_total']} frames of the scene have no published tracks")
    if degraded:
        causes.append("degraded: " + "; ".join(f"{k} ({v})" for k, v in degraded.items()))
    if causes:
        what = "the accuracy figures above are affected" if fig is not None else "the outputs are incomplete"
        lines.append(f"WARNING: {what}: " + "; ".join(causes))
    return "\n".join(lines)


class ServiceFailure(RuntimeError):
    """A service of the run stopped unexpectedly (the message has its exit code and log tail)."""


def _raise_if_failed(p: Pipeline) -> None:
    failed = p.failed()
    if not failed:
        return
    parts = []
    for name, rc in failed:
        parts.append(f"{name} exited with code {rc}; last lines of {p.log_path(name)}:\n{log_tail(p.log_path(name))}")
    raise ServiceFailure("a service stopped during the run: " + "\n".join(parts))


def run_pipeline(
    options: PipelineOptions,
    gt: GroundTruth | None,
    out: TextIO = sys.stdout,
    live: bool = True,
    drain_s: float = 2.0,
    max_wall_s: float | None = None,
    announce: bool = True,
    people: tuple[KittiTruth | SceneTruth, float] | None = None,
) -> tuple[Pipeline, dict[str, Any] | None]:
    """Run the pipeline until the replay ends; returns it and, with ground truth, the accuracy figures.

    With ``people`` (labels and the output threshold), the live line also shows the people in view scored against
    the labels (see :mod:`services.demo.truth`).

    Raises:
        RecordingError: a recording cannot be replayed (checked before any service starts).
        ServiceFailure: a service stopped during the run, or the replay produced nothing.
    """
    pipeline = Pipeline(
        options,
        gt_first_stamp_ns=None if gt is None else int(gt.meta["first_stamp_ns"]),
        gt_period_ns=0 if gt is None else gt.period_ns,
    )
    if announce:
        print(f"starting router, {', '.join(pipeline.service_names())} as separate processes ...", file=out, flush=True)
    with pipeline:
        if pipeline.dashboard_url:
            print(f"dashboard: {pipeline.dashboard_url}  (count history API: {pipeline.history_url}/api/v1)", file=out)
        print(f"router: {pipeline.endpoint}; logs and configs in {pipeline.run_dir}", file=out, flush=True)
        t0 = time.monotonic()
        last_print = 0.0
        scorer = None if people is None else LiveScore(people[0], people[1], _frame_of(pipeline, people[0]))
        min_score = 0.0 if people is None else people[1]
        while pipeline.ingest_running():
            time.sleep(0.1)
            pipeline.poll()
            _raise_if_failed(pipeline)
            now = time.monotonic()
            if live and now - last_print >= 1.0:
                print(_status_line(pipeline, t0, scorer, min_score), file=out, flush=True)
                last_print = now
            if max_wall_s is not None and now - t0 > max_wall_s:
                raise RuntimeError(f"the replay did not finish within {max_wall_s:.0f} s")
        _raise_if_failed(pipeline)
        end = time.monotonic() + drain_s
        while time.monotonic() < end:
            time.sleep(0.1)
            pipeline.poll()
            _raise_if_failed(pipeline)
        if live:
            print(_status_line(pipeline, t0, scorer, min_score), file=out, flush=True)
        if pipeline.record.detection_frames == 0:
            raise ServiceFailure(
                "the replay ended without a single detection frame: nothing was decoded from the recordings; "
                f"ingestor log ({pipeline.log_path('ingestor')}):\n{log_tail(pipeline.log_path('ingestor'))}"
            )
    figures = None
    if gt is not None:
        shift = best_alignment(pipeline, gt)
        figures = evaluate_run(gt, record_to_run(pipeline, gt, shift))
        figures["alignment_shift_periods"] = shift
    return pipeline, figures


def best_alignment(p: Pipeline, gt: GroundTruth, max_shift: int = 2) -> int:
    """Whole frame periods to add to the replay offset so that tracks line up with the ground truth.

    The offset from the detections' ``seq`` is exact up to whole frames (a recording may start with a partial
    scan, which takes a sequence number); the shift whose matches are closest (highest MOTP by centre distance,
    among shifts with nearly the most matches) is the right one.
    """
    best = (0, -1.0)
    scored = []
    for shift in range(-max_shift, max_shift + 1):
        fig = tracking_metrics(gt, record_to_run(p, gt, shift), "distance")
        scored.append((shift, fig["tp"], fig["motp"]))
    most = max(tp for _, tp, _ in scored)
    for shift, tp, motp in scored:
        if tp >= 0.9 * most and motp > best[1]:
            best = (shift, motp)
    return best[0]


def record_to_run(p: Pipeline, gt: GroundTruth, shift_periods: int = 0) -> RunRecord:
    """Align what the pipeline published with the ground-truth frames (removing the replay shift)."""
    offset = (p.replay_offset_ns() or 0) + shift_periods * gt.period_ns
    run = RunRecord()
    for tf in p.record.track_frames:
        fr = gt.frame_at(tf.stamp_ns - offset)
        if fr is None:
            continue
        k = fr.frame
        act = [t for t in tf.tracks if t.state == TrackState.ACTIVE]
        run.tracks[k] = (
            np.array([t.id for t in act], dtype=np.int64),
            np.array([t.box for t in act], dtype=np.float64).reshape(-1, 7),
            np.array([t.score for t in act], dtype=np.float64),
        )
    run.crossings = [(e.line, e.direction) for e in p.record.crossings if e.line and e.direction]
    for occ in p.record.occupancy_history:
        fr = gt.frame_at(occ.stamp_ns - offset)
        if fr is not None:
            run.occupancy.setdefault(occ.zone, {})[fr.frame] = occ.count
    return run


def _frame_of(
    p: Pipeline, truth: KittiTruth | SceneTruth, shift_periods: int = 0
) -> Callable[[TrackFrame], int | None]:
    """Which labelled frame a TrackFrame shows: a KITTI frame by the replayed frame's number (the detections'
    ``seq`` at the same stamp), a scene's frame by its scan time (the replay offset removed)."""
    if isinstance(truth, KittiTruth):
        seqs = p.record.detection_seqs
        return lambda tf: None if tf.stamp_ns not in seqs else truth.frame_of_seq(seqs[tf.stamp_ns])

    def scene_frame(tf: TrackFrame) -> int | None:
        offset = p.replay_offset_ns()
        if offset is None:
            return None
        return truth.frame_at(tf.stamp_ns - offset - shift_periods * truth.gt.period_ns)

    return scene_frame


def score_people(
    p: Pipeline, truth: KittiTruth | SceneTruth, min_score: float, shift_periods: int = 0
) -> dict[str, Any]:
    """Precision and recall of the people in view of the whole run against the labels, and the summary's text."""
    tally = score_frames(truth, p.record.track_frames, min_score, _frame_of(p, truth, shift_periods))
    what = "KITTI labels, camera field of view" if isinstance(truth, KittiTruth) else "the scene's ground truth"
    return dict(tally.as_dict(), min_score=min_score, text=summary_text(tally, what, min_score, truth.match_distance_m))


def run_demo(args: argparse.Namespace) -> int:
    """``spbtrack demo`` (the arguments of :func:`services.demo.parser.register`); returns the exit code."""
    run_dir = Path(args.run_dir).resolve() if args.run_dir else Path(tempfile.mkdtemp(prefix="spbtrack-demo-"))
    run_dir.mkdir(parents=True, exist_ok=True)
    gt: GroundTruth | None = None
    truth: KittiTruth | SceneTruth | None = None
    preset: str | None = None
    speed: float | None = 1.0
    try:
        if args.config:
            site_path = Path(args.config)
            speed = None if args.speed is None else args.speed
        elif args.pcap:
            sensor = SensorConfig(
                id="lidar1", model=args.model, source=PcapSource(path=Path(args.pcap).resolve()), clock="host"
            )
            site_path = _single_sensor_site(sensor, "replay", run_dir)
        elif args.kitti_dir:
            folder = Path(args.kitti_dir).resolve()
            if (folder / "velodyne").is_dir():
                folder = folder / "velodyne"
            sensor = SensorConfig(id="velodyne", model="kitti", source=KittiSource(path=folder, rate_hz=10.0))
            site_path = _single_sensor_site(sensor, "kitti", run_dir)
            preset = KITTI_TRACKER_PRESET
            labels = find_kitti_labels(folder)
            truth = None if labels is None else KittiTruth.load(labels, folder)
        else:
            scene_dir = cached_scene(args.scene, args.people, args.duration, args.seed)
            site_path = scene_dir / "site.yaml"
            gt = load_ground_truth(scene_dir)
            truth = SceneTruth(gt)
        min_score = args.min_score if args.min_score is not None else (KITTI_MIN_SCORE if args.kitti_dir else 0.0)
        if args.speed is not None:
            speed = args.speed
        options = PipelineOptions(
            site_path=site_path,
            run_dir=run_dir,
            speed=speed,
            lockstep=args.lockstep,
            dashboard=not args.no_dashboard,
            dashboard_port=args.dashboard_port,
            detector_backend=args.backend,
            detector_workers=args.detector_workers,
            detector_queue=args.detector_queue,
            tracker_reorder_window_ms=args.reorder_window_ms,
            tracker_idle_step_s=args.idle_step_s,
            tracker_preset=preset,
        )
        people = None if truth is None else (truth, min_score)
        pipeline, figures = run_pipeline(options, gt, people=people)
    except (ConfigError, RecordingError, LabelError) as exc:
        print(f"spbtrack demo: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\nstopped: every service was shut down", flush=True)
        return 130
    except RuntimeError as exc:
        print(f"spbtrack demo: {exc}", file=sys.stderr)
        return 1
    if figures is not None:
        print(format_summary(figures))
    in_view = None
    if truth is not None:
        shift = int(figures.get("alignment_shift_periods", 0)) if figures else 0
        in_view = score_people(pipeline, truth, min_score, shift)
        print(in_view.pop("text"))
    print(format_losses(pipeline.losses(), figures, pipeline.degraded_during_replay), flush=True)
    if args.json:
        doc = dict(figures or {}, losses=pipeline.losses(), degraded=pipeline.degraded_during_replay)
        if in_view is not None:
            doc["people_in_view"] = in_view
        Path(args.json).write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    print("demo finished: every service was shut down")
    return 0


def run_eval_scene(args: argparse.Namespace) -> int:
    """``spbtrack eval scene`` (the arguments of :func:`services.demo.parser.register_eval`); the exit code."""
    if args.offline:
        from services.demo.offline import offline_command

        return offline_command(args)
    scene_dir = Path(args.scene_dir)
    try:
        gt = load_ground_truth(scene_dir)
    except GroundTruthError as exc:
        print(f"spbtrack eval scene: {exc}", file=sys.stderr)
        return 2
    run_dir = Path(args.run_dir).resolve() if args.run_dir else Path(tempfile.mkdtemp(prefix="spbtrack-eval-"))
    options = PipelineOptions(
        site_path=scene_dir / "site.yaml",
        run_dir=run_dir,
        speed=1.0 if args.realtime else args.speed,
        dashboard=False,
        detector_backend=args.backend,
        lockstep=not args.realtime,
    )
    try:
        pipeline, figures = run_pipeline(options, gt, live=not args.quiet)
    except (RuntimeError, ConfigError, RecordingError) as exc:
        print(f"spbtrack eval scene: {exc}", file=sys.stderr)
        return 1
    assert figures is not None
    print(format_summary(figures))
    print(format_losses(pipeline.losses(), figures, pipeline.degraded_during_replay))
    if args.json:
        doc = dict(figures, losses=pipeline.losses(), degraded=pipeline.degraded_during_replay)
        Path(args.json).write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    return 0
