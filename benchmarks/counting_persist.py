"""Counting's per-frame CPU with a real SQLite history, on the TrackFrames of the capacity site.

The stream: the capacity benchmark's site for ``--k`` sensors (``benchmarks/capacity.py`` ``capacity_site``: the
office's two door lines and four zones, sensor ``i`` replaying scene ``SEED0 + i // 2``), so ``k / 2`` generated
office scenes of ``--people`` people are seen in one room at once, each looped ``--loops`` times as the live
replay loops them (people jump back to their start at every loop: tracks die and are born, as live). Every 100 ms
the people of every scene that some sensor sees (``>= 10`` returns) become detections (5 cm noise, 10 % misses,
on average ``--clutter`` false boxes a frame at random places in the room), which the real tracker core
(``services.tracker.core.Tracker``, the tracker service's ``indoor`` preset) turns into the site's TrackFrames. The
frames are encoded once, written to a file, and fed by a child process per checkout through the real
``CountingService.handle_frame`` (decode, clock check, counting, persistence) with a real SQLite history (WAL)
in a fresh folder, plus ``tick()`` every frame and ``save_state()`` every ``--state-save-s`` of stamps (the
periodic save, which the fast feed would otherwise skip); stamps are near the host clock, one frame per 100 ms of
stamp, fed as fast as the service takes them.

Printed per checkout and round: CPU ms per frame (``time.process_time`` over the whole stream, so it includes the
periodic saves), ms per frame that produced events, ms per periodic save, the history's size, the line totals
(equal between checkouts when both count the same). With ``--compare-ref DIR`` the same stream is fed through the
code of DIR (``PYTHONPATH=DIR``) in turn with this checkout, ``--rounds`` times, so both see the same machine
load. Also printed: what the per-track memory holds at the end of the stream (tracks kept, how many are still published,
how many never became active, JSON size of the state).

    PYTHONPATH=$PWD SPBTRACK_KIT_DIR=../shared .venv/bin/python benchmarks/counting_persist.py --k 8
    ... benchmarks/counting_persist.py --k 8 --compare-ref /path/to/other/checkout --rounds 3
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if "--feed" not in sys.argv:  # a feeding child runs the code of the checkout on its PYTHONPATH
    sys.path.insert(0, str(REPO))

#: Returns on a person (best sensor) from which the stream has a detection of it.
MIN_HITS = 10
FRAME_NS = 100_000_000


def build_stream(k: int, people: int, scene_s: float, loops: int, clutter: float, seed: int, out: Path) -> Path:
    """Write the TrackFrames of the capacity site (see the module docstring) to ``out``; returns its site file."""
    import msgpack

    from benchmarks.capacity import SEED0, capacity_site, scene
    from services.simulator.groundtruth import load_ground_truth
    from services.tracker.core import Tracker
    from services.tracker.output import track_message
    from services.tracker.service import TrackerServiceConfig
    from shared.codec import encode
    from shared.config import load_site
    from shared.detections import Detections
    from shared.messages import TrackFrame

    site_path = capacity_site(k, people, scene_s, out.parent / "site.yaml")
    site = load_site(site_path)
    truths = [load_ground_truth(scene(SEED0 + j, people, scene_s)) for j in range((k + 1) // 2)]
    room = np.array(next(z.polygon for z in site.zones if z.id == "room"), dtype=np.float64)
    lo, hi = room.min(axis=0), room.max(axis=0)
    rng = np.random.default_rng(seed)
    tracker = Tracker(TrackerServiceConfig().tracker)
    n = min(len(t.frames) for t in truths)
    t0_ns = time.time_ns() - (n * loops + 50) * FRAME_NS
    payloads: list[bytes] = []
    for i in range(n * loops):
        boxes = []
        for gt in truths:
            f = gt.frames[i % n]
            seen = f.visible(MIN_HITS) & (rng.random(len(f.ids)) >= 0.1)
            b = f.boxes[seen].copy()
            b[:, :3] += rng.normal(0.0, 0.05, (len(b), 3))
            boxes.append(b)
        n_fp = rng.poisson(clutter)
        fp = np.zeros((n_fp, 7))
        fp[:, :2] = rng.uniform(lo, hi, (n_fp, 2))
        fp[:, 2:6] = (0.85, 0.5, 0.5, 1.7)
        det_boxes = np.concatenate([*boxes, fp])
        scores = np.concatenate([np.full(len(det_boxes) - n_fp, 0.85), rng.uniform(0.3, 0.7, n_fp)])
        stamp = t0_ns + i * FRAME_NS
        outputs = tracker.step(stamp, Detections(det_boxes, scores))
        tracks = [track_message(o, []) for o in outputs]
        payloads.append(encode(TrackFrame(site=site.site, stamp_ns=stamp, seq=i + 1, tracks=tracks)))
    out.write_bytes(msgpack.packb(payloads))
    return site_path


def feed(stream: Path, site_path: Path, work: Path, state_save_s: float) -> dict[str, Any]:
    """Feed the stream through this interpreter's ``CountingService`` (the child side); returns its figures."""
    import msgpack

    from services.counting.service import CountingService, CountingServiceConfig
    from shared.config import MetricsConfig, load_site
    from shared.transport_memory import MemoryBus, MemoryTransport

    payloads: list[bytes] = msgpack.unpackb(stream.read_bytes())
    site = load_site(site_path)
    cfg = CountingServiceConfig.model_validate(
        {
            "sites": [],
            "state_path": str(work / "state.json"),
            "history_path": str(work / "history.sqlite"),
            "metrics": MetricsConfig(enabled=False),
            "api": {"enabled": False},
            "state_save_s": state_save_s,
        }
    )
    svc = CountingService(cfg, [site], MemoryTransport(MemoryBus()))
    # The stream is fed faster than real time: the periodic save is made every state_save_s of stamps here.
    save_every = max(1, round(state_save_s * 1e9 / FRAME_NS))
    from shared.codec import decode, encode
    from shared.messages import TrackFrame

    frames = [decode(p, TrackFrame) for p in payloads]
    shift = time.time_ns() - (frames[0].stamp_ns + len(frames) * FRAME_NS)  # the stream lies in the recent past
    shifted = [encode(f.model_copy(update={"stamp_ns": f.stamp_ns + shift})) for f in frames]
    received = [f.stamp_ns + shift + 30_000_000 for f in frames]
    event_cpu = save_cpu = 0.0
    saves = 0
    event_frames = 0
    events = 0
    c0 = time.process_time()
    for i, (payload, received_ns) in enumerate(zip(shifted, received, strict=True)):
        e0 = time.process_time()
        got = svc.handle_frame(payload, received_ns=received_ns)
        svc.tick()
        if (i + 1) % save_every == 0:
            s0 = time.process_time()
            svc.save_state()
            save_cpu += time.process_time() - s0
            saves += 1
        if got:
            event_cpu += time.process_time() - e0
            event_frames += 1
            events += len(got)
    cpu = time.process_time() - c0
    counter = svc.counters[site.site]
    state = counter.state_dict()
    published = {t.id for t in frames[-1].tracks}
    tracks = state["tracks"]
    never_active = sum(1 for m in tracks.values() if m["active"] is None)
    totals = svc.counts()["sites"][site.site]["lines"]
    svc.save_state()
    svc.close()
    history_b = sum(f.stat().st_size for f in work.glob("history.sqlite*"))
    return {
        "frames": len(payloads),
        "cpu_ms_per_frame": 1000.0 * cpu / len(payloads),
        "event_frames": event_frames,
        "events": events,
        "ms_per_event_frame": 1000.0 * event_cpu / max(1, event_frames),
        "ms_per_save": 1000.0 * save_cpu / max(1, saves),
        "tracks_kept": len(tracks),
        "tracks_published": len(published & {int(t) for t in tracks}),
        "tracks_never_active": never_active,
        "state_json_b": len(json.dumps(state)),
        "history_b": history_b,
        "lines": totals,
    }


