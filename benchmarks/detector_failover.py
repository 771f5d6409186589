"""Detector failover figures: the longest gap other subscribers see while one detector worker is SIGSTOPped.

The same site as the fault suite (``tests/faults/test_detector_faults.py``): a real router process, one ingest
process replaying two simulated sensors in a loop at 10 Hz, two detector workers (one sensor each) and a plain
subscriber process recording every PointFrame and DetectionFrame. Each trial SIGSTOPs the worker of the first
sensor for ``--stop-s`` seconds, SIGCONTs it and prints the longest gap in the points of each sensor and in the
detections of the other worker's sensor, how long the stopped worker's sensor took to be detected again, and
the DetectionFrames published twice or stale after the resume.

Run: ``PYTHONPATH=. .venv/bin/python benchmarks/detector_failover.py [--trials 3] [--stop-s 10]``.
"""

from __future__ import annotations

import argparse
import tempfile
from collections import defaultdict
from pathlib import Path

from tests.faults.harness import Proc, RouterProc
from tests.faults.test_detector_faults import Site, stop_worker_and_measure


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=3, help="SIGSTOP trials")
    ap.add_argument("--stop-s", type=float, default=10.0, help="how long the worker stays stopped, s")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        router = RouterProc(tmp / "router").start()
        procs: list[Proc] = []
        site = Site(tmp, router, procs)
        try:
            worst_points = 0.0
            for trial in range(args.trials):
                m = stop_worker_and_measure(site, stop_s=args.stop_s)
                dets = m["dets"][m["victim_sensor"]]
                seen: dict[int, int] = defaultdict(int)
                for d in dets:
                    seen[d["seq"]] += 1
                dupes = sum(1 for n in seen.values() if n > 1)
                stale = sum(1 for d in dets if d["t"] >= m["t_cont"] and d["stamp"] < m["t_cont"] - int(1e9))
                during = [d["t"] for d in dets if m["t_stop"] <= d["t"] <= m["t_cont"]]
                takeover = (min(during) - m["t_stop"]) / 1e9 if during else float("nan")
                gaps = ", ".join(f"{s} {g:.3f} s" for s, g in m["points_gap_s"].items())
                worst_points = max(worst_points, *m["points_gap_s"].values())
                other = m["other_det_gap_s"]
                print(
                    f"trial {trial}: longest points gap {gaps}; other worker's detections {other:.3f} s; "
                    f"stopped worker's sensor detected again after {takeover:.2f} s; duplicates {dupes}, stale {stale}"
                )
            print(f"worst points gap over {args.trials} trials of a {args.stop_s:.0f} s SIGSTOP: {worst_points:.3f} s")
        finally:
            site.stop()
            for p in reversed(procs):
                p.stop()
            router.kill()


if __name__ == "__main__":
    main()
