"""The geometric detector indoors: a simulated QT128 office (``services.simulator``) with walking people.

The scene's first sensor renders an empty room for the background learning period (commissioning), then the
scene's walkers for ``--seconds``. Every frame goes through the detector (static sensor, background on); boxes are
matched to the ground-truth people by BEV centre distance 0.5 m. People with fewer than ``--min-hits`` returns are
not counted as ground truth (fully occluded), and detections on them are ignored. Prints recall, precision and
false positives per frame at several score thresholds, and AP.
``--rings`` gives the detector the channel of each point, as the QT128 ingestor does (the organised range-image
path of a static sensor); without it the detector gets the points alone (the unorganised path). The renders are
seeded, so two runs with and without ``--rings`` see the same frames.
``.venv/bin/python benchmarks/detector_office.py --scene office --people 20 --seconds 30 [--rings]``
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from services.detector.geometric import GeometricConfig, GeometricDetector
from services.detector.presets import with_preset
from shared.geometry import Pose
from shared.kitti.detect_eval import CENTRE_05, Accumulator, fit_platt, match_frame, reliability, summarise
from shared.sim.beams import Qt128Calibration, rotation_schedule
from shared.sim.people import BodyArrays, WalkerSimulation, pose_bodies, posed_boxes
from shared.sim.render import NoiseOptions, PersonPose, SensorRenderer
from shared.sim.scenes import build_scene


def main(argv: list[str] | None = None) -> int:
    """Run the simulation and print the figures."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scene", default="office")
    ap.add_argument("--people", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--learn-s", type=float, default=10.0)
    ap.add_argument("--min-hits", type=int, default=10)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--sensor", type=int, default=0)
    ap.add_argument("--rings", action="store_true", help="pass the channel of each point (organised path)")
    args = ap.parse_args(argv)

    scene = build_scene(args.scene)
    spec = scene.sensors[args.sensor]
    schedule = rotation_schedule(Qt128Calibration.load(), 10, True)
    renderer = SensorRenderer(scene, spec, schedule, False, NoiseOptions())
    rng = np.random.default_rng(args.seed)
    traj = WalkerSimulation(scene, args.people, args.seconds + 1.0, np.random.default_rng(args.seed + 1)).run()
    bodies = BodyArrays.of(traj.bodies)
    everyone = np.arange(len(traj.ids))
    pose = Pose(spec.position_m, spec.rotation_deg)
    opts = with_preset("qt128", {"static_sensor": True, "background": {"learning_s": args.learn_s}})
    det = GeometricDetector(GeometricConfig.model_validate(opts))
    dirs = schedule.directions

    channel = schedule.ray_channel.astype(np.uint16)

    def points_of(rendered_range: np.ndarray, inten: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        r = rendered_range[-1]
        ok = r > 0
        xyz = dirs[ok] * r[ok, None]
        pts = np.concatenate([xyz, inten[-1][ok, None].astype(np.float64)], axis=1).astype(np.float32)
        return pts, (channel[ok] if args.rings else None)

    period_ns = schedule.period_ns
    n_learn = int(args.learn_s * 10) + 1
    for k in range(n_learn):
        out = renderer.render([], rng)
        pts, ring = points_of(out.range_m, out.intensity)
        det.detect(pts, pose, k * period_ns, ring=ring)
    acc = Accumulator()
    reid: list[tuple[int, int, np.ndarray]] = []
    times = []
    n_frames = int(args.seconds * 10)
    n_gt_total = 0
    for k in range(n_frames):
        t_s = k * 0.1
        now = traj.sample_many(t_s, everyone)
        present = everyone[now[0]]
        state = [a[present] for a in now[1:]]
        body_now = bodies.take(present)
        posed = pose_bodies(body_now, *state)
        poses = [
            PersonPose(
                int(p),
                np.array([state[0][i], state[1][i]]),
                float(body_now.height_m[i]),
                posed.centres[i],
                posed.scale_rot[i],
                posed.reflectivity[i],
            )
            for i, p in enumerate(present)
        ]
        out = renderer.render(poses, rng)
        hits = out.person_hits(len(traj.ids))[present] if len(present) else np.zeros(0, np.int64)
        gt = posed_boxes(posed, state[2]) if len(present) else np.zeros((0, 7))
        visible = hits >= args.min_hits
        pts, ring = points_of(out.range_m, out.intensity)
        t0 = time.perf_counter()
        d = det.detect(pts, pose, (n_learn + k) * period_ns, ring=ring)
        times.append((time.perf_counter() - t0) * 1e3)
        boxes, scores = d.boxes.astype(np.float64), d.scores.astype(np.float64)
        tp, ign = match_frame(boxes, scores, gt[visible], gt[~visible], CENTRE_05)
        acc.add(scores, tp, ign, int(visible.sum()))
        if d.features is not None and len(gt) and len(boxes):
            dist = np.hypot(boxes[:, None, 0] - gt[None, :, 0], boxes[:, None, 1] - gt[None, :, 1])
            for i in np.flatnonzero(scores >= 0.5):
                j = int(np.argmin(dist[i]))
                if dist[i, j] <= 0.3 and visible[j]:
                    reid.append((int(traj.ids[present[j]]), k, d.features[i]))
        n_gt_total += len(present)
    res = summarise(acc, CENTRE_05, (0.1, 0.3, 0.5, 0.7, 0.8, 0.9))
    print(
        f"{args.scene}, sensor {spec.id}, {args.people} people, {n_frames} frames: {res.n_gt} visible person boxes "
        f"(>= {args.min_hits} returns) of {n_gt_total}; detector median {np.median(times):.1f} ms; "
        f"{'organised (rings)' if args.rings else 'unorganised'} path"
    )
    b = res.best_f1
    print(
        f"AP {res.ap:.3f}; best F1 {b.f1:.3f} at score >= {b.threshold:.3f} (recall {b.recall:.3f}, precision "
        f"{b.precision:.3f}, FP/frame {b.fp_per_frame:.2f})"
    )
    print("  threshold  recall  precision  FP/frame")
    for p in res.points:
        print(f"  {p.threshold:9.2f}  {p.recall:6.3f}  {p.precision:9.3f}  {p.fp_per_frame:8.2f}")
    bins = reliability(acc.scores, acc.true_positive)
    platt_a, platt_b = fit_platt(acc.scores, acc.true_positive)
    print(
        "calibration, mean score / share true / count per bin: "
        + "; ".join(f"{m:.2f} / {t:.3f} / {n}" for m, t, n in bins)
    )
    print(f"  Platt fit: a={platt_a:.3f} b={platt_b:.3f}")
    if len(reid) > 10:
        # Re-ID: descriptors of the same person at least 1 s apart vs descriptors of two people in the same frame
        # (the pairs a tracker has to tell apart).
        ids = np.array([r[0] for r in reid])
        frames = np.array([r[1] for r in reid])
        feats = np.stack([r[2] for r in reid])
        cos = feats @ feats.T
        iu = np.triu_indices(len(feats), 1)
        same = cos[iu][(ids[iu[0]] == ids[iu[1]]) & (np.abs(frames[iu[0]] - frames[iu[1]]) >= 10)]
        diff = cos[iu][(ids[iu[0]] != ids[iu[1]]) & (frames[iu[0]] == frames[iu[1]])]
        if len(same) and len(diff):
            s_sorted = np.sort(diff)
            lo = np.searchsorted(s_sorted, same, side="left")
            hi = np.searchsorted(s_sorted, same, side="right")
            auc = float(np.mean((lo + hi) / 2.0 / len(s_sorted)))
            print(
                f"re-ID: {len(set(ids.tolist()))} people, same person >= 1 s apart mean cos {same.mean():.3f}, "
                f"different people in one frame {diff.mean():.3f}, AUC {auc:.3f}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
