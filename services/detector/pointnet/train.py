"""Training the cluster classifier on simulated frames: candidates, labels, training loop, score fusion.

Data: the geometric detector runs on simulated frames exactly as it runs live, and every box it returns with a
score of at least ``min_geometric_score`` (0.01; the boxes that can rank among people) is a training sample (its
point neighbourhood, :mod:`.features`), labelled by matching to the true people: positive when its centre lies
within ``match_m`` (BEV) of a person with at least ``min_hits`` returns, ignored (left out) when it lies that close
only to people with fewer returns, negative otherwise. Two kinds of frames:

* **streets** (:mod:`shared.sim.street`): random outdoor layouts (parked cars, trees, poles, walls, fences, kerbs,
  bushes, street furniture) rendered with the HDL-64E beam pattern from 1.55-2.05 m; the geometric detector with the
  ``kitti`` preset, reflectivity scaled to [0, 1];
* **rooms** (:mod:`services.detector.pillars.data`): the indoor QT128 scenes (office, lobby, corridor) with their
  jittered sensor poses, points in the sensor's position frame (gravity-aligned) with the pose's true height; the
  geometric detector with the ``qt128`` preset (background model off).

Training: BCE on the network's logit, AdamW with a one-cycle learning rate, neighbourhoods re-drawn at random every
epoch (:func:`augmented_sets`: point dropout, mirror, scale, jitter). Model selection and the score fusion use
**simulated validation frames only** (other seeds): the epoch with the best validation AP is kept, then
``sigmoid(a * net + b * geometric + c)`` is fitted by maximum likelihood on the validation boxes. No real labelled
frame is used for anything.

    python -m services.detector.pointnet.train --out OUT_DIR [--export FILE] [--spec '{"epochs": 20}']
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from pydantic import BaseModel, ConfigDict, Field

from services.detector.geometric import GeometricDetector
from services.detector.pointnet.backend import fuse_scores
from services.detector.pointnet.features import InputSpec, Neighbourhoods, neighbourhoods, resample
from services.detector.pointnet.model import ClusterPointNet, Fusion, NetSpec, save_weights
from services.detector.presets import with_preset
from shared.geometry import Pose
from shared.kitti.detect_eval import CENTRE_05, Accumulator, match_frame, summarise

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]

DEFAULT_CACHE = Path.home() / ".cache" / "spbtrack" / "cluster_pointnet"


class TrainSpec(BaseModel):
    """Options of a training run."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    street_train_seeds: int = Field(60, ge=0, le=10000, description="Street layouts for training (seeds 0..).")
    street_val_seeds: int = Field(12, ge=0, le=10000, description="Street layouts for validation (seeds 1000..).")
    street_frames: int = Field(4, ge=1, le=100, description="Frames (populations) per street layout.")
    room_train_seeds: int = Field(3, ge=0, le=100, description="Seeds of indoor sources for training (x 3 scenes).")
    room_val_seeds: int = Field(1, ge=0, le=100, description="Seeds of indoor sources for validation (1000..).")
    room_frames: int = Field(8, ge=1, le=100, description="Frames per indoor source.")
    min_hits: int = Field(10, ge=0, description="People with fewer returns are ignored (neither target nor miss).")
    match_m: float = Field(0.5, gt=0.0, le=2.0, description="BEV centre distance of a box to its person, metres.")
    epochs: int = Field(20, ge=1, le=1000, description="Passes over the training boxes.")
    batch_size: int = Field(256, ge=8, le=8192, description="Boxes per optimiser step.")
    learning_rate: float = Field(2e-3, gt=0.0, le=1.0, description="Peak AdamW learning rate.")
    weight_decay: float = Field(1e-4, ge=0.0, le=1.0, description="AdamW weight decay.")
    seed: int = Field(0, ge=0, description="Seed of initialisation, shuffling and resampling.")
    threads: int = Field(1, ge=1, le=64, description="torch CPU threads.")


