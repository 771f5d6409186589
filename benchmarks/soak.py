"""Soak: the live pipeline (the demo's process wiring) on a looped simulated scene with N sensors for a long time.

Generates (or reuses from the cache) a scene, replays its recordings in a loop at real time through a router in
this process and the services as separate processes (``services.demo.pipeline``). Sensors beyond the scene's own are
copies of them (same pose, same recording, their own id), so every extra sensor adds its full load to the ingest,
the detector and the tracker while the fused tracks, and so the counts, stay those of the scene. Every
``--report-s`` (default one minute) it prints the RSS of each service, the inputs dropped per stage (from each
service's health), the track latency (sensor stamp to the tracker's publication) p50/p99 over that interval and
the track frame rate. At the end it compares the line crossings counted during the completed loops with the
scene's ground truth times the loops (count error).

    .venv/bin/python benchmarks/soak.py                     # 30 min, 4 sensors
    .venv/bin/python benchmarks/soak.py --minutes 3 --sensors 2
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services.demo.cli import cached_scene  # noqa: E402
from services.demo.inputs import log_tail  # noqa: E402
from services.demo.parser import DEMO_DETECTOR_QUEUE, DEMO_IDLE_STEP_S, DEMO_REORDER_WINDOW_MS  # noqa: E402
from services.demo.pipeline import Pipeline, PipelineOptions  # noqa: E402
from services.simulator.groundtruth import load_ground_truth  # noqa: E402
from shared.config import load_site  # noqa: E402


def rss_mb(pid: int) -> float | None:
    """Resident set size of a process, MB (None once it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def soak_site(scene_dir: Path, sensors: int, out: Path) -> Path:
    """The scene's site with ``sensors`` sensors: its own, then copies of them (``<id>-c<k>``)."""
    site = load_site(scene_dir / "site.yaml")
    base = list(site.sensors)
    chosen = []
    for i in range(sensors):
        s = base[i % len(base)]
        copy = i // len(base)
        chosen.append(s if copy == 0 else s.model_copy(update={"id": f"{s.id}-c{copy}"}))
    site = site.model_copy(update={"sensors": chosen})
    out.write_text(yaml.safe_dump(site.model_dump(mode="json"), sort_keys=False), encoding="utf-8")
    return out


def percentile(values: list[float], q: float) -> float | None:
    """The ``q``-th percentile of ``values`` (None when empty)."""
    return float(np.percentile(values, q)) if values else None


def _fmt(v: float | None, unit: str = "") -> str:
    return "-" if v is None else f"{v:.0f}{unit}"


def main(argv: list[str] | None = None) -> int:
    """Run the soak; returns 0 when the pipeline ran to the end (the figures say how well), 1 if a service died."""
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=30.0, help="how long to run, minutes")
    ap.add_argument("--sensors", type=int, default=4, help="sensors at the site (copies of the scene's beyond it)")
    ap.add_argument("--scene", default="office", help="generated scene: office, lobby or corridor")
    ap.add_argument("--people", type=int, default=12, help="people in the scene")
    ap.add_argument("--scene-s", type=float, default=60.0, help="length of one loop of the scene, seconds")
    ap.add_argument("--seed", type=int, default=1, help="seed of the scene")
    ap.add_argument("--workers", type=int, default=1, help="detector worker processes")
    ap.add_argument(
        "--detector-queue", type=int, default=DEMO_DETECTOR_QUEUE, help="frames queued per sensor in each worker"
    )
    ap.add_argument("--report-s", type=float, default=60.0, help="seconds between report lines")
    ap.add_argument("--run-dir", help="folder for configs, logs and state (default: a new temporary folder)")
    args = ap.parse_args(argv)
    if args.sensors < 1 or args.minutes <= 0 or args.report_s <= 0:
        ap.error("--sensors, --minutes and --report-s must be positive")

    scene_dir = cached_scene(args.scene, args.people, args.scene_s, args.seed)
    gt = load_ground_truth(scene_dir)
    run_dir = Path(args.run_dir) if args.run_dir else Path(tempfile.mkdtemp(prefix="spbtrack-soak-"))
    run_dir.mkdir(parents=True, exist_ok=True)
    site_path = soak_site(scene_dir, args.sensors, run_dir / "soak-site.yaml")
    loop_s = len(gt.frames) * gt.period_ns / 1e9
    options = PipelineOptions(
        site_path=site_path,
        run_dir=run_dir,
        speed=1.0,
        dashboard=False,
        loop=True,
        keep_history=False,
        detector_workers=args.workers,
        detector_queue=args.detector_queue,
        tracker_reorder_window_ms=DEMO_REORDER_WINDOW_MS,
        tracker_idle_step_s=DEMO_IDLE_STEP_S,
    )
    print(
        f"soak: {args.minutes:g} min, {args.sensors} sensors, scene {scene_dir.name} ({loop_s:.1f} s a loop), "
        f"run folder {run_dir}",
        flush=True,
    )
    crossings: list[tuple[int, str, str]] = []
    rss_first: dict[str, float] = {}
    rss_last: dict[str, float] = {}
    first_stamp_ns: int | None = None
    died: list[tuple[str, int]] = []
    with Pipeline(options) as p:
        t0 = time.monotonic()
        next_report = t0 + args.report_s
        frames_at_report = 0
        tracks_seen = 0
        end = t0 + args.minutes * 60.0
        while time.monotonic() < end:
            time.sleep(0.2)
            p.poll()
            rec = p.record
            if first_stamp_ns is None and rec.track_frames:
                first_stamp_ns = rec.track_frames[0].stamp_ns
            if rec.track_frames:
                tracks_seen = rec.track_frames[-1].seq
            for ev in rec.crossings:
                if ev.line and ev.direction:
                    crossings.append((ev.stamp_ns, ev.line, ev.direction))
            rec.crossings.clear()
            died = p.failed()
            if died:
                break
            now = time.monotonic()
            if now >= next_report:
                lat = rec.track_latency_ms[:]
                rec.track_latency_ms.clear()
                rss = {}
                for name, pid in sorted(p.pids().items()):
                    mb = rss_mb(pid)
                    if mb is not None:
                        rss[name] = mb
                        rss_first.setdefault(name, mb)
                        rss_last[name] = mb
                own = rss_mb(os.getpid())  # the router and the recorder run in this process
                if own is not None:
                    rss["router+soak"] = own
                    rss_first.setdefault("router+soak", own)
                    rss_last["router+soak"] = own
                rate = (tracks_seen - frames_at_report) / (now - (next_report - args.report_s))
                frames_at_report = tracks_seen
                losses = p.losses()
                print(
                    f"t={now - t0:6.0f}s | RSS MB "
                    + ", ".join(f"{k} {v:.0f}" for k, v in rss.items())
                    + " | lost "
                    + ", ".join(f"{st} {sum(r.values())}" for st, r in losses.items())
                    + f" | latency p50 {_fmt(percentile(lat, 50), ' ms')} p99 {_fmt(percentile(lat, 99), ' ms')}"
                    + f" | tracks {rate:.1f} Hz | crossings {len(crossings)}",
                    flush=True,
                )
                degraded = p.degraded()
                if degraded:
                    print("  degraded: " + "; ".join(f"{k} ({v})" for k, v in degraded.items()), flush=True)
                next_report += args.report_s
        elapsed_s = time.monotonic() - t0
        losses = p.losses()
    if died:
        for name, rc in died:
            print(f"FAILED: {name} exited with code {rc}; log tail:\n{log_tail(p.log_path(name))}", file=sys.stderr)
        return 1
    print(f"ran {elapsed_s / 60:.1f} min")
    print(
        "RSS per service, MB (first report -> last): "
        + ", ".join(f"{k} {rss_first[k]:.0f} -> {rss_last[k]:.0f}" for k in sorted(rss_last))
    )
    for stage, reasons in losses.items():
        detail = ", ".join(f"{k} {v}" for k, v in sorted(reasons.items()))
        print(f"  dropped at {stage:<7} {sum(reasons.values()):>7}" + (f"  ({detail})" if detail else ""))
    if first_stamp_ns is None:
        print("no track frame was published: count error n/a")
        return 1
    # Crossings of the loops that completed (by stamp; the replay restamps each loop after the last).
    loops = math.floor((max(s for s, _, _ in crossings) - first_stamp_ns) / 1e9 / loop_s) if crossings else 0
    loops = min(loops, math.floor(elapsed_s / loop_s))
    if loops < 1:
        print(f"no loop of {loop_s:.0f} s completed with a crossing: count error n/a")
        return 0
    cutoff = first_stamp_ns + int(loops * loop_s * 1e9)
    counted = Counter((line, d) for s, line, d in crossings if s < cutoff)
    true = {k: v * loops for k, v in gt.true_counts().items()}
    n_true = sum(true.values())
    err = sum(abs(counted.get(k, 0) - v) for k, v in true.items()) + sum(v for k, v in counted.items() if k not in true)
    pct = 100.0 * err / n_true if n_true else float("nan")
    print(
        f"counts over {loops} complete loops: counted {sum(counted.values())} of {n_true} true crossings, "
        f"count error {pct:.1f} % ({'match' if err == 0 else 'mismatch'})"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
