"""Where the ingest's CPU goes, stage by stage, per QT128 frame; and the same for another checkout, in turn.

On the first ``--seconds`` of one recording (default: the capacity benchmark's first office recording when it has
been generated, else the real QT128 capture), each stage alone, CPU time of this thread (so other load on the
machine inflates it as little as possible), best of ``--passes``:

* ``read``: the pcap records to payloads (``PcapReader``), as a replay reads them;
* ``replay``: the replay source the ingest service reads (speed 0: no pacing), records handed out;
* ``decode``: decode + frame assembly + stamping, fed as the service feeds it (``Ingestor``);
* ``message``: each frame to a validated ``PointFrame`` and its msgpack bytes;
* ``service``: the ingest service itself (``IngestService``, the replay at speed 0 on an in-memory transport with
  one subscriber): CPU time of the whole process per frame published, every thread. This is the ingest's cost
  without the Zenoh hop (``benchmarks/transport_bench.py`` measures that);
* ``paced``: the same at real time (speed 1, pacing included, one pass): what a replayed sensor costs live.

With ``--sensors N`` it measures instead N recordings replayed at real time by one ingest service (the first
``--seconds`` of N distinct capacity recordings, one pass, in-memory transport): the process's CPU per frame
published, and the CPU and context switches (voluntary + involuntary, from /proc) of the replay threads per frame,
with the pcap sensors on a thread each (``replay_threads: per_sensor``) and on one thread (``one``), or the
``replay_threads`` values of ``--layouts`` (e.g. ``per_sensor,one,2``), alternately for ``--rounds`` rounds, so all
see the same load; ``wall_s`` is how long the replay took (the recording's span when the service keeps up).

Figures are milliseconds of CPU per frame (the stage's time over the frames the recording yields). With
``--compare-ref DIR`` the script runs itself ``--rounds`` times with the code of DIR (``PYTHONPATH=DIR``) and with
this checkout, alternately, and prints the medians and the ratio this / ref of every stage, so both are measured
under the same load.

    PYTHONPATH=$PWD .venv/bin/python benchmarks/ingest_stages.py [--pcap FILE] [--seconds 4] [--passes 3]
    ... benchmarks/ingest_stages.py --compare-ref /path/to/other/checkout --rounds 3
    ... benchmarks/ingest_stages.py --sensors 4 --seconds 10 --rounds 3
    ... benchmarks/ingest_stages.py --sensors 4 --seconds 10 --rounds 3 --wake-ms 2,5,10

With ``--wake-ms`` the variants are the service's ``wake_interval_ms`` values instead of the thread layouts.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

REPO = Path(__file__).resolve().parents[1]
FIXTURE = REPO / "tests" / "fixtures" / "hesai" / "qt128" / "qt128_dual_2scans.pcap"
STAGES = ("read", "replay", "decode", "message", "service", "paced")


def default_pcap() -> Path:
    """The capacity benchmark's first office recording if generated (a dual-return QT128, 12 people), else the
    real two-turn capture of the test fixtures."""
    cache = Path(os.environ.get("SPBTRACK_CACHE_DIR", Path.home() / ".cache" / "spbtrack"))
    for scene in sorted((cache / "capacity").glob("office-dual-*")):
        pcap = scene / "pcap" / "qt_west.pcap"
        if pcap.is_file():
            return pcap
    return FIXTURE


def head_of_capture(src: Path, seconds: float, out: Path) -> int:
    """Copy the records of the first ``seconds`` of a classic pcap to ``out`` byte for byte; returns the count."""
    import struct

    data = src.read_bytes()
    endian = "<" if data[:4] in (b"\xd4\xc3\xb2\xa1", b"\x4d\x3c\xb2\xa1") else ">"
    nano = data[:4] in (b"\x4d\x3c\xb2\xa1", b"\xa1\xb2\x3c\x4d")
    pos, n, first = 24, 0, None
    rec = struct.Struct(endian + "IIII")
    while pos + 16 <= len(data):
        ts_s, ts_frac, incl, _ = rec.unpack_from(data, pos)
        t = ts_s + ts_frac * (1e-9 if nano else 1e-6)
        first = t if first is None else first
        if t - first > seconds or pos + 16 + incl > len(data):
            break
        pos += 16 + incl
        n += 1
    out.write_bytes(data[:pos])
    return n


def _best(fn: Callable[[], object], passes: int) -> float:
    best = float("inf")
    for _ in range(passes):
        t0 = time.thread_time()
        fn()
        best = min(best, time.thread_time() - t0)
    return best


def measure(pcap: Path, passes: int, default_malloc: bool = False) -> dict[str, float]:
    """CPU ms per frame of every stage on ``pcap`` (already cut to length), with the code on ``sys.path``.

    As the ingest command does at start, the process first keeps its freed memory (``services.ingestor.memory``)
    if the checkout has that and ``default_malloc`` is False.
    """
    try:
        from services.ingestor.memory import keep_freed_memory
    except ImportError:  # a checkout without it
        kept = False
    else:
        kept = False if default_malloc else keep_freed_memory()
    import numpy as np

    from services.ingestor import sources
    from services.ingestor.pipeline import Ingestor, IngestorConfig
    from services.ingestor.service import IngestService, IngestServiceConfig, PipelineOptions, ingestor_config
    from shared.codec import encode
    from shared.config import MetricsConfig, PcapSource, SensorConfig, SiteConfig
    from shared.hesai.pcap import PcapReader
    from shared.messages import PointFrame
    from shared.transport_memory import MemoryBus, MemoryTransport

    sensor = SensorConfig(id="qt", model="qt128", clock="sensor", source=PcapSource(path=pcap, speed=0.0))
    opts = PipelineOptions()
    cfg: IngestorConfig = ingestor_config(sensor, opts)
    bursts = getattr(sources, "replay_pcap_bursts", None)  # this checkout's replay source, if it has one

    def read() -> None:
        for _rec in PcapReader(pcap):
            pass

    def replay() -> None:
        if bursts is not None:
            for _b in bursts(pcap, speed=0.0):
                pass
        else:
            for _d in sources.replay_pcap(pcap, speed=0.0):
                pass

    records = [(d.payload, d.recv_ns) for d in sources.replay_pcap(pcap, speed=0.0)]
    frames_out: list[Any] = []

    def decode() -> None:
        ing = Ingestor(cfg)
        out = []
        if bursts is not None:  # the service feeds the replay's bursts
            b = sources.REPLAY_MAX_BURST
            for i in range(0, len(records), b):
                chunk = records[i : i + b]
                out += ing.feed_many([p for p, _ in chunk], [r for _, r in chunk])
        else:  # the service fed one datagram at a time
            for payload, recv in records:
                out += ing.feed(payload, recv)
        out += ing.flush()
        frames_out[:] = out

    decode()  # warm the decoder's tables; keeps the frames for the message stage
    n_frames = len(frames_out)

    def message() -> None:
        for k, f in enumerate(frames_out):
            msg = PointFrame(
                site="bench", sensor="qt", seq=k, stamp_ns=f.stamp_ns, received_ns=f.received_ns, replay=f.replay,
                clock=f.clock, model="qt128", points=f.points, time_offset_ns=f.time_offset_ns, ring=f.ring,
                return_id=f.return_index,
            )  # fmt: skip
            encode(msg)

    out = {name: _best(fn, passes) * 1e3 / n_frames for name, fn in
           (("read", read), ("replay", replay), ("decode", decode), ("message", message))}  # fmt: skip

    def run_service(speed: float) -> tuple[float, int]:
        bus = MemoryBus()
        site = SiteConfig(
            site="bench", sensors=[sensor.model_copy(update={"source": PcapSource(path=pcap, speed=speed)})]
        )
        scfg = IngestServiceConfig(metrics=MetricsConfig(enabled=False), instance="bench", exit_at_end=True)
        with MemoryTransport(bus) as sub_t, MemoryTransport(bus) as pub_t:
            sub = sub_t.subscribe("spb/bench/qt/points", "ring", 4)
            service = IngestService(scfg, site, pub_t)
            t0 = time.process_time()
            runner = threading.Thread(target=service.run)
            runner.start()
            runner.join()
            spent = time.process_time() - t0
            published = service.states["qt"].frames
            service.close()
            sub.close()
        return spent, published

    runs = [run_service(0.0) for _ in range(passes)]
    out["service"] = min(spent * 1e3 / max(n, 1) for spent, n in runs)
    spent, published = run_service(1.0)
    out["paced"] = spent * 1e3 / max(published, 1)
    out["frames"] = float(n_frames)
    out["kept_freed_memory"] = float(kept)
    out["frames_published"] = float(published)
    out["datagrams"] = float(len(records))
    out["points_per_frame"] = float(np.mean([f.points.shape[0] for f in frames_out])) if frames_out else 0.0
    return out


def sensor_pcaps(n: int) -> list[Path]:
    """N distinct recordings of the capacity benchmark's office scenes (each scene's sensors, scene by scene)."""
    cache = Path(os.environ.get("SPBTRACK_CACHE_DIR", Path.home() / ".cache" / "spbtrack"))
    found = [
        p for scene in sorted((cache / "capacity").glob("office-dual-*")) for p in sorted(scene.glob("pcap/*.pcap"))
    ]
    if len(found) < n:
        raise SystemExit(f"{n} sensors asked, {len(found)} capacity recordings found (run benchmarks/capacity.py)")
    return found[:n]


def _thread_stats(tid: int) -> tuple[float, int] | None:
    """CPU time (user + system, s) and context switches (voluntary + not) of one thread of this process from /proc;
    None once it has gone."""
    try:
        fields = Path(f"/proc/self/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
        status = Path(f"/proc/self/task/{tid}/status").read_text().splitlines()
    except OSError:
        return None
    switches = sum(
        int(line.split()[1]) for line in status if line.endswith(tuple("0123456789")) and "ctxt_switches" in line
    )
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK"), switches


def measure_sensors(pcaps: list[Path], mode: str | int, options: dict[str, Any] | None = None) -> dict[str, float]:
    """One ingest service replaying every file of ``pcaps`` at real time, one pass, with ``replay_threads`` ``mode``
    (and other service ``options``, e.g. ``wake_interval_ms``; the service defaults when None): the process CPU and
    the replay threads' CPU, ms per frame published."""
    from services.ingestor.service import IngestService, IngestServiceConfig
    from shared.config import MetricsConfig, PcapSource, SensorConfig, SiteConfig
    from shared.transport_memory import MemoryBus, MemoryTransport

    sensors = [SensorConfig(id=f"qt{k}", model="qt128", clock="sensor", source=PcapSource(path=p, speed=1.0))
               for k, p in enumerate(pcaps)]  # fmt: skip
    site = SiteConfig(site="bench", sensors=sensors)
    scfg = IngestServiceConfig(
        metrics=MetricsConfig(enabled=False), instance="bench", exit_at_end=True, replay_threads=mode, **(options or {})
    )
    bus = MemoryBus()
    with MemoryTransport(bus) as sub_t, MemoryTransport(bus) as pub_t:
        subs = [sub_t.subscribe(f"spb/bench/{s.id}/points", "ring", 4) for s in sensors]
        service = IngestService(scfg, site, pub_t)
        t0 = time.process_time()
        wall0 = time.monotonic()
        service.start()
        threads_cpu: dict[int, tuple[float, int]] = {}
        stop = service.ctx.stop
        while not stop.wait(0.2):
            for t in service._threads:
                if t.native_id is not None and (c := _thread_stats(t.native_id)) is not None:
                    threads_cpu[t.native_id] = c
            if all(st.ended for st in service.states.values()):
                stop.set()
        service.join()
        spent = time.process_time() - t0
        wall_s = time.monotonic() - wall0
        published = sum(st.frames for st in service.states.values())
        n_threads = len(service._threads)
        service.close()
        for sub in subs:
            sub.close()
    n = max(published, 1)
    return {"process": spent * 1e3 / n, "replay_threads": sum(c for c, _ in threads_cpu.values()) * 1e3 / n,
            "switches": sum(w for _, w in threads_cpu.values()) / n, "wall_s": wall_s, "frames": float(published),
            "threads": float(n_threads)}  # fmt: skip


