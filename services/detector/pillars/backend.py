"""The ``pillars`` detector backend: the learned pillar network behind the shared detector interface.

Points are mapped to the site frame with the sensor pose (gravity-aligned), shifted so that the floor is at z = 0
(``floor_z_m``), and the BEV grid is centred on the sensor. Boxes come back in the site frame with their heatmap
probabilities (no decision threshold beyond the ``min_score`` bound on the output) and BEV ROI embeddings as
features.

Models:

* the shipped weights (default), or a user's weights by ``weights`` path: a file written by this project's training
  or a bare state dict of the same network (``network`` then describes it). Loaded with
  ``torch.load(weights_only=True)``: tensors only, no code runs.
* a user's TorchScript module by ``torchscript`` path. **This runs the user's code** (TorchScript is a program):
  use it only with files you trust. It is called as ``module(points, sensor_xy)`` with ``points (N, 4)`` float32
  site-frame points (floor at z = 0) and ``sensor_xy (2,)`` float32, and must return ``(boxes (M, 7), scores (M,))``
  or ``(boxes, scores, features (M, D))`` as tensors, boxes in the same frame.

The device (``cpu``, ``cuda``, ``cuda:1``) is an option; nothing assumes the CPU beyond the default.
"""

from __future__ import annotations

import hashlib
import time
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from pydantic import BaseModel, ConfigDict, Field

from services.detector.base import Detections, backend_config, validate_points
from services.detector.pillars.config import PillarsConfig
from services.detector.pillars.infer import Predictor, load_weights
from shared.boxes import nms_bev
from shared.geometry import Pose

F32 = npt.NDArray[np.float32]

DETECTOR_NAME = "pillars"
DETECTOR_VERSION = "1.0.0"
SHIPPED_WEIGHTS = "pillars_qt128.pt"


def shipped_weights_path() -> Path:
    """Path of the weights shipped with the package."""
    return Path(str(resources.files("services.detector.pillars") / "weights" / SHIPPED_WEIGHTS))


