"""Accuracy of ``spbtrack calibrate --align`` on simulated sites: recovered poses against the scenes' true ones.

Every scene's sensors are rendered (static room, the simulator's QT128 beam geometry and noise) at their true poses;
the reference keeps its true pose and every other sensor starts from its true pose perturbed by a yaw offset, an x,
y offset and small height, roll and pitch errors. The table gives, per scene and perturbation, the worst error over
all sensors of the recovered yaw (deg), x, y (cm), height (cm), roll and pitch (deg), the worst residual and
the wall-clock and CPU time of the alignment (CPU time is the figure to compare on a shared machine).

    PYTHONPATH=. python benchmarks/align_accuracy.py [--frames 3] [--scenes office lobby corridor]
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from shared.calibration.align import AlignOptions, SensorAlignment, align_site, pose_errors
from shared.geometry import Pose
from shared.sim.beams import Qt128Calibration, rotation_schedule
from shared.sim.render import NoiseOptions, SensorRenderer
from shared.sim.scenes import build_scene

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Perturbation:
    """An error added to a true pose: yaw (deg), x, y (m), height (m), roll and pitch (deg)."""

    yaw_deg: float
    dx_m: float
    dy_m: float
    dz_m: float = 0.0
    droll_deg: float = 0.0
    dpitch_deg: float = 0.0

    def apply(self, pose: Pose) -> Pose:
        """The perturbed pose."""
        x, y, z = pose.position_m
        roll, pitch, yaw = pose.rotation_deg
        return Pose(
            (x + self.dx_m, y + self.dy_m, z + self.dz_m),
            (roll + self.droll_deg, pitch + self.dpitch_deg, yaw + self.yaw_deg),
        )

    def label(self) -> str:
        """Short text for tables and test ids."""
        return f"yaw{self.yaw_deg:+.0f} xy({self.dx_m:+.2f},{self.dy_m:+.2f})"


#: Up to 10 deg and 1 m, in several directions, with height, roll and pitch errors too.
PERTURBATIONS: tuple[Perturbation, ...] = (
    Perturbation(10.0, 0.7, 0.7, 0.2, 1.0, -2.0),
    Perturbation(-10.0, -0.6, 0.8, -0.2, -1.5, 2.0),
    Perturbation(7.0, 1.0, 0.0, 0.1, 0.5, 1.0),
    Perturbation(-4.0, 0.0, -1.0, -0.1, 2.0, -1.0),
    Perturbation(2.0, -0.3, -0.3, 0.0, 0.0, 0.0),
)


def render_static_frames(
    scene_name: str, n_frames: int = 3, seed: int = 0, noise: NoiseOptions | None = None
) -> tuple[dict[str, list[FloatArray]], dict[str, Pose]]:
    """Sensor-frame points of ``n_frames`` rotations of every sensor of an empty scene, and the true poses."""
    scene = build_scene(scene_name)
    schedule = rotation_schedule(Qt128Calibration.load(), 10, True)
    frames: dict[str, list[FloatArray]] = {}
    truth: dict[str, Pose] = {}
    for i, sensor in enumerate(scene.sensors):
        renderer = SensorRenderer(scene, sensor, schedule, False, noise or NoiseOptions())
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(i,)))
        out = []
        for _ in range(n_frames):
            rng_range = renderer.render([], rng).range_m[-1].astype(np.float64)
            valid = rng_range > 0
            out.append(schedule.directions[valid] * rng_range[valid, None])
        frames[sensor.id] = out
        truth[sensor.id] = Pose(sensor.position_m, sensor.rotation_deg)
    return frames, truth


def perturbed(truth: dict[str, Pose], reference: str, perturbation: Perturbation) -> dict[str, Pose]:
    """Rough poses: the reference exact, every other sensor perturbed (alternating signs so they differ)."""
    out: dict[str, Pose] = {}
    for k, (sid, pose) in enumerate(truth.items()):
        if sid == reference:
            out[sid] = pose
            continue
        sign = 1.0 if k % 2 else -1.0
        p = perturbation
        out[sid] = Perturbation(
            p.yaw_deg * sign, p.dx_m, p.dy_m * sign, p.dz_m, p.droll_deg, p.dpitch_deg * sign
        ).apply(pose)
    return out


def worst_errors(results: Sequence[SensorAlignment], truth: dict[str, Pose]) -> dict[str, float]:
    """The largest error of each kind over the sensors (NaN-free; the reference's yaw and x, y are exact)."""
    worst = {"yaw_deg": 0.0, "xy_m": 0.0, "height_m": 0.0, "roll_deg": 0.0, "pitch_deg": 0.0}
    for r in results:
        for k, v in pose_errors(r.pose, truth[r.sensor]).items():
            worst[k] = max(worst[k], v)
    return worst


def main(argv: Sequence[str] | None = None) -> int:
    """Print the accuracy table."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=3, help="rotations per sensor (default 3)")
    ap.add_argument("--scenes", nargs="+", default=["office", "lobby", "corridor"])
    args = ap.parse_args(argv)
    options = AlignOptions()
    print(
        "| scene | perturbation (yaw deg, x, y m; + height, roll, pitch) | yaw err deg | xy err cm | height err cm "
        "| roll err deg | pitch err deg | residual rms cm | inliers | wall s | cpu s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for scene in args.scenes:
        frames, truth = render_static_frames(scene, args.frames)
        reference = next(iter(truth))
        for pert in PERTURBATIONS:
            rough = perturbed(truth, reference, pert)
            t0, c0 = time.perf_counter(), time.process_time()
            results = align_site(frames, rough, reference, options)
            wall_s, cpu_s = time.perf_counter() - t0, time.process_time() - c0
            err = worst_errors(results, truth)
            icps = [r.icp for r in results if r.icp is not None]
            rms = max((i.rms_m for i in icps), default=math.nan)
            frac = min((i.inlier_fraction for i in icps), default=math.nan)
            failed = [r.sensor for r in results if not r.ok]
            note = f" (FAILED: {', '.join(failed)})" if failed else ""
            print(
                f"| {scene} | {pert.yaw_deg:+.0f}, {pert.dx_m:+.1f}, {pert.dy_m:+.1f}; {pert.dz_m:+.1f}, "
                f"{pert.droll_deg:+.1f}, {pert.dpitch_deg:+.1f} | {err['yaw_deg']:.3f} | {err['xy_m'] * 100:.2f} "
                f"| {err['height_m'] * 100:.2f} | {err['roll_deg']:.3f} | {err['pitch_deg']:.3f} | {rms * 100:.2f} "
                f"| {frac:.0%}{note} | {wall_s:.1f} | {cpu_s:.1f} |",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
