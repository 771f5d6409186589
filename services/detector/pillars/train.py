"""Training the pillar detector on simulated scenes: shuffled batches across sources, crops, checkpoints, resume.

Each epoch visits every training frame once in a random order (frames of all scenes, seeds and sensors mixed in each
batch). A frame is augmented (copy-paste of people from other frames, rotation, flip, scale, point dropout) and a
square crop is taken, centred near a random person most of the time; the network is fully convolutional, so it
trains on crops and runs on the full grid. After each epoch the validation frames (seeds never used in training)
are scored on the full grid (AP by BEV centre distance 0.5 m) and ``last.pt`` (model, optimiser, epoch, history) is
written; ``best.pt`` keeps the weights of the best validation AP. A run started again in the same output folder
resumes from ``last.pt``.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from services.detector.pillars.config import PillarsConfig
from services.detector.pillars.data import (
    AugmentConfig,
    FrameSample,
    PersonPatch,
    augment,
    crop,
    person_bank,
)
from services.detector.pillars.infer import Predictor, evaluate_samples, save_weights
from services.detector.pillars.model import Batch, PillarNet, build_targets, detection_loss, roi_features


class TrainConfig(BaseModel):
    """Options of a training run."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    epochs: int = Field(10, ge=1, le=10000, description="Passes over the training frames.")
    batch_size: int = Field(4, ge=1, le=256, description="Frames per optimiser step.")
    crops_per_frame: int = Field(1, ge=1, le=16, description="Crops drawn from each (augmented) frame per visit.")
    learning_rate: float = Field(2e-3, gt=0.0, le=1.0, description="Peak Adam learning rate (one-cycle schedule).")
    weight_decay: float = Field(1e-4, ge=0.0, le=1.0, description="AdamW weight decay.")
    crop_m: float = Field(12.8, gt=1.0, le=200.0, description="Side of the square training crop, m.")
    person_centred_crop_probability: float = Field(
        0.8, ge=0.0, le=1.0, description="Chance that a crop is centred near a person (else near the sensor)."
    )
    min_train_hits: int = Field(3, ge=0, description="People with fewer returns are not training targets.")
    min_eval_hits: int = Field(10, ge=0, description="People with fewer returns are ignored by the validation AP.")
    threads: int = Field(1, ge=1, le=64, description="torch CPU threads.")
    device: str = Field("cpu", description="torch device (cpu, cuda, cuda:1, ...).")
    seed: int = Field(0, ge=0, description="Seed of shuffling, augmentation and initialisation.")
    max_minutes: float = Field(
        0.0, ge=0.0, description="Stop (after checkpointing) once this much wall time has passed; 0 = no limit."
    )
    augment: AugmentConfig = Field(default_factory=AugmentConfig, description="Augmentation.")
    network: PillarsConfig = Field(default_factory=PillarsConfig, description="The network and its BEV grid.")


class _Progress:
    """A one-line text progress bar (stderr) with a running loss."""

    def __init__(self, total: int, label: str, stream: TextIO | None) -> None:
        self.total, self.label, self.stream = max(total, 1), label, stream
        self.t0 = time.perf_counter()
        self._last = 0.0

    def update(self, done: int, loss: float) -> None:
        if self.stream is None:
            return
        now = time.perf_counter()
        if now - self._last < 0.5 and done < self.total:
            return
        self._last = now
        frac = done / self.total
        bar = "#" * int(30 * frac)
        eta = (now - self.t0) / max(frac, 1e-9) * (1 - frac)
        self.stream.write(f"\r{self.label} [{bar:<30}] {done}/{self.total} loss {loss:.4f} eta {eta:5.0f}s")
        if done >= self.total:
            self.stream.write("\n")
        self.stream.flush()


