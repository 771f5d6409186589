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
from services.detector.pillars.infer import Predictor, evaluate_samples, load_weights, save_weights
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
    reid_weight: float = Field(
        0.0,
        ge=0.0,
        description="Weight of the re-ID (supervised contrastive) loss on ROI embeddings; 0 = off. When on, each "
        "batch pairs every frame with another frame of the same recording, both crops centred on one shared person.",
    )
    reid_temperature: float = Field(0.1, gt=0.0, le=10.0, description="Temperature of the contrastive loss.")
    reid_max_gap_frames: int = Field(3, ge=1, description="A partner frame is at most this many frames away.")
    reid_min_hits: int = Field(10, ge=1, description="People with fewer returns take no part in the re-ID loss.")
    init_weights: str | None = Field(
        None, description="Start from these weights (a file of this project's format; new layers stay initialised)."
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
    partners: Sequence[FrameSample] | None = None,
) -> tuple[Batch, list[torch.Tensor], list[torch.Tensor]]:
    """Augmented, cropped training batch, its target boxes and each box's identity label.

    With ``partners`` (one per frame, same recording) every frame is followed by its partner in the batch, both
    crops centred on one person seen in both; the label of a person is ``pair * 1_000_000 + id`` (-1 for people
    pasted in or with fewer than ``reid_min_hits`` returns: they are only negatives).
    """
    pts_list: list[torch.Tensor] = []
    boxes_list: list[torch.Tensor] = []
    labels_list: list[torch.Tensor] = []
    centres: list[np.ndarray] = []
    sensors: list[np.ndarray] = []
    half = cfg.crop_m / 2
    groups: list[list[FrameSample]] = (
        [[f] for f in frames] if partners is None else [[f, p] for f, p in zip(frames, partners, strict=True)]
    )
    for pair, group in enumerate(groups):
        augs = []
        for f in group:
            aug = augment(f, rng, cfg.augment, bank)
            keep = aug.hits >= cfg.min_train_hits
            augs.append(
                type(aug)(aug.points, aug.sensor_xy, aug.boxes[keep], aug.hits[keep], aug.person_ids[keep], aug.source)
            )
        shared: int | None = None
        if len(augs) == 2:
            ok = [set(a.person_ids[(a.hits >= cfg.reid_min_hits) & (a.person_ids >= 0)].tolist()) for a in augs]
            common = sorted(ok[0] & ok[1])
            shared = int(rng.choice(common)) if common else None
        for aug in augs:
            for _ in range(cfg.crops_per_frame if shared is None else 1):
                if shared is None:
                    c = _crop_centre(aug, rng, cfg, cfg.min_train_hits)
                else:
                    b = aug.boxes[int(np.flatnonzero(aug.person_ids == shared)[0])]
                    c = np.asarray(b[:2], dtype=np.float64) + rng.uniform(-0.25, 0.25, 2) * cfg.crop_m
                inside = (np.abs(aug.boxes[:, 0] - c[0]) < half) & (np.abs(aug.boxes[:, 1] - c[1]) < half)
                pts, boxes = crop(aug, c, half)
                ids, hits = aug.person_ids[inside], aug.hits[inside]
                labels = np.where((ids >= 0) & (hits >= cfg.reid_min_hits), pair * 1_000_000 + ids, -1)
                pts_list.append(torch.from_numpy(np.ascontiguousarray(pts)))
                boxes_list.append(torch.from_numpy(np.ascontiguousarray(boxes)))
                labels_list.append(torch.from_numpy(labels.astype(np.int64)))
                centres.append(c)
                sensors.append(aug.sensor_xy)
    batch = Batch.from_frames(pts_list, centres, device, sensors)  # type: ignore[arg-type]
    return batch, boxes_list, labels_list


