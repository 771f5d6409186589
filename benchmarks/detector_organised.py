"""The organised (range-image) path of the geometric detector against the unorganised one, in the same run.

A simulated capacity recording (``benchmarks/capacity.py`` generates them into ``~/.cache/spbtrack/capacity``) is
decoded by the real ingestor into frames (sensor time, as the ground truth), then replayed ``--loops`` times (stamps
moved on by the recording's length each loop, so time runs forward) through two
:class:`~services.detector.sensor.SensorDetector` of the same sensor: one with the organised path (the default), one
with it off. The first ``--learn-s`` of the replay are the background learning period (the people walk through it,
as in a building); the frames after it are measured. Both detectors run every frame back to back, so their CPU
figures (thread time per frame of the backend, and with the box time offsets, as a worker runs them) share the
machine's load; read the ratio. The box times are computed both ways on every frame, in alternating order: over
every point (``box_time_offsets_ns``, as before) and as the worker now does (``SensorDetector.box_times``: over the
points the backend kept for its boxes, falling back to every point when a box's centre bin holds none of them);
the difference of the two per box is printed as a distribution in ms, with how often the fallback ran. Both are
also compared with the mean time of the box's own points (the kept points inside the box), when the person was
actually swept: the QT128's channels fire up to 10 degrees (2.8 ms at 10 Hz) apart in azimuth, so an azimuth bin's
mean time depends on which channels are in it (floor and ceiling channels over all points, the person's over the
foreground). Recall, precision and false positives per frame at score 0.5 and AP against the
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
from services.detector.box_time import box_time_offsets_ns, subset_box_time_offsets_ns
from services.detector.sensor import SensorDetector
from services.simulator.groundtruth import load_ground_truth
from shared.config import load_site
from shared.geometry import Pose
from shared.kitti.detect_eval import CENTRE_05, Accumulator, match_frame, summarise


def own_point_times_ns(
    points: np.ndarray, time_offset_ns: np.ndarray, kept: np.ndarray, boxes: np.ndarray, pose: Pose
) -> np.ndarray:
    """(M,) mean time offset of the kept points inside each box (site frame, yaw-rotated footprint), ns; NaN for a
    box with none or with points on both sides of the frame's cut (times half a rotation or more apart)."""
    xyz = points[kept, :3].astype(np.float64) @ pose.rotation.T + pose.translation_m
    t = time_offset_ns[kept].astype(np.float64)
    out = np.full(len(boxes), np.nan)
    for i, (cx, cy, cz, length, width, height, yaw) in enumerate(np.asarray(boxes, np.float64)[:, :7]):
        dx, dy = xyz[:, 0] - cx, xyz[:, 1] - cy
        u = dx * np.cos(yaw) + dy * np.sin(yaw)
        v = -dx * np.sin(yaw) + dy * np.cos(yaw)
        inside = (np.abs(u) <= length / 2) & (np.abs(v) <= width / 2) & (np.abs(xyz[:, 2] - cz) <= height / 2)
        if inside.any() and np.ptp(t[inside]) < 50e6:
            out[i] = t[inside].mean()
    return out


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
    cpu_box = {k: 0.0 for k in paths}  # box times over every point
    cpu_box_new = {k: 0.0 for k in paths}  # box times as SensorDetector.box_times takes them
    diff_ms: list[float] = []  # organised path: |new - all points| per box
    own_err_ms: dict[str, list[float]] = {"all points": [], "now": []}  # |way - own points| per box
    kept_frames = fallback_frames = 0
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
                # SensorDetector.detect's two steps, timed apart: the backend, then the box time offsets (both ways,
                # the one first on even frames, the other on odd ones).
                t0 = time.thread_time()
                d = det.detector.detect(fr.points, det.pose, stamp, ring=fr.ring)  # type: ignore[call-arg]
                t1 = time.thread_time()
                for way in (0, 1) if n_measured % 2 == 0 else (1, 0):
                    ta = time.thread_time()
                    if way == 0:
                        old = box_time_offsets_ns(fr.points, fr.time_offset_ns, d.boxes, det.pose)
                        cpu_old = time.thread_time() - ta
                    else:
                        new = det.box_times(fr.points, fr.time_offset_ns, d.boxes)
                        cpu_new = time.thread_time() - ta
                if not measured or truth is None:
                    continue
                cpu[name] += t1 - t0
                cpu_box[name] += cpu_old
                cpu_box_new[name] += cpu_new
                if name == "organised":
                    diff_ms.extend((np.abs(new.astype(np.int64) - old.astype(np.int64)) * 1e-6).tolist())
                    kept = getattr(det.detector, "last_kept_index", None)
                    if kept is not None:
                        kept_frames += 1
                        sub = subset_box_time_offsets_ns(fr.points, fr.time_offset_ns, kept, d.boxes, det.pose)
                        fallback_frames += int(sub is None)
                        own = own_point_times_ns(fr.points, fr.time_offset_ns, kept, d.boxes, det.pose)
                        has = np.isfinite(own)
                        for way, got in (("all points", old), ("now", new)):
                            err = np.abs(got[has] - own[has])
                            err = np.minimum(err, gt.period_ns - err)  # around the frame's cut
                            own_err_ms[way].extend((err * 1e-6).tolist())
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
    print(
        "  path         detector ms  +box times (all points) ms  +box times (now) ms  box times ms (all -> now)  "
        "fg points  AP     recall@0.5  precision@0.5  FP/frame@0.5"
    )
    for name in paths:
        res = summarise(acc[name], CENTRE_05, (0.5,))
        p = res.points[0]
        box_ms, box_new_ms = cpu_box[name] / n_measured * 1e3, cpu_box_new[name] / n_measured * 1e3
        print(
            f"  {name:11s}  {cpu[name] / n_measured * 1e3:11.2f}  "
            f"{(cpu[name] + cpu_box[name]) / n_measured * 1e3:26.2f}  "
            f"{(cpu[name] + cpu_box_new[name]) / n_measured * 1e3:19.2f}  "
            f"{box_ms:11.3f} -> {box_new_ms:6.3f}  {' ':6s}"
            f"{np.mean(fg_points[name]):9.0f}  {res.ap:.3f}  "
            f"{p.recall:10.3f}  {p.precision:13.3f}  {p.fp_per_frame:12.3f}"
        )
    tot = {k: cpu[k] + cpu_box[k] for k in paths}
    tot_new = {k: cpu[k] + cpu_box_new[k] for k in paths}
    print(
        f"  CPU ratio organised / unorganised: detector {cpu['organised'] / max(cpu['unorganised'], 1e-12):.3f}, "
        f"with box times over all points {tot['organised'] / max(tot['unorganised'], 1e-12):.3f}, "
        f"with box times now {tot_new['organised'] / max(tot['unorganised'], 1e-12):.3f}"
    )
    box_ratio = cpu_box_new["organised"] / max(cpu_box["organised"], 1e-12)
    print(
        f"  organised, box times now / over all points: {box_ratio:.3f}"
        f" (whole frame {tot_new['organised'] / max(tot['organised'], 1e-12):.3f})"
    )
    d = np.asarray(diff_ms)
    if len(d):
        q = np.percentile(d, [50, 90, 99])
        print(
            f"  organised, |now - all points| per box over {len(d)} boxes: identical {np.mean(d == 0):.3f}, "
            f"p50 {q[0]:.4f} ms, p90 {q[1]:.4f} ms, p99 {q[2]:.4f} ms, max {d.max():.4f} ms, "
            f"over 0.14 ms (one bin) {np.mean(d > 0.14):.4f}; frames with kept points {kept_frames}, "
            f"fallback to all points {fallback_frames}"
        )
    for way, err in own_err_ms.items():
        if err:
            q = np.percentile(err, [50, 90, 99])
            print(
                f"  organised, |{way} - own points' mean| per box over {len(err)} boxes: mean {np.mean(err):.4f} ms, "
                f"p50 {q[0]:.4f} ms, p90 {q[1]:.4f} ms, p99 {q[2]:.4f} ms, max {np.max(err):.4f} ms"
            )
    for det in paths.values():
        det.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