def _crop_centre(frame: FrameSample, rng: np.random.Generator, cfg: TrainConfig, min_hits: int) -> np.ndarray:
    visible = np.flatnonzero(frame.hits >= min_hits)
    if len(visible) and rng.random() < cfg.person_centred_crop_probability:
        b = frame.boxes[int(rng.choice(visible))]
        return np.asarray(b[:2], dtype=np.float64) + rng.uniform(-0.35, 0.35, 2) * cfg.crop_m
    return np.asarray(frame.sensor_xy, dtype=np.float64) + rng.uniform(-0.4, 0.4, 2) * cfg.crop_m


def make_batch(
    frames: Sequence[FrameSample],
    rng: np.random.Generator,
    cfg: TrainConfig,
    bank: Sequence[PersonPatch],
    device: torch.device,
) -> tuple[Batch, list[torch.Tensor]]:
    """Augmented, cropped training batch and its target boxes."""
    pts_list: list[torch.Tensor] = []
    boxes_list: list[torch.Tensor] = []
    centres: list[np.ndarray] = []
    sensors: list[np.ndarray] = []
    half = cfg.crop_m / 2
    for f in frames:
        aug = augment(f, rng, cfg.augment, bank)
        keep = aug.hits >= cfg.min_train_hits
        aug = type(aug)(aug.points, aug.sensor_xy, aug.boxes[keep], aug.hits[keep], aug.person_ids[keep], aug.source)
        for _ in range(cfg.crops_per_frame):
            c = _crop_centre(aug, rng, cfg, cfg.min_train_hits)
            pts, boxes = crop(aug, c, half)
            pts_list.append(torch.from_numpy(np.ascontiguousarray(pts)))
            boxes_list.append(torch.from_numpy(np.ascontiguousarray(boxes)))
            centres.append(c)
            sensors.append(aug.sensor_xy)
    batch = Batch.from_frames(pts_list, centres, device, sensors)  # type: ignore[arg-type]
    return batch, boxes_list


def crop_config(cfg: TrainConfig) -> PillarsConfig:
    """The network config with the grid replaced by the training crop."""
    half = cfg.crop_m / 2
    return cfg.network.model_copy(update={"grid_min_m": (-half, -half), "grid_max_m": (half, half)})


def _validation_ap(net: PillarNet, frames: Sequence[FrameSample], min_hits: int) -> tuple[float, dict[str, Any]]:
    predictor = Predictor(net)

    def run(f: FrameSample) -> tuple[np.ndarray, np.ndarray]:
        r = predictor(f.points, (float(f.sensor_xy[0]), float(f.sensor_xy[1])))
        return r.boxes, r.scores

    res = evaluate_samples(run, frames, min_hits)
    return res.ap, {"ap": res.ap, "best_f1": res.best_f1.__dict__, "n_gt": res.n_gt}


def feature_mean(net: PillarNet, frames: Sequence[FrameSample], min_hits: int) -> torch.Tensor:
    """The average raw ROI embedding of the visible people of ``frames`` (full grid)."""
    dev = next(net.parameters()).device
    total = torch.zeros(net.config.feature_channels, device=dev)
    n = 0
    net.eval()
    with torch.inference_mode():
        for f in frames:
            seen = f.hits >= min_hits
            if not seen.any():
                continue
            batch = Batch.from_frames([torch.from_numpy(f.points)], [f.sensor_xy.tolist()], dev)
            out = net(batch)
            boxes = torch.from_numpy(f.boxes[seen]).to(dev)
            emb = roi_features(net.config, out["features"][0], boxes, batch.origins_xy[0], normalise=False)
            total += emb.sum(dim=0)
            n += len(emb)
    return total / max(n, 1)