@dataclass(frozen=True)
class FrameRecord:
    """What the validation AP needs of one frame.

    Attributes:
        start, stop: the frame's classified boxes in the candidate arrays.
        boxes: ``(stop - start, 7)`` those boxes.
        rest_boxes, rest_scores: the boxes below the classification floor and their (kept) geometric scores.
        seen, hidden: people with at least / fewer than ``min_hits`` returns.
    """

    start: int
    stop: int
    boxes: F64
    rest_boxes: F64
    rest_scores: F64
    seen: F64
    hidden: F64


@dataclass
class CandidateSet:
    """Classified candidate boxes of many frames with their labels, and per frame what the validation AP needs.

    Attributes:
        hoods: the boxes' neighbourhoods.
        geometric: ``(K,)`` geometric scores.
        label: ``(K,)`` 1 person, 0 not, -1 ignored.
        frames: one record per frame.
    """

    hoods: Neighbourhoods
    geometric: F32
    label: npt.NDArray[np.int64]
    frames: list[FrameRecord]

    @staticmethod
    def concat(items: Sequence[CandidateSet]) -> CandidateSet:
        """Join several sets (frame index ranges shifted)."""
        frames: list[FrameRecord] = []
        base = 0
        for it in items:
            frames += [replace(f, start=f.start + base, stop=f.stop + base) for f in it.frames]
            base += it.hoods.count
        return CandidateSet(
            Neighbourhoods.concat([i.hoods for i in items]),
            np.concatenate([i.geometric for i in items]) if items else np.zeros(0, np.float32),
            np.concatenate([i.label for i in items]) if items else np.zeros(0, np.int64),
            frames,
        )


def label_boxes(
    boxes: F64, gt: F64, hits: npt.NDArray[np.int64], min_hits: int, match_m: float
) -> npt.NDArray[np.int64]:
    """1 / 0 / -1 (person, not, ignored) for each box, by BEV centre distance to the true people."""
    out = np.zeros(len(boxes), dtype=np.int64)
    if len(boxes) == 0 or len(gt) == 0:
        return out
    d = np.hypot(boxes[:, None, 0] - gt[None, :, 0], boxes[:, None, 1] - gt[None, :, 1])
    near = d <= match_m
    seen = hits >= min_hits
    out[(near & seen[None, :]).any(axis=1)] = 1
    out[(out == 0) & (near & ~seen[None, :]).any(axis=1)] = -1
    return out


def frame_candidates(
    detector: GeometricDetector,
    points: F32,
    pose: Pose,
    gt: F64,
    hits: npt.NDArray[np.int64],
    spec: TrainSpec,
    inputs: InputSpec,
) -> CandidateSet:
    """Run the geometric detector on one frame and cut, score and label its boxes above the classification floor
    (as the backend does)."""
    det = detector.detect(points, pose, 0)
    ask = det.scores >= inputs.min_geometric_score
    boxes = det.boxes[ask]
    cfg = detector.config
    rng2 = np.einsum("ij,ij->i", points[:, :3], points[:, :3])
    xyz = pose.apply(points[rng2 <= cfg.max_range_m * cfg.max_range_m, :3])
    p = pose.position_m
    hoods = neighbourhoods(xyz, boxes, (float(p[0]), float(p[1]), float(p[2])), cfg.score, inputs)
    b64 = boxes.astype(np.float64)
    seen = hits >= spec.min_hits
    record = FrameRecord(0, len(boxes), b64, det.boxes[~ask].astype(np.float64),
                         det.scores[~ask].astype(np.float64), gt[seen], gt[~seen])  # fmt: skip
    return CandidateSet(
        hoods, det.scores[ask].astype(np.float32), label_boxes(b64, gt, hits, spec.min_hits, spec.match_m), [record]
    )


