"""The geometric detector of this checkout against a reference checkout: exact equality and CPU ratio per frame.

Both checkouts run the same frames in child processes, alternately (``--rounds`` times each), so that both see the
same load on the machine. Every output must be bit-identical: boxes, scores, features, box time offsets and, at the
end of each static-sensor sequence, the background model's arrays. The CPU figure is the thread CPU time of
``detect`` plus the box time offsets (the detector worker's per-frame path without the codec), per frame.

Frame sets (each skipped with a note when its input is missing):

- ``office``: frames of a generated dual-return QT128 office recording (``benchmarks/capacity.py`` generates them
  into its cache folder), decoded by the ingestor, run through the site's ``SensorDetector`` (background on);
- ``kitti``: KITTI tracking seq 0000 velodyne frames from the kit (``$SPBTRACK_KIT_DIR`` or ``../shared``);
- ``synthetic``: ray-cast rooms of the detector tests (moving and static sensor, people walking).

A reference checkout is made with ``git worktree add ../ref <commit>`` or ``git archive <commit> | tar -x -C DIR``:
``python benchmarks/detector_compare.py --ref DIR``. Exit status 1 when any output differs.
"""

from __future__ import annotations

import argparse
import os
import pickle
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _capacity_dir() -> Path:
    env = os.environ.get("SPBTRACK_CACHE_DIR")
    base = Path(env) if env else Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "spbtrack"
    return base / "capacity"


# -- frame preparation (parent) -----------------------------------------------------------------------------------
def _office_frames(recording: Path, n: int) -> dict[str, Any] | None:
    from services.ingestor.pipeline import Ingestor, IngestorConfig
    from services.ingestor.sources import replay_pcap
    from shared.config import load_site

    site_path = recording / "site.yaml"
    if not site_path.is_file():
        return None
    site = load_site(site_path)
    sensor = site.sensors[0]
    pcap = recording / "pcap" / f"{sensor.id}.pcap"
    if not pcap.is_file():
        return None
    ing = Ingestor(IngestorConfig(clock="sensor", replay=True))
    frames: list[tuple[np.ndarray, np.ndarray, int]] = []
    for d in replay_pcap(pcap, speed=0):
        for f in ing.feed(d.payload, d.recv_ns):
            frames.append((np.array(f.points), np.array(f.time_offset_ns), int(f.stamp_ns)))
        if len(frames) >= n:
            break
    return {"kind": "office", "site": str(site_path), "frames": frames[:n]}


def _kitti_frames(n: int) -> dict[str, Any] | None:
    from shared.kitti.sequence import read_bin

    kit = Path(os.environ.get("SPBTRACK_KIT_DIR", REPO.parent / "shared")) / "data" / "kitti_seq0000" / "velodyne"
    if not kit.is_dir():
        return None
    frames = []
    for i, p in enumerate(sorted(kit.glob("*.bin"))[:n]):
        pts = read_bin(p)
        # No per-point times in KITTI: a ramp over the frame exercises the box time offsets.
        t = np.linspace(0, 99_000_000, len(pts)).astype(np.uint32)
        frames.append((pts, t, i * 100_000_000))
    return {"kind": "kitti", "frames": frames}


def _synthetic_frames(n: int) -> dict[str, Any]:
    sys.path.insert(0, str(REPO / "tests" / "detector"))
    from detector_scene import Person, Room

    rng = np.random.default_rng(11)
    room = Room(half_x_m=12.0, half_y_m=9.0, az_step_deg=0.4, el_step_deg=0.8, el_range_deg=(-52.0, 52.0))
    start = rng.uniform([-9, -6], [9, 6], size=(10, 2))
    vel = rng.uniform(-1.2, 1.2, size=(10, 2))
    frames = []
    for i in range(n):
        xy = np.clip(start + vel * 0.1 * i, [-11, -8], [11, 8])
        pts = room.scan([Person(float(x), float(y)) for x, y in xy])
        az = np.arctan2(pts[:, 1], pts[:, 0])
        t = ((az + np.pi) / (2 * np.pi) * 99_000_000).astype(np.uint32)
        if i % 7 == 3:  # bad rows: counted and dropped
            pts = pts.copy()
            pts[::997, 1] = np.nan
            pts[5, 3] = np.inf
        frames.append((pts, t, i * 100_000_000))
    return {"kind": "synthetic", "sensor_m": tuple(float(v) for v in room.sensor_m), "frames": frames}


# -- child: run one checkout ----------------------------------------------------------------------------------------
def _background_state(bg: Any) -> dict[str, Any]:
    if bg is None:
        return {}
    out: dict[str, Any] = {}
    for key, val in vars(bg).items():
        if isinstance(val, np.ndarray):
            out[key] = val.copy()
        elif isinstance(val, (int, float, bool, type(None))):
            out[key] = val
    return out