def main_sensors(args: argparse.Namespace, tmp: Path) -> int:
    """``--sensors N``: both thread layouts in turn (see the module docstring)."""
    heads = []
    for k, src in enumerate(sensor_pcaps(args.sensors)):
        head = tmp / f"head{k}.pcap"
        if args.seconds > 0:
            head_of_capture(src, args.seconds, head)
        else:
            head = src
        heads.append(head)
    measure(heads[0], 1)  # warm the decoder and imports outside the timed runs
    layouts: list[str | int] = [int(x) if x.isdigit() else x for x in args.layouts.split(",")]
    variants: dict[str, tuple[str | int, dict[str, Any] | None]] = {
        (f"{x} threads" if isinstance(x, int) else x): (x, None) for x in layouts
    }
    if args.wake_ms:
        wakes = (float(x) for x in args.wake_ms.split(","))
        variants = {f"wake {w:g} ms": ("per_sensor", {"wake_interval_ms": w}) for w in wakes}
    if args.frame_end_wake:
        variants = {
            f"{layout}, frame end {on}": (layout, {"wake_at_frame_end": on})
            for layout in ("per_sensor", "one")
            for on in ("off", "on")
        }
    names = list(variants)
    runs: dict[str, list[dict[str, float]]] = {m: [] for m in names}
    loads = [_load()]
    for _ in range(args.rounds):
        for m in names:
            runs[m].append(measure_sensors(heads, *variants[m]))
        loads.append(_load())
    print(f"{args.sensors} recordings x {args.seconds:g} s at real time in one ingest process; CPU ms per frame "
          f"published, {args.rounds} alternating rounds")  # fmt: skip
    print(f"  load average before and after each round: {' | '.join(loads)}")
    for key in ("process", "replay_threads", "switches", "wall_s"):
        print(f"  {key}:")
        for m in names:
            vals = [r[key] for r in runs[m]]
            print(f"    {m:12s} median {statistics.median(vals):6.2f}   runs {' '.join(f'{v:.2f}' for v in vals)}"
                  f"   (threads {runs[m][0]['threads']:.0f}, frames {runs[m][0]['frames']:.0f})")  # fmt: skip
        for m in names[1:]:
            ratios = [o[key] / p[key] for p, o in zip(runs[names[0]], runs[m], strict=True)]
            print(f"    {m} / {names[0]} per round: {' '.join(f'{x:.2f}' for x in ratios)}")
    if args.json:
        Path(args.json).write_text(json.dumps({"runs": runs, "load": loads}, indent=2) + "\n")
    return 0