def run_child(code: Path, stream: Path, site_path: Path, state_save_s: float) -> dict[str, Any]:
    """Run :func:`feed` in a child process with the code of ``code``."""
    with tempfile.TemporaryDirectory(prefix="spb-countbench-") as tmp:
        env = {**os.environ, "PYTHONPATH": str(code)}
        cmd = [sys.executable, str(Path(__file__).resolve()), "--feed", str(stream), str(site_path), tmp]
        cmd += ["--state-save-s", f"{state_save_s:g}"]
        out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True, cwd=code)
        result: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
        return result


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--k", type=int, default=8, help="sensors of the capacity site (k/2 scenes at once; default 8)")
    ap.add_argument("--people", type=int, default=12, help="people in each generated scene (default 12)")
    ap.add_argument("--scene-s", type=float, default=20.0, help="length of each looped recording, s (default 20)")
    ap.add_argument("--loops", type=int, default=3, help="times each recording is looped (default 3)")
    ap.add_argument("--clutter", type=float, default=1.0, help="false detections per frame, mean (default 1)")
    ap.add_argument("--seed", type=int, default=5, help="seed of the detection noise (default 5)")
    ap.add_argument(
        "--state-save-s", type=float, default=1.0, help="periodic state save, s of stamps (default 1, the config's)"
    )
    ap.add_argument("--compare-ref", type=Path, default=None, metavar="DIR", help="also feed through DIR's code")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of each checkout (default 3)")
    ap.add_argument("--feed", nargs=3, metavar=("STREAM", "SITE", "WORK"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.feed:
        print(json.dumps(feed(Path(args.feed[0]), Path(args.feed[1]), Path(args.feed[2]), args.state_save_s)))
        return 0
    with tempfile.TemporaryDirectory(prefix="spb-countstream-") as tmp:
        stream = Path(tmp) / "frames.msgpack"
        c0 = time.process_time()
        site_path = build_stream(args.k, args.people, args.scene_s, args.loops, args.clutter, args.seed, stream)
        print(f"stream: k={args.k}, {args.loops} loops, built in {time.process_time() - c0:.1f} s CPU", flush=True)
        checkouts = [("this", REPO)]
        if args.compare_ref is not None:
            checkouts = [("ref", args.compare_ref.resolve()), *checkouts]
        results: dict[str, list[dict[str, Any]]] = {name: [] for name, _ in checkouts}
        for r in range(args.rounds):
            for name, code in checkouts:
                res = run_child(code, stream, site_path, args.state_save_s)
                results[name].append(res)
                print(
                    f"round {r + 1} {name:>4}: {res['cpu_ms_per_frame']:.3f} ms/frame, "
                    f"{res['ms_per_event_frame']:.3f} ms/event frame ({res['event_frames']} of {res['frames']} "
                    f"frames, {res['events']} events), {res['ms_per_save']:.2f} ms/periodic save, "
                    f"history {res['history_b'] / 1e3:.0f} kB, "
                    f"lines {json.dumps(res['lines'], sort_keys=True)}  load {os.getloadavg()[0]:.2f}",
                    flush=True,
                )
        last = results["this"][-1]
        print(
            f"per-track memory at the end: {last['tracks_kept']} tracks kept, {last['tracks_published']} still "
            f"published, {last['tracks_never_active']} never active; state JSON {last['state_json_b'] / 1e3:.1f} kB"
        )
        for name, rows in results.items():
            ms = sorted(x["cpu_ms_per_frame"] for x in rows)
            ev = sorted(x["ms_per_event_frame"] for x in rows)
            print(f"{name:>4}: median {ms[len(ms) // 2]:.3f} ms/frame, {ev[len(ev) // 2]:.3f} ms/event frame")
        if "ref" in results:
            ref = sorted(x["cpu_ms_per_frame"] for x in results["ref"])[len(results["ref"]) // 2]
            this = sorted(x["cpu_ms_per_frame"] for x in results["this"])[len(results["this"]) // 2]
            print(f"this / ref: {this / ref:.2f} of the CPU per frame")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