def reid_loss(
    config: PillarsConfig,
    embedding: torch.Tensor,
    boxes: Sequence[torch.Tensor],
    labels: Sequence[torch.Tensor],
    origins_xy: torch.Tensor,
    temperature: float,
) -> torch.Tensor:
    """Supervised contrastive loss over the ROI embeddings of every labelled person of the batch.

    For each person with another view of itself in the batch, the other views are the positives and every other
    box (people of other pairs included) the negatives.
    """
    embs: list[torch.Tensor] = []
    labs: list[torch.Tensor] = []
    for b, (bx, lab) in enumerate(zip(boxes, labels, strict=True)):
        if len(bx) == 0:
            continue
        e = roi_features(config, embedding[b], bx.to(embedding.device).float(), origins_xy[b], normalise=False)
        embs.append(torch.nn.functional.normalize(e, dim=1, eps=1e-9))
        labs.append(lab.to(embedding.device))
    if not embs:
        return embedding.sum() * 0.0
    z = torch.cat(embs)
    y = torch.cat(labs)
    sim = z @ z.T / temperature
    eye = torch.eye(len(z), dtype=torch.bool, device=z.device)
    pos = (y[:, None] == y[None, :]) & (y[:, None] >= 0) & ~eye
    has_pos = pos.any(dim=1)
    if not has_pos.any():
        return embedding.sum() * 0.0
    logits = sim.masked_fill(eye, float("-inf"))
    log_prob = logits - torch.logsumexp(logits, dim=1, keepdim=True)
    per_anchor = -(log_prob.masked_fill(~pos, 0.0).sum(dim=1) / pos.sum(dim=1).clamp(min=1))
    return per_anchor[has_pos].mean()


def _partners(
    frames: Sequence[FrameSample], idx: Sequence[int], rng: np.random.Generator, gap: int
) -> list[FrameSample]:
    """For each frame index, another frame of the same recording at most ``gap`` frames away (frames of a
    recording are contiguous and in time order in ``frames``)."""
    out: list[FrameSample] = []
    for i in idx:
        cands = [
            j for j in range(max(0, i - gap), min(len(frames), i + gap + 1))
            if j != i and frames[j].source == frames[i].source
        ]  # fmt: skip
        out.append(frames[int(rng.choice(cands))] if cands else frames[i])
    return out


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
    total = torch.zeros_like(net.feature_mean)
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
            emb = roi_features(net.config, out["embedding"][0], boxes, batch.origins_xy[0], normalise=False)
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
    if cfg.init_weights:
        start, _ = load_weights(Path(cfg.init_weights))
        missing, unexpected = net.load_state_dict(start.state_dict(), strict=False)
        if unexpected:
            raise ValueError(f"{cfg.init_weights} has layers this network does not: {unexpected}")
        log(f"initialised from {cfg.init_weights} ({len(missing)} tensors left new)")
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
        parts = {"heatmap": 0.0, "regression": 0.0, "reid": 0.0}
        t0 = time.perf_counter()
        for step in range(steps_per_epoch):
            idx = order[step * cfg.batch_size : (step + 1) * cfg.batch_size]
            partners = (
                _partners(train_frames, idx.tolist(), rng, cfg.reid_max_gap_frames) if cfg.reid_weight > 0 else None
            )
            batch, boxes, labels = make_batch([train_frames[i] for i in idx], rng, cfg, bank, device, partners)
            out = net(batch, ccfg)
            targets = build_targets(ccfg, boxes, batch.origins_xy)
            losses = detection_loss(out, targets)
            if cfg.reid_weight > 0:
                losses["reid"] = reid_loss(
                    ccfg, out["embedding"], boxes, labels, batch.origins_xy, cfg.reid_temperature
                )
                losses["total"] = losses["total"] + cfg.reid_weight * losses["reid"]
            opt.zero_grad(set_to_none=True)
            losses["total"].backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
            opt.step()
            sched.step()
            run_loss += float(losses["total"].detach())
            for k in parts:
                if k in losses:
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
            "loss_reid": parts["reid"] / steps_per_epoch,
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
