"""Decoder throughput on one core, as a multiple of the QT128's real-time packet rate (dual return: 9,000 pkt/s).

Feeds the real QT128 capture (1,800 dual-return packets, two turns) through the pure pipeline (decode + frame
assembly + stamping) again and again and reports the best of several timed passes, so other load on the machine
inflates the figure as little as possible (the time is this thread's CPU time). Also reports the decoder alone
and the XT32 / QT64 captures.

    .venv/bin/python benchmarks/ingest_decode.py [--passes 30] [--batch 512] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from services.ingestor.pipeline import Ingestor, IngestorConfig  # noqa: E402
from shared.hesai.decoder import DecoderConfig, HesaiDecoder  # noqa: E402
from shared.hesai.pcap import read_udp_payloads  # noqa: E402

FIX = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "hesai"
CAPTURES = {"qt128": "qt128/qt128_dual_2scans.pcap", "xt32": "xt32/xt32.pcap", "qt64": "qt64/qt64.pcap"}


def _best(fn: object, passes: int) -> float:
    """Best CPU time of this thread over ``passes`` calls: on a shared machine wall time also counts the
    time other processes hold the core, CPU time does not."""
    best = float("inf")
    for _ in range(passes):
        t0 = time.thread_time()
        fn()  # type: ignore[operator]
        best = min(best, time.thread_time() - t0)
    return best


def measure(model: str, passes: int, batch: int) -> dict[str, float]:
    """Packets per second through the pipeline and through the decoder alone, best of ``passes``."""
    payloads, stamps = read_udp_payloads(FIX / CAPTURES[model])
    # the sensor's real-time packet rate, from the capture itself (QT128 dual return: 9,000 pkt/s)
    real_time_pps = (len(payloads) - 1) / ((stamps[-1] - stamps[0]) / 1e9)
    cfg = IngestorConfig(decoder=DecoderConfig(model=model), batch_packets=batch)
    decoder = HesaiDecoder(cfg.decoder)
    frames_out = []

    def pipeline() -> None:
        ing = Ingestor(cfg, decoder=decoder)
        frames_out.append(len(ing.feed_many(payloads, stamps) + ing.flush()))

    def decode_only() -> None:
        for i in range(0, len(payloads), batch):
            decoder.decode(payloads[i : i + batch], stamps[i : i + batch])

    pipeline()  # warm the caches (trig tables, templates)
    t_pipe = _best(pipeline, passes)
    t_dec = _best(decode_only, passes)
    n = len(payloads)
    return {
        "packets": n,
        "pipeline_pps": n / t_pipe,
        "decode_pps": n / t_dec,
        "real_time_pps": real_time_pps,
        "pipeline_x_realtime": n / t_pipe / real_time_pps,
        "decode_x_realtime": n / t_dec / real_time_pps,
    }


def main(argv: list[str] | None = None) -> int:
    """Print the figures (and optionally write them as JSON)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--passes", type=int, default=30, help="timed passes per figure (best is kept)")
    p.add_argument("--batch", type=int, default=512, help="datagrams decoded together")
    p.add_argument("--json", type=Path, help="write the figures here")
    args = p.parse_args(argv)
    results = {}
    for model in CAPTURES:
        r = measure(model, args.passes, args.batch)
        results[model] = r
        print(
            f"{model:6s} pipeline {r['pipeline_pps']:9.0f} pkt/s = {r['pipeline_x_realtime']:5.1f}x real time | "
            f"decode only {r['decode_pps']:9.0f} pkt/s = {r['decode_x_realtime']:5.1f}x  "
            f"(sensor {r['real_time_pps']:.0f} pkt/s, batch {args.batch}, 1 core)"
        )
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