def _cached(cache_dir: Path | None, key: str, build: Any) -> Any:
    """``build()`` of a list of frames, cached as an ``.npz`` of arrays (``points_i``, ``boxes_i``, ``hits_i``)."""
    if cache_dir is None:
        return build()
    digest = hashlib.sha1(key.encode()).hexdigest()[:12]
    path = cache_dir / f"{digest}.npz"
    if path.is_file():
        with np.load(path) as z:
            n = int(z["n"])
            return [(z[f"points_{i}"], z[f"boxes_{i}"], z[f"hits_{i}"], z[f"pose_{i}"]) for i in range(n)]
    frames = build()
    cache_dir.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, Any] = {"n": np.array(len(frames))}
    for i, (pts, bx, hits, pose) in enumerate(frames):
        arrays.update({f"points_{i}": pts, f"boxes_{i}": bx, f"hits_{i}": hits, f"pose_{i}": pose})
    tmp = path.with_name(path.stem + ".tmp.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)
    return frames


def street_frames(seed: int, n_frames: int, cache_dir: Path | None) -> list[tuple[F32, F32, Any, F64]]:
    """Rendered street frames ``(points sensor frame with reflectivity in [0, 1], boxes, hits, pose xyz)``."""
    from shared.sim.street import render_street

    def build() -> list[tuple[F32, F32, Any, F64]]:
        out = []
        for f in render_street(seed, n_frames):
            pts = f.points.copy()
            pts[:, 3] /= 255.0
            out.append((pts, f.boxes, f.hits, np.zeros(3)))
        return out

    frames: list[tuple[F32, F32, Any, F64]] = _cached(cache_dir, f"street-v1-{seed}-{n_frames}", build)
    return frames


def room_frames(seed: int, n_frames: int, cache_dir: Path | None) -> list[tuple[F32, F32, Any, F64]]:
    """Rendered indoor QT128 frames (3 scenes) ``(points relative to the sensor's x, y, boxes, hits, pose xyz)``."""
    from services.detector.pillars.data import default_sources, render_source

    def build() -> list[tuple[F32, F32, Any, F64]]:
        out = []
        for src in default_sources([seed], n_frames):
            for f in render_source(src):
                sx, sy, sz = float(f.sensor_xy[0]), float(f.sensor_xy[1]), float(f.sensor_z_m)
                pts = f.points.copy()
                pts[:, 0] -= sx
                pts[:, 1] -= sy
                pts[:, 2] -= sz
                out.append((pts, f.boxes, f.hits, np.array([sx, sy, sz])))
        return out

    frames: list[tuple[F32, F32, Any, F64]] = _cached(cache_dir, f"rooms-v1-{seed}-{n_frames}", build)
    return frames


def build_candidates(
    kind: str, seeds: Iterable[int], spec: TrainSpec, inputs: InputSpec, cache_dir: Path | None, log: Any = None
) -> CandidateSet:
    """Candidates of the street (``kind="street"``) or indoor (``"rooms"``) frames of ``seeds``."""
    preset = "kitti" if kind == "street" else "qt128"
    sets: list[CandidateSet] = []
    for seed in seeds:
        t0 = time.perf_counter()
        if kind == "street":
            frames = street_frames(seed, spec.street_frames, cache_dir)
        else:
            frames = room_frames(seed, spec.room_frames, cache_dir)
        detector = GeometricDetector(with_preset(preset))
        for pts, boxes, hits, pose_xyz in frames:
            pose = Pose((float(pose_xyz[0]), float(pose_xyz[1]), float(pose_xyz[2])))
            sets.append(frame_candidates(detector, pts, pose, boxes.astype(np.float64), np.asarray(hits), spec, inputs))
        detector.close()
        if log is not None:
            print(f"{kind} seed {seed}: {len(frames)} frames, {time.perf_counter() - t0:.1f} s", file=log, flush=True)
    return CandidateSet.concat(sets)


def frames_ap(cands: CandidateSet, scores: F64) -> float:
    """Person AP (BEV centre 0.5 m) of the frames, the classified boxes scored by ``scores`` and the rest by their
    geometric scores (as the backend outputs them)."""
    acc = Accumulator()
    for f in cands.frames:
        boxes = np.concatenate([f.boxes, f.rest_boxes])
        s = np.concatenate([scores[f.start : f.stop], f.rest_scores])
        tp, ign = match_frame(boxes, s, f.seen, f.hidden, CENTRE_05)
        acc.add(s, tp, ign, len(f.seen))
    return summarise(acc, CENTRE_05, ()).ap


def augmented_sets(hoods: Neighbourhoods, n_points: int, rng: np.random.Generator, max_drop: float = 0.5) -> F32:
    """Random training draws ``(K, n_points, 4)``: up to ``max_drop`` of each neighbourhood's points dropped, the
    rest drawn at random; mirrored across the ray (p 0.5); scaled by 0.92-1.08 across and 0.93-1.07 in height;
    1.5 cm of Gaussian jitter on the coordinates."""
    k = hoods.count
    out = np.zeros((k, n_points, 4), dtype=np.float32)
    keep_share = rng.uniform(1.0 - max_drop, 1.0, k)
    for i in range(k):
        chan = hoods.points[hoods.offsets[i] : hoods.offsets[i + 1]]
        n = len(chan)
        if n == 0:
            continue
        m = max(1, round(float(n * keep_share[i])))
        subset = rng.choice(n, m, replace=False) if m < n else np.arange(n)
        out[i] = chan[subset[rng.integers(0, m, n_points)]]
    out[:, :, 1] *= np.where(rng.random(k) < 0.5, -1.0, 1.0).astype(np.float32)[:, None]
    out[:, :, :2] *= rng.uniform(0.92, 1.08, (k, 1, 1)).astype(np.float32)
    out[:, :, 2] *= rng.uniform(0.93, 1.07, (k, 1)).astype(np.float32)
    out[:, :, :3] += rng.normal(0.0, 0.015, (k, n_points, 3)).astype(np.float32)
    return out


def network_logits(net: ClusterPointNet, hoods: Neighbourhoods, inputs: InputSpec, batch: int = 1024) -> F64:
    """The network's logits on deterministic resamples (as at inference)."""
    pts = resample(hoods, inputs.n_points)
    out = np.zeros(hoods.count)
    net.eval()
    with torch.inference_mode():
        for i in range(0, hoods.count, batch):
            out[i : i + batch] = net(
                torch.from_numpy(pts[i : i + batch]), torch.from_numpy(hoods.globals[i : i + batch])
            ).numpy()
    return out


def fit_fusion(net_logit: F64, geometric: F32, label: npt.NDArray[np.int64]) -> Fusion:
    """Maximum-likelihood ``(a, b, c)`` of ``sigmoid(a * net + b * logit(geometric) + c)`` on labelled boxes."""
    keep = label >= 0
    g = np.clip(geometric[keep].astype(np.float64), 1e-6, 1 - 1e-6)
    x = torch.tensor(np.stack([net_logit[keep], np.log(g / (1 - g))], axis=1), dtype=torch.float64)
    y = torch.tensor(label[keep], dtype=torch.float64)
    w = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([w], max_iter=200, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        opt.zero_grad()
        z = x[:, 0] * w[0] + x[:, 1] * w[1] + w[2]
        loss = torch.nn.functional.binary_cross_entropy_with_logits(z, y) + 1e-4 * (w[:2] ** 2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    a, b, c = (float(v) for v in w.detach())
    return Fusion(network_weight=a, geometric_weight=b, bias=c)


def train(
    train_set: CandidateSet, val_set: CandidateSet, spec: TrainSpec, inputs: InputSpec, log: Any = sys.stderr
) -> tuple[ClusterPointNet, Fusion, dict[str, Any]]:
    """Train, select the best validation epoch and fit the fusion; returns the network, fusion and history."""
    torch.manual_seed(spec.seed)
    rng = np.random.default_rng(spec.seed)
    keep = np.flatnonzero(train_set.label >= 0)
    hoods = train_set.hoods.take(keep)
    labels = torch.tensor(train_set.label[keep], dtype=torch.float32)
    globals_ = torch.from_numpy(hoods.globals)
    net = ClusterPointNet(NetSpec())
    opt = torch.optim.AdamW(net.parameters(), lr=spec.learning_rate, weight_decay=spec.weight_decay)
    steps = spec.epochs * max(1, (len(keep) + spec.batch_size - 1) // spec.batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, spec.learning_rate, total_steps=steps, pct_start=0.1)
    best: tuple[float, dict[str, torch.Tensor], int] = (-1.0, {}, -1)
    history: list[dict[str, float]] = []
    for epoch in range(spec.epochs):
        t0 = time.perf_counter()
        net.train()
        pts = torch.from_numpy(augmented_sets(hoods, inputs.n_points, rng))
        order = torch.from_numpy(rng.permutation(len(keep)))
        total = 0.0
        for i in range(0, len(order), spec.batch_size):
            idx = order[i : i + spec.batch_size]
            if len(idx) < 2:
                continue
            logit = net(pts[idx], globals_[idx])
            loss = torch.nn.functional.binary_cross_entropy_with_logits(logit, labels[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach()) * len(idx)
        val_logit = network_logits(net, val_set.hoods, inputs)
        ap = frames_ap(val_set, fuse_scores(val_logit, val_set.geometric, None).astype(np.float64))
        history.append({"epoch": epoch + 1, "train_loss": total / len(keep), "val_ap": ap,
                        "seconds": time.perf_counter() - t0})  # fmt: skip
        print(f"epoch {epoch + 1}: loss {total / len(keep):.4f}  val AP (network) {ap:.4f}  "
              f"{time.perf_counter() - t0:.0f} s", file=log, flush=True)  # fmt: skip
        if ap > best[0]:
            best = (ap, {k: v.clone() for k, v in net.state_dict().items()}, epoch + 1)
    net.load_state_dict(best[1])
    net.eval()
    val_logit = network_logits(net, val_set.hoods, inputs)
    fusion = fit_fusion(val_logit, val_set.geometric, val_set.label)
    fused = fuse_scores(val_logit, val_set.geometric, fusion).astype(np.float64)
    meta = {
        "best_epoch": best[2],
        "val_ap_network": best[0],
        "val_ap_fused": frames_ap(val_set, fused),
        "val_ap_geometric": frames_ap(val_set, val_set.geometric.astype(np.float64)),
        "train_boxes": len(keep),
        "train_positives": int((train_set.label == 1).sum()),
        "val_boxes": int(val_set.hoods.count),
        "history": history,
    }
    return net, fusion, meta


def main(argv: list[str] | None = None) -> int:
    """Build the data, train, and write ``<out>/cluster_pointnet.pt`` (and ``--export`` a copy)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="output folder (weights and training log as JSON)")
    p.add_argument("--export", default=None, help="also copy the weights to this file")
    p.add_argument("--cache-dir", default=str(DEFAULT_CACHE), help="cache of rendered frames ('' for none)")
    p.add_argument("--spec", default=None, help="JSON object of TrainSpec fields")
    args = p.parse_args(argv)
    spec = TrainSpec.model_validate(json.loads(args.spec) if args.spec else {})
    inputs = InputSpec()
    torch.set_num_threads(spec.threads)
    cache = Path(args.cache_dir) if args.cache_dir else None
    t0 = time.perf_counter()
    log = sys.stderr
    train_set = CandidateSet.concat([
        build_candidates("street", range(spec.street_train_seeds), spec, inputs, cache, log),
        build_candidates("rooms", range(spec.room_train_seeds), spec, inputs, cache, log),
    ])  # fmt: skip
    val_set = CandidateSet.concat([
        build_candidates("street", range(1000, 1000 + spec.street_val_seeds), spec, inputs, cache, log),
        build_candidates("rooms", range(1000, 1000 + spec.room_val_seeds), spec, inputs, cache, log),
    ])  # fmt: skip
    n_pos = int((train_set.label == 1).sum())
    print(f"data: {train_set.hoods.count} training boxes ({n_pos} people), {val_set.hoods.count} validation "
          f"boxes, {time.perf_counter() - t0:.0f} s", file=log, flush=True)  # fmt: skip
    net, fusion, meta = train(train_set, val_set, spec, inputs, log)
    meta["spec"] = spec.model_dump(mode="json")
    out = Path(args.out)
    save_weights(out / "cluster_pointnet.pt", net, inputs, fusion, meta)
    (out / "train_log.json").write_text(json.dumps({**meta, "fusion": fusion.model_dump()}, indent=2) + "\n")
    print(f"fusion {fusion.model_dump()}; val AP network {meta['val_ap_network']:.4f} fused "
          f"{meta['val_ap_fused']:.4f} geometric {meta['val_ap_geometric']:.4f}", file=log)  # fmt: skip
    if args.export:
        save_weights(Path(args.export), net, inputs, fusion, meta)
    return 0


if __name__ == "__main__":
    sys.exit(main())
