"""Codec and transport figures: encode/decode of a 115k x 4 float32 PointFrame, and pub/sub throughput of such
frames through a Zenoh router on loopback (separate sessions, as the services use it).

Run: ``.venv/bin/python benchmarks/transport_bench.py [--frames 300]``. Prints one line per figure; the baseline in
the same run is a list-of-floats msgpack encoding (what the codec avoids).
"""

from __future__ import annotations

import argparse
import statistics
import threading
import time

import msgpack
import numpy as np

from shared import keys
from shared.codec import decode, encode
from shared.config import TransportConfig
from shared.messages import PointFrame
from shared.transport import open_router, open_transport, router_locators


def timeit(fn, repeat: int) -> float:  # type: ignore[no-untyped-def]
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--points", type=int, default=115_000)
    args = ap.parse_args()
    pts = np.random.default_rng(0).normal(size=(args.points, 4)).astype(np.float32)
    msg = PointFrame(site="hq", sensor="s1", seq=0, stamp_ns=1, received_ns=1, model="qt128", points=pts)
    payload = encode(msg)
    enc_ms = timeit(lambda: encode(msg), 50)
    dec_ms = timeit(lambda: decode(payload, PointFrame), 50)
    lst = pts.tolist()
    base_enc_ms = timeit(lambda: msgpack.packb(lst), 3)
    print(
        f"PointFrame {args.points}x4 float32: {len(payload) / 1e6:.2f} MB, encode {enc_ms:.2f} ms, "
        f"decode {dec_ms:.2f} ms (validation included)"
    )
    print(f"baseline list-of-floats msgpack encode: {base_enc_ms:.1f} ms ({base_enc_ms / enc_ms:.0f}x slower)")

    for shm in (False, True):
        with open_router(["tcp/127.0.0.1:0"]) as r:
            ep = router_locators(r)[0]
            cfg = TransportConfig(mode="client", connect=[ep], shared_memory=shm)
            with open_transport(cfg) as a, open_transport(cfg) as b:
                sub = b.subscribe(keys.points_key("hq", "s1"), channel="fifo", capacity=args.frames + 10)
                time.sleep(0.3)
                pub = a.publisher(keys.points_key("hq", "s1"), congestion="block")
                got = 0
                done = threading.Event()

                def consume(sub=sub, done=done) -> None:  # type: ignore[no-untyped-def]
                    nonlocal got
                    while got < args.frames:
                        s = sub.recv(timeout_s=5.0)
                        if s is None:
                            break
                        decode(s.payload, PointFrame)
                        got += 1
                    done.set()

                th = threading.Thread(target=consume)
                th.start()
                t0 = time.perf_counter()
                for _ in range(args.frames):
                    pub.put(encode(msg))
                done.wait(30)
                dt = time.perf_counter() - t0
                th.join()
                print(
                    f"pub/sub through a router (shared memory {'on' if shm else 'off'}): {got}/{args.frames} "
                    f"frames in {dt:.2f} s = {got / dt:.0f} frames/s ({got * len(payload) / dt / 1e6:.0f} MB/s), "
                    f"encode and decode included, dropped {sub.dropped}"
                )


if __name__ == "__main__":
    main()
