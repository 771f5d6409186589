"""Scene generation speed: frames per second and real-time factor of ``spbtrack simulate``.

Usage::

    python benchmarks/sim_generation.py --scene office --people 20 --duration 120 --workers 2
    python benchmarks/sim_generation.py --scene lobby --people 50 --duration 60

Prints wall time, CPU time of this process and its workers, scene frames per second (all sensors of a frame
rendered, encoded and written), and the real-time factor (recording seconds per wall-clock second).
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

from services.simulator.generate import SimulationOptions, generate


def _cpu_s() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def main() -> None:
    """Run one generation and print its figures."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", default="office")
    parser.add_argument("--people", type=int, default=20)
    parser.add_argument("--duration", type=float, default=120.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--hz", type=int, default=10, choices=(5, 10, 20))
    parser.add_argument("--dual", action="store_true")
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--out", type=Path, default=None, help="keep the output here (default: a temp folder)")
    args = parser.parse_args()
    options = SimulationOptions(
        scene=args.scene,
        people=args.people,
        duration_s=args.duration,
        seed=args.seed,
        rotation_hz=args.hz,
        dual=args.dual,
    )
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp)
        cpu0, t0 = _cpu_s(), time.perf_counter()
        report = generate(options, out, progress=None, workers=args.workers)
        wall, cpu = time.perf_counter() - t0, _cpu_s() - cpu0
        size_mb = sum(p.stat().st_size for p in (out / "pcap").glob("*.pcap")) / 1e6
    print(
        f"scene={args.scene} people={args.people} duration_s={args.duration} hz={args.hz} dual={args.dual} "
        f"sensors={report.n_sensors} workers={args.workers or 'auto'}"
    )
    print(f"frames={report.n_frames} persons={report.n_persons} crossings={report.n_crossings} pcap_MB={size_mb:.0f}")
    print(
        f"wall_s={wall:.1f} cpu_s={cpu:.1f} walkers_s={report.walkers_s:.1f} "
        f"frames_per_s={report.n_frames / wall:.1f} realtime_x={args.duration / wall:.2f} "
        f"cpu_realtime_x={args.duration / cpu:.2f}"
    )


if __name__ == "__main__":
    main()
