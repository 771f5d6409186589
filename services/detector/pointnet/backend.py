"""The ``geometric+pointnet`` backend: geometric person boxes, re-scored by the learned cluster classifier.

Per frame the geometric detector (:mod:`services.detector.geometric`, with its own options: presets, background
model, exclusion polygons) produces its boxes, scores and descriptors; the points in and around each box
(:mod:`.features`) go through the classifier (:mod:`.model`), and the box's score becomes the fusion of the
classifier's logit and the geometric logit stored with the weights (fitted on simulated validation data). The boxes
and descriptors are the geometric detector's, unchanged; only the scores differ. Boxes the geometric detector
scores below the weights' ``min_geometric_score`` (0.01) are not classified and keep their geometric score.
"""

from __future__ import annotations

import hashlib
import time
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import torch
from pydantic import BaseModel, ConfigDict, Field

from services.detector.base import Detections, backend_config, validate_points
from services.detector.geometric import GeometricConfig, GeometricDetector
from services.detector.pointnet.features import neighbourhoods, resample
from services.detector.pointnet.model import Fusion, load_weights
from shared.geometry import Pose, points_in_polygon

F32 = npt.NDArray[np.float32]

DETECTOR_NAME = "geometric+pointnet"
DETECTOR_VERSION = "1.0.0"
SHIPPED_WEIGHTS = "cluster_pointnet.pt"


def shipped_weights_path() -> Path:
    """Path of the classifier weights shipped with the package."""
    return Path(str(resources.files("services.detector.pointnet") / "weights" / SHIPPED_WEIGHTS))


class PointNetBackendConfig(BaseModel):
    """Options of the ``geometric+pointnet`` backend."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    geometric: GeometricConfig = Field(
        default_factory=GeometricConfig, description="Options of the geometric detector that proposes the boxes."
    )
    weights: str | None = Field(None, description="Path of a classifier weights file; None = the shipped one.")
    threads: int | None = Field(
        1, ge=1, le=256, description="torch CPU threads for the process (None leaves torch's default)."
    )
    score: Literal["fused", "network"] = Field(
        "fused",
        description="Output score: the fitted fusion of classifier and geometric logits (fused), or the "
        "classifier's probability alone (network).",
    )
    batch_boxes: int = Field(256, ge=1, le=65536, description="Boxes per classifier batch (bounds memory).")


class PointNetDetector:
    """Geometric boxes re-scored by the cluster classifier (see the module notes).

    Args:
        config: backend options; a ``dict`` is validated into :class:`PointNetBackendConfig`.

    Raises:
        ValueError: weights that cannot be read or do not fit the network.
    """

    name = DETECTOR_NAME

    def __init__(self, config: PointNetBackendConfig | dict[str, Any] | None = None) -> None:
        self.config = config = backend_config(PointNetBackendConfig, config)
        if config.threads is not None:
            torch.set_num_threads(config.threads)
        path = Path(config.weights) if config.weights else shipped_weights_path()
        self.net, self.inputs, self.fusion, self.meta = load_weights(path)
        self.geometric = GeometricDetector(config.geometric)
        self.version = f"{DETECTOR_VERSION}+{_digest(path)}"
        self._closed = False

    def relearn_background(self) -> None:
        """Start a new background learning period of the geometric stage (no-op without one)."""
        self.geometric.relearn_background()

    def classify(self, xyz: F32, boxes: F32, sensor_xyz: tuple[float, float, float]) -> F32:
        """The classifier's logit ``(K,)`` for each site-frame box, from the frame's ``(N, 3)`` site points."""
        hoods = neighbourhoods(xyz, boxes, sensor_xyz, self.geometric.config.score, self.inputs)
        points = resample(hoods, self.inputs.n_points)
        out = np.zeros(len(boxes), dtype=np.float32)
        step = self.config.batch_boxes
        with torch.inference_mode():
            for i in range(0, len(boxes), step):
                logit = self.net(torch.from_numpy(points[i : i + step]), torch.from_numpy(hoods.globals[i : i + step]))
                out[i : i + step] = logit.numpy()
        return out

    def detect(self, points: F32, pose: Pose, stamp_ns: int) -> Detections:
        """Detect people in one frame (points in the sensor frame; boxes in the site frame)."""
        t0 = time.perf_counter()
        det = self.geometric.detect(points, pose, stamp_ns)
        extras = dict(det.extras)
        if len(det.boxes) == 0:
            extras["inference_ms"] = (time.perf_counter() - t0) * 1e3
            return Detections(det.boxes, det.scores, det.features, extras)
        pts, _ = validate_points(points)
        cfg = self.config.geometric
        rng2 = np.einsum("ij,ij->i", pts[:, :3], pts[:, :3])
        xyz = pose.apply(pts[rng2 <= cfg.max_range_m * cfg.max_range_m, :3])
        for poly in cfg.exclusion_polygons:
            xyz = xyz[~points_in_polygon(xyz[:, :2], np.asarray(poly, dtype=np.float64))]
        p = pose.position_m
        scores = det.scores.copy()
        ask = np.flatnonzero(det.scores >= self.inputs.min_geometric_score)
        logit = self.classify(xyz, det.boxes[ask], (float(p[0]), float(p[1]), float(p[2])))
        fusion = self.fusion if self.config.score == "fused" else None
        scores[ask] = fuse_scores(logit, det.scores[ask], fusion)
        extras["classified"] = float(len(ask))
        extras["inference_ms"] = (time.perf_counter() - t0) * 1e3
        return Detections(det.boxes, scores, det.features, extras)

    def close(self) -> None:
        """Close the geometric stage (persists its background, if any); idempotent."""
        if self._closed:
            return
        self._closed = True
        self.geometric.close()


def fuse_scores(network_logit: npt.ArrayLike, geometric_score: npt.ArrayLike, fusion: Fusion | None) -> F32:
    """The output probabilities: the fitted ``fusion``, or with None the network's probability alone."""
    z = np.asarray(network_logit, dtype=np.float64)
    if fusion is not None:
        g = np.clip(np.asarray(geometric_score, dtype=np.float64), 1e-6, 1.0 - 1e-6)
        z = fusion.network_weight * z + fusion.geometric_weight * np.log(g / (1.0 - g)) + fusion.bias
    out: F32 = (1.0 / (1.0 + np.exp(-np.clip(z, -30.0, 30.0)))).astype(np.float32)
    return out


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:8]


def create(**options: Any) -> PointNetDetector:
    """Registry factory: ``create(config=PointNetBackendConfig | dict)`` or the config fields as keywords."""
    if "config" in options:
        if len(options) > 1:
            raise ValueError("pass either config=... or the config fields, not both")
        return PointNetDetector(options["config"])
    return PointNetDetector(PointNetBackendConfig.model_validate(options) if options else None)