class PillarsBackendConfig(BaseModel):
    """Options of the ``pillars`` backend."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    weights: str | None = Field(
        None, description="Path of a weights file (state dict); None = the shipped QT128 indoor model."
    )
    torchscript: str | None = Field(
        None, description="Path of a TorchScript model to run instead (runs that file's code: trusted files only)."
    )
    network: PillarsConfig | None = Field(
        None, description="Network/grid of a bare state dict, or a grid override for shipped weights (same layers)."
    )
    device: str = Field("cpu", description="torch device: cpu, cuda, cuda:N.")
    threads: int | None = Field(
        1,
        ge=1,
        le=256,
        description="torch CPU threads for the process (None leaves torch's default). One thread per worker scales "
        "best on shared CPUs (a second thread waits on a busy core); run more workers for more throughput.",
    )
    floor_z_m: float = Field(
        0.0, ge=-10.0, le=10.0, description="Floor height in the site frame, m (0 by the contracts; -1.73 for KITTI)."
    )
    intensity_gain: float = Field(
        1.0, gt=0.0, description="Input intensity is multiplied by this (255 for KITTI reflectance in [0, 1])."
    )
    max_range_m: float = Field(60.0, gt=0.5, le=500.0, description="Points further from the sensor are ignored, m.")
    max_boxes: int = Field(64, ge=1, le=4096, description="Most boxes per frame (highest scores).")
    min_score: float = Field(
        0.02, ge=0.0, le=1.0, description="Boxes below this probability are not returned (bounds the output)."
    )
    nms_iou: float = Field(0.3, ge=0.0, le=1.0, description="BEV IoU above which the lower-scored box is dropped.")
    roi_grid: int = Field(3, ge=1, le=16, description="ROI feature lattice points per box side.")
    roi_scale: float = Field(1.0, gt=0.1, le=4.0, description="ROI footprint scale (above 1 adds context).")
    warmup_frames: int = Field(2, ge=0, le=100, description="Frames run at start-up before the first real one.")


class PillarsDetector:
    """The learned pillar detector (see the module notes).

    Args:
        config: backend options; a ``dict`` is validated into :class:`PillarsBackendConfig`.

    Raises:
        ValueError: weights that cannot be read or do not fit the network.
    """

    name = DETECTOR_NAME

    def __init__(self, config: PillarsBackendConfig | dict[str, Any] | None = None) -> None:
        self.config = config = backend_config(PillarsBackendConfig, config)
        if config.threads is not None:
            torch.set_num_threads(config.threads)
        self.device = torch.device(config.device)
        self._script: torch.jit.ScriptModule | None = None
        self._predictor: Predictor | None = None
        self.meta: dict[str, Any] = {}
        if config.torchscript is not None:
            path = Path(config.torchscript)
            try:
                self._script = torch.jit.load(str(path), map_location=self.device).eval()
            except Exception as exc:  # torch raises RuntimeError or ValueError for bad files
                raise ValueError(f"cannot load TorchScript model {path}: {exc}") from exc
            digest = _digest(path)
        else:
            path = Path(config.weights) if config.weights else shipped_weights_path()
            net, self.meta = load_weights(path, None, str(self.device))
            if config.network is not None:
                net.config = config.network
            self._predictor = Predictor(net, config.max_boxes, config.min_score, config.roi_grid, config.roi_scale)
            digest = _digest(path)
        self.version = f"{DETECTOR_VERSION}+{digest}"
        self.warmup_ms = self._warm_up(config.warmup_frames)
        self._closed = False

    def _warm_up(self, n: int) -> float:
        rng = np.random.default_rng(0)
        pts = np.column_stack(
            [rng.uniform(-10, 10, (20000, 2)), rng.uniform(-1.0, 2.0, 20000), rng.uniform(0, 100, 20000)]
        ).astype(np.float32)
        t0 = time.perf_counter()
        for _ in range(n):
            self.detect(pts, Pose((0.0, 0.0, 2.5)), 0)
        return (time.perf_counter() - t0) * 1e3

    def detect(self, points: F32, pose: Pose, stamp_ns: int) -> Detections:
        """Detect people in one frame (points in the sensor frame; boxes in the site frame)."""
        t0 = time.perf_counter()
        cfg = self.config
        pts, n_bad = validate_points(points)
        rng2 = np.einsum("ij,ij->i", pts[:, :3], pts[:, :3])
        pts = pts[rng2 <= cfg.max_range_m * cfg.max_range_m]
        site = np.empty((len(pts), 4), dtype=np.float32)
        site[:, :3] = pose.apply(pts[:, :3])
        site[:, 2] -= cfg.floor_z_m
        site[:, 3] = pts[:, 3] * cfg.intensity_gain
        sensor_xy = (float(pose.position_m[0]), float(pose.position_m[1]))
        if self._predictor is not None:  # drop what the grid ignores before it reaches torch (ceiling, far walls)
            net_cfg = self._predictor.net.config
            band = (site[:, 2] >= net_cfg.z_min_m) & (site[:, 2] < net_cfg.z_max_m)
            band &= (site[:, 0] >= sensor_xy[0] + net_cfg.grid_min_m[0]) & (
                site[:, 0] < sensor_xy[0] + net_cfg.grid_max_m[0]
            )
            band &= (site[:, 1] >= sensor_xy[1] + net_cfg.grid_min_m[1]) & (
                site[:, 1] < sensor_xy[1] + net_cfg.grid_max_m[1]
            )
            site = site[band]
        boxes, scores, features = self._run(site, sensor_xy)
        if len(boxes):
            boxes[:, 2] += cfg.floor_z_m
            keep = nms_bev(boxes.astype(np.float64), scores.astype(np.float64), cfg.nms_iou)[: cfg.max_boxes]
            boxes, scores = boxes[keep], scores[keep]
            features = features[keep] if features is not None else None
        extras = {
            "points_in": float(len(points)),
            "points_dropped_nonfinite": float(n_bad),
            "inference_ms": (time.perf_counter() - t0) * 1e3,
        }
        return Detections(
            boxes.astype(np.float32),
            np.clip(scores, 0.0, 1.0).astype(np.float32),
            None if features is None else features.astype(np.float32),
            extras,
        )

    def _run(self, site: F32, sensor_xy: tuple[float, float]) -> tuple[F32, F32, F32 | None]:
        if self._predictor is not None:
            r = self._predictor(site, sensor_xy)
            return r.boxes, r.scores, r.features
        assert self._script is not None
        with torch.inference_mode():
            out = self._script(
                torch.from_numpy(site).to(self.device), torch.tensor(sensor_xy, dtype=torch.float32, device=self.device)
            )
        if not isinstance(out, tuple | list) or len(out) not in (2, 3):
            raise ValueError("the TorchScript model must return (boxes, scores) or (boxes, scores, features)")
        boxes = out[0].detach().cpu().numpy().astype(np.float32).reshape(-1, 7)
        scores = out[1].detach().cpu().numpy().astype(np.float32).reshape(-1)
        feats = out[2].detach().cpu().numpy().astype(np.float32) if len(out) == 3 else None
        if feats is not None:
            feats = feats / np.maximum(np.linalg.norm(feats, axis=1, keepdims=True), 1e-9)
        return boxes, scores, feats

    def close(self) -> None:
        """Release the model; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._predictor = None
        self._script = None


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:8]


def create(**options: Any) -> PillarsDetector:
    """Registry factory: ``create(config=PillarsBackendConfig | dict)`` or the config fields as keywords."""
    if "config" in options:
        if len(options) > 1:
            raise ValueError("pass either config=... or the config fields, not both")
        return PillarsDetector(options["config"])
    return PillarsDetector(PillarsBackendConfig.model_validate(options) if options else None)
