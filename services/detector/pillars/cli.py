"""``spbtrack train-detector``: train the pillar person detector on simulated QT128 scenes.

Renders (or reads from the cache) the training sources (every scene x training seed, each with its own population
and a sensor at a jittered height, tilt and heading) and the validation sources (other seeds), then trains with
shuffled batches across sources, validating AP each epoch. Running the same command again resumes from
``<out>/last.pt``. ``--export`` copies the best weights to a file (the shipped model is produced this way).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import yaml

DEFAULT_SCENES = ("office", "lobby", "corridor")


def _load_overrides(path: str | None) -> dict[str, Any]:
    if not path:
        return {}
    doc = yaml.safe_load(Path(path).read_text())
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: expected a mapping of TrainConfig fields")
    return doc


def run_train(args: argparse.Namespace) -> int:
    """Entry point of ``spbtrack train-detector``."""
    import torch

    from services.detector.pillars.data import FrameSample, default_sources, load_or_render
    from services.detector.pillars.train import TrainConfig, train

    try:
        overrides = _load_overrides(args.config)
        for key in ("epochs", "batch_size", "threads", "device", "max_minutes", "learning_rate"):
            value = getattr(args, key)
            if value is not None:
                overrides[key] = value
        cfg = TrainConfig.model_validate(overrides)
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    torch.set_num_threads(cfg.threads)
    scenes = tuple(args.scenes.split(",")) if args.scenes else DEFAULT_SCENES
    cache = Path(args.cache_dir) if args.cache_dir else None
    train_src = default_sources(range(args.train_seeds), args.frames_per_source, scenes, args.domain_randomise)
    val_src = default_sources(range(1000, 1000 + args.val_seeds), args.val_frames_per_source, scenes)
    t0 = time.perf_counter()
    train_frames: list[FrameSample] = []
    val_frames: list[FrameSample] = []
    for i, src in enumerate(train_src + val_src):
        frames = load_or_render(src, cache)
        (train_frames if i < len(train_src) else val_frames).extend(frames)
        print(f"\rdata: {i + 1}/{len(train_src) + len(val_src)} sources ({time.perf_counter() - t0:.0f} s)",
              end="", file=sys.stderr, flush=True)  # fmt: skip
    print(file=sys.stderr)
    if args.render_only:
        print(f"rendered {len(train_frames)} training and {len(val_frames)} validation frames")
        return 0
    print(f"{len(train_frames)} training frames from {len(train_src)} sources, {len(val_frames)} validation frames")
    out = Path(args.out)
    result = train(cfg, train_frames, val_frames, out)
    (out / "history.json").write_text(json.dumps(result["history"], indent=2) + "\n")
    (out / "train_config.json").write_text(cfg.model_dump_json(indent=2) + "\n")
    print(f"best validation AP@0.5m {result['best_ap']:.4f}; weights in {out / 'best.pt'}")
    if args.export:
        shutil.copyfile(out / "best.pt", args.export)
        print(f"exported {args.export}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``train-detector``."""
    p = subparsers.add_parser(
        "train-detector",
        help="train the pillar person detector on simulated scenes (resumes from <out>/last.pt)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", required=True, help="output folder (checkpoints, best.pt, history.json)")
    p.add_argument("--config", default=None, help="YAML file of TrainConfig fields (network, augment, ...)")
    p.add_argument("--cache-dir", default=None, help="folder caching the rendered frames (.npz per source)")
    p.add_argument("--scenes", default=None, help=f"comma-separated scenes (default {','.join(DEFAULT_SCENES)})")
    p.add_argument("--train-seeds", type=int, default=10, help="training seeds per scene (seeds 0..N-1)")
    p.add_argument(
        "--domain-randomise",
        action="store_true",
        help="training sensors at 1.5-4 m, pitch 0-30 deg, every other source with the noise fitted to the real "
        "QT128 (validation sources stay as they were); pair with the augmentation in a --config file",
    )
    p.add_argument("--val-seeds", type=int, default=3, help="validation seeds per scene (seeds 1000..)")
    p.add_argument("--frames-per-source", type=int, default=20, help="frames rendered per training source")
    p.add_argument("--val-frames-per-source", type=int, default=10, help="frames rendered per validation source")
    p.add_argument("--epochs", type=int, default=None, help="epochs (overrides the config)")
    p.add_argument("--batch-size", type=int, default=None, help="frames per step (overrides the config)")
    p.add_argument("--learning-rate", type=float, default=None, help="peak learning rate (overrides the config)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (overrides the config)")
    p.add_argument("--device", default=None, help="torch device, e.g. cpu or cuda (overrides the config)")
    p.add_argument("--max-minutes", type=float, default=None, help="wall-time budget; resume to continue")
    p.add_argument("--render-only", action="store_true", help="render the data into the cache and stop")
    p.add_argument("--export", default=None, help="copy the best weights to this file at the end")
    p.set_defaults(func=run_train)