def _run_set(spec: dict[str, Any]) -> dict[str, Any]:
    import time

    from services.detector.box_time import box_time_offsets_ns
    from services.detector.geometric import GeometricConfig, GeometricDetector
    from services.detector.presets import with_preset
    from shared.geometry import Pose

    results: list[dict[str, Any]] = []
    cpu_ms: list[float] = []
    states: list[dict[str, Any]] = []
    runs: list[tuple[Any, Pose, list[Any]]] = []
    if spec["kind"] == "office":
        from services.detector.sensor import SensorDetector
        from shared.config import load_site

        sensor = load_site(spec["site"]).sensors[0]
        sd = SensorDetector(sensor, "geometric", {}, None)
        runs.append((sd.detector, sd.pose, spec["frames"]))
    elif spec["kind"] == "kitti":
        runs.append((GeometricDetector(GeometricConfig.model_validate(with_preset("kitti"))), Pose(), spec["frames"]))
    else:
        pose = Pose(position_m=spec["sensor_m"])
        for static in (False, True):
            opts = with_preset("qt128", {"static_sensor": static, "background": {"learning_s": 0.3}})
            runs.append((GeometricDetector(GeometricConfig.model_validate(opts)), pose, spec["frames"]))
    for det, pose, frames in runs:
        for pts, t, stamp in frames:
            c0 = time.thread_time()
            d = det.detect(pts, pose, stamp)
            # Box times from the finite rows (the reference checkout may not accept non-finite ones).
            ok = np.isfinite(pts[:, :2]).all(axis=1)
            off = box_time_offsets_ns(pts[ok], t[ok], d.boxes, pose)
            cpu_ms.append((time.thread_time() - c0) * 1e3)
            extras = {k: v for k, v in d.extras.items() if k != "inference_ms"}
            results.append({"boxes": d.boxes, "scores": d.scores, "features": d.features, "off": off, "x": extras})
        states.append(_background_state(getattr(det, "background", None)))
    return {"results": results, "cpu_ms": cpu_ms, "states": states}


def _child(frames_dir: Path, out: Path) -> int:
    report = {}
    for path in sorted(frames_dir.glob("*.pkl")):
        with path.open("rb") as f:
            spec = pickle.load(f)
        report[path.stem] = _run_set(spec)
    with out.open("wb") as f:
        pickle.dump(report, f)
    return 0


# -- comparison (parent) --------------------------------------------------------------------------------------------
def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)):
            return False
        return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return bool(a == b) and type(a) is type(b)


def _diff(ref: dict[str, Any], new: dict[str, Any]) -> list[str]:
    bad: list[str] = []
    for name in ref:
        r, n = ref[name], new.get(name)
        if n is None or len(r["results"]) != len(n["results"]):
            bad.append(f"{name}: frame count differs")
            continue
        for i, (a, b) in enumerate(zip(r["results"], n["results"], strict=True)):
            for key in a:
                if not _same(a[key], b[key]):
                    bad.append(f"{name} frame {i}: {key} differs")
        for i, (a, b) in enumerate(zip(r["states"], n["states"], strict=True)):
            if not _same(a, b):
                bad.append(f"{name} run {i}: background state differs")
    return bad


def _spawn(code: Path, frames_dir: Path, out: Path) -> dict[str, Any]:
    env = dict(os.environ, PYTHONPATH=str(code), OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    # This file runs in both children (the same harness); only the imported detector code differs.
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(frames_dir), str(out)]
    subprocess.run(cmd, env=env, cwd=str(code), check=True)
    with out.open("rb") as f:
        report: dict[str, Any] = pickle.load(f)
    return report


def main(argv: list[str] | None = None) -> int:
    """Prepare the frames, run both checkouts alternately, compare and print the CPU figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ref", type=Path, help="the reference checkout (its repository root)")
    ap.add_argument("--office", type=Path, default=_capacity_dir() / "office-dual-p12-d20-s11-g5")
    ap.add_argument("--frames", type=int, default=200, help="frames of the office recording")
    ap.add_argument("--kitti-frames", type=int, default=60)
    ap.add_argument("--synthetic-frames", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=2, help="runs of each checkout, alternating")
    ap.add_argument("--child", nargs=2, type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return _child(args.child[0], args.child[1])
    if args.ref is None:
        ap.error("--ref is required")
    with tempfile.TemporaryDirectory(prefix="detcmp") as tmp:
        frames_dir = Path(tmp)
        sets = {
            "office": _office_frames(args.office, args.frames),
            "kitti": _kitti_frames(args.kitti_frames),
            "synthetic": _synthetic_frames(args.synthetic_frames),
        }
        for name, spec in sets.items():
            if spec is None:
                print(f"{name}: input missing, skipped")
                continue
            with (frames_dir / f"{name}.pkl").open("wb") as f:
                pickle.dump(spec, f)
        cpu: dict[str, dict[str, list[float]]] = {}
        failures: list[str] = []
        for rnd in range(args.rounds):
            ref = _spawn(args.ref.resolve(), frames_dir, frames_dir / "ref.out")
            new = _spawn(REPO, frames_dir, frames_dir / "new.out")
            failures += [f"round {rnd}: {d}" for d in _diff(ref, new)]
            for name in ref:
                per = cpu.setdefault(name, {"ref": [], "new": []})
                per["ref"] += ref[name]["cpu_ms"]
                per["new"] += new[name]["cpu_ms"]
        for name, per in cpu.items():
            r, n = float(np.mean(per["ref"])), float(np.mean(per["new"]))
            print(
                f"{name}: {len(per['ref']) // args.rounds} frames x {args.rounds} rounds, CPU ms/frame mean "
                f"ref {r:.2f} new {n:.2f} (median ref {np.median(per['ref']):.2f} new {np.median(per['new']):.2f}), "
                f"new/ref {n / r:.3f}"
            )
        if failures:
            print(f"OUTPUTS DIFFER ({len(failures)}):")
            for line in failures[:30]:
                print("  " + line)
            return 1
        print("outputs bit-identical on every frame and background state")
    return 0


if __name__ == "__main__":
    sys.exit(main())
