"""The organised (range-image) path of the geometric detector against the unorganised one, in the same run.

A simulated capacity recording (``benchmarks/capacity.py`` generates them into ``~/.cache/spbtrack/capacity``) is
decoded by the real ingestor into frames (sensor time, as the ground truth), then replayed ``--loops`` times (stamps
moved on by the recording's length each loop, so time runs forward) through two
:class:`~services.detector.sensor.SensorDetector` of the same sensor: one with the organised path (the default), one
with it off. The first ``--learn-s`` of the replay are the background learning period (the people walk through it,
as in a building); the frames after it are measured. Both detectors run every frame back to back, so their CPU
figures (thread time per frame of the backend, and with the box time offsets, as a worker runs them) share the
machine's load; read the ratio. Recall, precision and false positives per frame at score 0.5 and AP against the
recording's ground truth (people with at least ``--min-hits`` returns on this sensor, boxes matched by BEV centre
distance 0.5 m; detections on the others ignored).

    PYTHONPATH=$PWD .venv/bin/python benchmarks/detector_organised.py --recording ~/.cache/spbtrack/capacity/\
office-dual-p12-d20-s11-g5 --sensor qt_west
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from services.demo.offline import ingest_frames
from services.detector.box_time import box_time_offsets_ns
from services.detector.sensor import SensorDetector
from services.simulator.groundtruth import load_ground_truth
from shared.config import load_site
from shared.kitti.detect_eval import CENTRE_05, Accumulator, match_frame, summarise


def main(argv: list[str] | None = None) -> int:
    """Run both paths over the recording and print the figures."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--recording", type=Path, required=True, help="a generated recording folder (site.yaml)")
    ap.add_argument("--sensor", default=None, help="sensor id (default: the first of the site)")
    ap.add_argument("--loops", type=int, default=3)
    ap.add_argument("--learn-s", type=float, default=30.0)
    ap.add_argument("--min-hits", type=int, default=10)
    args = ap.parse_args(argv)

    site = load_site(args.recording / "site.yaml")
    sensor = next((s for s in site.sensors if args.sensor in (None, s.id)), None)
    if sensor is None:
        raise SystemExit(f"no sensor {args.sensor!r} in {args.recording}")
    gt = load_ground_truth(args.recording)
    frames = ingest_frames(sensor)  # stamped with the recorded sensor time, as the ground truth
    if not frames:
        raise SystemExit("the recording decoded to no frames")
    span_ns = frames[-1].stamp_ns - frames[0].stamp_ns + gt.period_ns
    bg = {"background": {"learning_s": args.learn_s}}
    paths = {
        "organised": SensorDetector(sensor, "geometric", bg),
        "unorganised": SensorDetector(sensor, "geometric", {**bg, "range_image": {"enabled": False}}),
    }
    cpu = {k: 0.0 for k in paths}
    cpu_box = {k: 0.0 for k in paths}
    acc = {k: Accumulator() for k in paths}
    fg_points = {k: [] for k in paths}  # type: dict[str, list[float]]
    organised_frames = 0
    learn_end_ns = frames[0].stamp_ns + int(args.learn_s * 1e9) + gt.period_ns
    n_measured = 0
    for loop in range(args.loops):
        for fr in frames:
            stamp = fr.stamp_ns + loop * span_ns
            truth = gt.frame_at(fr.stamp_ns)
            measured = stamp >= learn_end_ns and truth is not None
            for name, det in paths.items():
                # SensorDetector.detect's two steps, timed apart: the backend, then the box time offsets.
                t0 = time.thread_time()
                d = det.detector.detect(fr.points, det.pose, stamp, ring=fr.ring)  # type: ignore[call-arg]
                t1 = time.thread_time()
                box_time_offsets_ns(fr.points, fr.time_offset_ns, d.boxes, det.pose)
                t2 = time.thread_time()
                if not measured or truth is None:
                    continue
                cpu[name] += t1 - t0
                cpu_box[name] += t2 - t1
                fg_points[name].append(d.extras.get("points_foreground", float("nan")))
                if name == "organised":
                    organised_frames += int(d.extras.get("organised", 0.0) == 1.0)
                vis = truth.hits[sensor.id] >= args.min_hits
                boxes, scores = d.boxes.astype(np.float64), d.scores.astype(np.float64)
                tp, ign = match_frame(boxes, scores, truth.boxes[vis], truth.boxes[~vis], CENTRE_05)
                acc[name].add(scores, tp, ign, int(vis.sum()))
            n_measured += int(measured)
    if n_measured == 0:
        raise SystemExit("no frame after the learning period: raise --loops")
    print(
        f"{args.recording.name} {sensor.id}: {len(frames)} frames x {args.loops} loops, learning {args.learn_s:.0f} s, "
        f"{n_measured} frames measured ({organised_frames} on the organised path)"
    )
    print("  path         detector ms  +box times ms  fg points  AP     recall@0.5  precision@0.5  FP/frame@0.5")
    for name in paths:
        res = summarise(acc[name], CENTRE_05, (0.5,))
        p = res.points[0]
        print(
            f"  {name:11s}  {cpu[name] / n_measured * 1e3:11.2f}  "
            f"{(cpu[name] + cpu_box[name]) / n_measured * 1e3:13.2f}  "
            f"{np.mean(fg_points[name]):9.0f}  {res.ap:.3f}  "
            f"{p.recall:10.3f}  {p.precision:13.3f}  {p.fp_per_frame:12.3f}"
        )
    tot = {k: cpu[k] + cpu_box[k] for k in paths}
    print(
        f"  CPU ratio organised / unorganised: detector {cpu['organised'] / max(cpu['unorganised'], 1e-12):.3f}, "
        f"with box times {tot['organised'] / max(tot['unorganised'], 1e-12):.3f}"
    )
    for det in paths.values():
        det.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
