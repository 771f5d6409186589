"""Running a trained pillar network on frames, saving and loading its weights, and evaluating it on samples."""

from __future__ import annotations

import copy
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval, fuse_linear_bn_eval

from services.detector.pillars.config import PillarsConfig
from services.detector.pillars.data import FrameSample
from services.detector.pillars.model import Batch, PillarNet, decode, roi_embeddings_local, roi_features
from shared.kitti.detect_eval import CENTRE_05, Accumulator, ClassResult, match_frame, summarise

F32 = npt.NDArray[np.float32]

WEIGHTS_FORMAT = "spbtrack-pillars"
WEIGHTS_VERSION = 1


def save_weights(path: Path, net: PillarNet, meta: Mapping[str, Any] | None = None) -> None:
    """Write the network as a plain dict (format tag, config, state dict, meta) loadable with ``weights_only``."""
    state = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    doc = {
        "format": WEIGHTS_FORMAT,
        "version": WEIGHTS_VERSION,
        "config": net.config.model_dump(mode="json"),
        "state_dict": state,
        "meta": dict(meta or {}),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(doc, tmp)
    tmp.replace(path)


def load_weights(
    path: Path, config: PillarsConfig | None = None, device: str = "cpu"
) -> tuple[PillarNet, dict[str, Any]]:
    """Load weights saved by :func:`save_weights`, or a bare state dict (then ``config`` describes the network).

    Only tensors and plain containers are read (``torch.load(weights_only=True)``): no code runs.

    Raises:
        ValueError: the file is not a state dict of this network.
    """
    try:
        doc = torch.load(path, map_location=device, weights_only=True)
    except Exception as exc:  # torch raises several kinds (pickle, zip, runtime) for a bad file
        raise ValueError(f"cannot read weights {path}: {exc}") from exc
    meta: dict[str, Any] = {}
    if isinstance(doc, dict) and doc.get("format") == WEIGHTS_FORMAT:
        cfg = PillarsConfig.model_validate(doc["config"]) if config is None else config
        state = doc["state_dict"]
        meta = dict(doc.get("meta", {}))
    elif isinstance(doc, dict) and all(isinstance(v, torch.Tensor) for v in doc.values()):
        cfg = config or PillarsConfig()
        state = doc
    else:
        raise ValueError(f"{path} is neither a pillars weights file nor a state dict")
    net = PillarNet(cfg)
    try:
        net.load_state_dict(state)
    except RuntimeError as exc:
        raise ValueError(f"{path} does not match the network built from its config: {exc}") from exc
    return net.to(device).eval(), meta


def fused_for_inference(net: PillarNet) -> PillarNet:
    """An inference copy of ``net`` with every batch norm folded into the layer before it (same outputs)."""
    out = copy.deepcopy(net).eval()
    for module in out.modules():
        if not isinstance(module, nn.Sequential):
            continue
        for i in range(len(module) - 1):
            layer, norm = module[i], module[i + 1]
            if isinstance(norm, nn.BatchNorm1d) and isinstance(layer, nn.Linear):
                module[i] = fuse_linear_bn_eval(layer, norm)
                module[i + 1] = nn.Identity()
            elif isinstance(norm, nn.BatchNorm2d) and isinstance(layer, nn.Conv2d | nn.ConvTranspose2d):
                module[i] = fuse_conv_bn_eval(layer, norm, transpose=isinstance(layer, nn.ConvTranspose2d))
                module[i + 1] = nn.Identity()
    return out


@dataclass(frozen=True)
class FrameResult:
    """Boxes (site frame, floor at z = 0), scores and ROI embeddings of one frame (numpy, float32)."""

    boxes: F32
    scores: F32
    features: F32


class Predictor:
    """Runs a network on single frames (inference mode, on the network's device).

    Args:
        net: the network (its ``config`` is the inference grid); batch norms are folded into a private copy.
        max_boxes: most boxes per frame.
        min_score: boxes below this score are not returned (a bound on the output, not a decision threshold).
        roi_grid: ROI lattice points per side.
        roi_scale: ROI footprint scale.
    """

    def __init__(
        self, net: PillarNet, max_boxes: int = 64, min_score: float = 0.01, roi_grid: int = 3, roi_scale: float = 1.0
    ) -> None:
        self.net = fused_for_inference(net)
        self.max_boxes = max_boxes
        self.min_score = min_score
        self.roi_grid = roi_grid
        self.roi_scale = roi_scale

    @property
    def device(self) -> torch.device:
        """The device the network is on."""
        return next(self.net.parameters()).device

    def __call__(self, points_site: F32, sensor_xy: tuple[float, float]) -> FrameResult:
        """Detect people in one frame given ``(N, 4)`` site-frame points (floor at z = 0) and the sensor's x, y."""
        dev = self.device
        cfg = self.net.config
        with torch.inference_mode():
            pts = torch.from_numpy(np.ascontiguousarray(points_site[:, :4], dtype=np.float32))
            batch = Batch.from_frames([pts], [sensor_xy], dev)
            head = self.net.embed
            out = self.net(batch, embedding=head is None)
            det = decode(cfg, out, batch.origins_xy, self.max_boxes, self.min_score)[0]
            if head is None:
                feats = roi_features(
                    cfg, out["embedding"][0], det.boxes, batch.origins_xy[0], self.net.feature_mean, self.roi_grid,
                    self.roi_scale,
                )  # fmt: skip
            else:  # run the embedding head only around the boxes
                feats = roi_embeddings_local(
                    cfg, out["features"][0], head, det.boxes, batch.origins_xy[0], self.net.feature_mean,
                    self.roi_grid, self.roi_scale,
                )  # fmt: skip
        return FrameResult(
            det.boxes.cpu().numpy().astype(np.float32),
            det.scores.cpu().numpy().astype(np.float32),
            feats.cpu().numpy().astype(np.float32),
        )


def evaluate_samples(predict: Any, frames: Iterable[FrameSample], min_hits: int = 10) -> ClassResult:
    """AP and operating points by BEV centre distance 0.5 m on labelled samples.

    ``predict(frame) -> (boxes (M, 7), scores (M,))``. People with fewer than ``min_hits`` returns are "ignored":
    a detection on one is neither a true nor a false positive, and missing one costs nothing.
    """
    acc = Accumulator()
    for f in frames:
        boxes, scores = predict(f)
        seen = f.hits >= min_hits
        tp, ignored = match_frame(
            np.asarray(boxes, np.float64), np.asarray(scores, np.float64), f.boxes[seen].astype(np.float64),
            f.boxes[~seen].astype(np.float64), CENTRE_05,
        )  # fmt: skip
        acc.add(np.asarray(scores, np.float64), tp, ignored, int(seen.sum()))
    return summarise(acc, CENTRE_05, (0.1, 0.3, 0.5, 0.7))