def _run_child(code_dir: Path, args: argparse.Namespace, pcap: Path) -> dict[str, float]:
    env = {**os.environ, "PYTHONPATH": str(code_dir)}
    cmd = [sys.executable, str(Path(__file__).resolve()), "--pcap", str(pcap), "--seconds", "0",
           "--passes", str(args.passes), "--json", "-"]  # fmt: skip
    if args.default_malloc:
        cmd.append("--default-malloc")
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True, cwd=code_dir)
    return dict(json.loads(done.stdout.strip().splitlines()[-1]))


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def main(argv: list[str] | None = None) -> int:
    """Print the figures (one checkout, or two in turn)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pcap", type=Path, default=None, help="recording (default: see above)")
    p.add_argument("--seconds", type=float, default=4.0, help="use the first seconds of it (0 = all of it)")
    p.add_argument("--passes", type=int, default=3, help="timed passes per stage (best is kept)")
    p.add_argument(
        "--default-malloc", action="store_true", help="leave glibc's thresholds alone (the ingest command raises them)"
    )
    p.add_argument("--compare-ref", type=Path, default=None, metavar="DIR", help="also run the code of DIR, in turn")
    p.add_argument("--rounds", type=int, default=3, help="with --compare-ref: runs of each checkout")
    p.add_argument("--sensors", type=int, default=0, help="N recordings at real time in one process (see above)")
    p.add_argument(
        "--frame-end-wake",
        action="store_true",
        help="with --sensors: compare wake_at_frame_end off and on, with either thread layout",
    )
    p.add_argument(
        "--layouts",
        default="per_sensor,one",
        metavar="LIST",
        help="with --sensors: the replay_threads values to compare (comma-separated: per_sensor, one or a number)",
    )
    p.add_argument(
        "--wake-ms",
        default=None,
        metavar="LIST",
        help="with --sensors: compare these wake intervals (ms, comma-separated) instead of the thread layouts",
    )
    p.add_argument("--json", default=None, help="write the figures to this file ('-': print them as JSON)")
    args = p.parse_args(argv)
    src = args.pcap or default_pcap()
    with tempfile.TemporaryDirectory(prefix="spbtrack-ingest-stages-") as tmp:
        if args.sensors > 0:
            return main_sensors(args, Path(tmp))
        pcap = src
        if args.seconds > 0:
            pcap = Path(tmp) / "head.pcap"
            head_of_capture(src, args.seconds, pcap)
        if args.compare_ref is None:
            res: dict[str, Any] = measure(pcap, args.passes, args.default_malloc)
            if args.json == "-":
                print(json.dumps(res))
                return 0
            print(f"{src.name}: {res['frames']:.0f} frames, {res['datagrams']:.0f} datagrams, "
                  f"{res['points_per_frame']:.0f} points/frame; freed memory kept: {bool(res['kept_freed_memory'])}; "
                  f"CPU ms per frame (load {_load()}):")  # fmt: skip
            for name in STAGES:
                print(f"  {name:8s} {res[name]:7.2f}")
        else:
            runs: dict[str, list[dict[str, float]]] = {"ref": [], "this": []}
            loads = [_load()]
            for _ in range(args.rounds):
                runs["ref"].append(_run_child(args.compare_ref.resolve(), args, pcap))
                runs["this"].append(_run_child(REPO, args, pcap))
                loads.append(_load())
            med = {k: {s: statistics.median(r[s] for r in v) for s in STAGES} for k, v in runs.items()}
            res = {"median": med, "runs": runs, "load": loads}
            frames = runs["this"][0]["frames"]
            print(f"{src.name}: {frames:.0f} frames; CPU ms per frame, median of {args.rounds} runs each, "
                  f"alternating (load average before and after each round: {' | '.join(loads)})")  # fmt: skip
            print(f"  {'stage':8s} {'ref':>8s} {'this':>8s} {'this/ref':>9s}   ratios per round")
            for s in STAGES:
                ratios = [t[s] / r[s] for r, t in zip(runs["ref"], runs["this"], strict=True)]
                print(f"  {s:8s} {med['ref'][s]:8.2f} {med['this'][s]:8.2f} {med['this'][s] / med['ref'][s]:9.2f}"
                      f"   {' '.join(f'{x:.2f}' for x in ratios)}")  # fmt: skip
        if args.json and args.json != "-":
            Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