def train(
    cfg: TrainConfig,
    train_frames: Sequence[FrameSample],
    val_frames: Sequence[FrameSample],
    out_dir: Path,
    progress: TextIO | None = sys.stderr,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Train (or resume from ``out_dir/last.pt``); returns the history and the best validation AP.

    Writes ``out_dir/last.pt`` (resumable checkpoint) after every epoch and ``out_dir/best.pt`` (weights only,
    the format of :func:`~services.detector.pillars.infer.save_weights`) when validation AP improves.
    """
    if not train_frames:
        raise ValueError("no training frames")
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    device = torch.device(cfg.device)
    net = PillarNet(cfg.network).to(device)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.learning_rate, weight_decay=cfg.weight_decay)
    steps_per_epoch = math.ceil(len(train_frames) / cfg.batch_size)
    start_epoch = 0
    history: list[dict[str, Any]] = []
    best_ap = -1.0
    last = out_dir / "last.pt"
    if last.is_file():
        ckpt = torch.load(last, map_location=device, weights_only=True)
        net.load_state_dict(ckpt["model"])
        opt.load_state_dict(ckpt["optimizer"])
        start_epoch = int(ckpt["epoch"])
        history = list(ckpt["history"])
        best_ap = float(ckpt["best_ap"])
        log(f"resumed from {last} at epoch {start_epoch}")
    # The one-cycle schedule spans cfg.epochs (which may have grown since the checkpoint): it is rebuilt at the
    # resumed step rather than restored.
    total_steps = max(cfg.epochs, start_epoch + 1) * steps_per_epoch
    done_steps = min(start_epoch * steps_per_epoch, total_steps - 1)
    if done_steps:
        for group in opt.param_groups:
            group.setdefault("initial_lr", cfg.learning_rate / 25.0)
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=cfg.learning_rate, total_steps=total_steps, pct_start=0.15, last_epoch=done_steps - 1
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    bank = person_bank(train_frames)
    ccfg = crop_config(cfg)
    t_start = time.perf_counter()
    for epoch in range(start_epoch, cfg.epochs):
        rng = np.random.default_rng([cfg.seed, epoch])
        order = rng.permutation(len(train_frames))
        net.train()
        bar = _Progress(steps_per_epoch, f"epoch {epoch + 1}/{cfg.epochs}", progress)
        run_loss = 0.0
        parts = {"heatmap": 0.0, "regression": 0.0}
        t0 = time.perf_counter()
        for step in range(steps_per_epoch):
            idx = order[step * cfg.batch_size : (step + 1) * cfg.batch_size]
            batch, boxes = make_batch([train_frames[i] for i in idx], rng, cfg, bank, device)
            out = net(batch, ccfg)
            targets = build_targets(ccfg, boxes, batch.origins_xy)
            losses = detection_loss(out, targets)
            opt.zero_grad(set_to_none=True)
            losses["total"].backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
            opt.step()
            sched.step()
            run_loss += float(losses["total"].detach())
            for k in parts:
                parts[k] += float(losses[k].detach())
            bar.update(step + 1, run_loss / (step + 1))
        train_s = time.perf_counter() - t0
        net.eval()
        ap, val = _validation_ap(net, val_frames, cfg.min_eval_hits) if val_frames else (0.0, {})
        record = {
            "epoch": epoch + 1,
            "loss": run_loss / steps_per_epoch,
            "loss_heatmap": parts["heatmap"] / steps_per_epoch,
            "loss_regression": parts["regression"] / steps_per_epoch,
            "val_ap": ap,
            "train_s": train_s,
            "val": val,
        }
        history.append(record)
        log(f"epoch {epoch + 1}: loss {record['loss']:.4f} val AP@0.5m {ap:.4f} ({train_s:.0f} s)")
        if ap > best_ap:
            best_ap = ap
            net.feature_mean.copy_(feature_mean(net, train_frames[:: max(1, len(train_frames) // 60)], 10))
            save_weights(out_dir / "best.pt", net, {"epoch": epoch + 1, "val_ap": ap})
        torch.save(
            {
                "model": net.state_dict(),
                "optimizer": opt.state_dict(),
                "epoch": epoch + 1,
                "history": history,
                "best_ap": best_ap,
            },
            out_dir / "last.pt.tmp",
        )
        (out_dir / "last.pt.tmp").replace(last)
        if cfg.max_minutes and (time.perf_counter() - t_start) / 60.0 >= cfg.max_minutes:
            log(f"stopping after epoch {epoch + 1}: the {cfg.max_minutes:g} min budget is used (resume to go on)")
            break
    return {"history": history, "best_ap": best_ap}
