"""The cluster classifier: a small PointNet (shared per-point MLP, max pool) joined with box-level figures.

Input ``points (B, P, 4)`` (see :mod:`.features`) and ``globals (B, G)``; output one logit per box: the chance that
the box holds a person. About 30 k parameters (well under 1 MB on disk). Weights are saved as a plain dict (format
tag, version, network and input specs, state dict, the score fusion, meta) that loads with
``torch.load(weights_only=True)``: no code runs.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

from services.detector.pointnet.features import GLOBAL_NAMES, POINT_CHANNELS, InputSpec

WEIGHTS_FORMAT = "spbtrack-cluster-pointnet"
WEIGHTS_VERSION = 1


class NetSpec(BaseModel):
    """Layer widths of :class:`ClusterPointNet`."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    point_widths: tuple[int, ...] = Field((32, 64, 128), description="Widths of the shared per-point layers.")
    head_widths: tuple[int, ...] = Field((64, 32), description="Widths of the layers after pooling.")


class Fusion(BaseModel):
    """The output score: ``sigmoid(a * network_logit + b * logit(geometric score) + c)``, fitted on simulated
    validation boxes (never on real labelled data)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    network_weight: float = Field(1.0, ge=-100.0, le=100.0, description="a: weight of the network's logit.")
    geometric_weight: float = Field(0.0, ge=-100.0, le=100.0, description="b: weight of the geometric logit.")
    bias: float = Field(0.0, ge=-100.0, le=100.0, description="c: offset of the fused logit.")


class ClusterPointNet(nn.Module):
    """PointNet-style classifier of one candidate box's point neighbourhood (see the module notes)."""

    def __init__(self, spec: NetSpec | None = None) -> None:
        super().__init__()
        self.spec = spec or NetSpec()
        layers: list[nn.Module] = []
        width = POINT_CHANNELS
        for w in self.spec.point_widths:
            layers += [nn.Conv1d(width, w, 1), nn.BatchNorm1d(w), nn.ReLU()]
            width = w
        self.point_mlp = nn.Sequential(*layers)
        head: list[nn.Module] = []
        width = self.spec.point_widths[-1] + len(GLOBAL_NAMES)
        for w in self.spec.head_widths:
            head += [nn.Linear(width, w), nn.ReLU()]
            width = w
        head.append(nn.Linear(width, 1))
        self.head = nn.Sequential(*head)

    def forward(self, points: torch.Tensor, globals_: torch.Tensor) -> torch.Tensor:
        """Logits ``(B,)`` of ``points (B, P, 4)`` and ``globals_ (B, G)``."""
        feat = self.point_mlp(points.transpose(1, 2)).amax(dim=2)
        out: torch.Tensor = self.head(torch.cat([feat, globals_], dim=1)).squeeze(1)
        return out


def save_weights(
    path: Path, net: ClusterPointNet, inputs: InputSpec, fusion: Fusion, meta: Mapping[str, Any] | None = None
) -> None:
    """Write the classifier, its input spec and score fusion as a plain dict (atomic rename)."""
    doc = {
        "format": WEIGHTS_FORMAT,
        "version": WEIGHTS_VERSION,
        "net": net.spec.model_dump(mode="json"),
        "inputs": inputs.model_dump(mode="json"),
        "fusion": fusion.model_dump(mode="json"),
        "state_dict": {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()},
        "meta": dict(meta or {}),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(doc, tmp)
    tmp.replace(path)


def load_weights(path: Path) -> tuple[ClusterPointNet, InputSpec, Fusion, dict[str, Any]]:
    """Load a file written by :func:`save_weights` (tensors and plain values only; evaluation mode).

    Raises:
        ValueError: the file cannot be read, is not a cluster classifier of a known version, or does not fit the
            network its specs describe.
    """
    try:
        doc = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several kinds (pickle, zip, runtime, missing file) for a bad file
        raise ValueError(f"cannot read cluster classifier weights {path}: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("format") != WEIGHTS_FORMAT:
        raise ValueError(f"{path} is not a cluster classifier weights file (format {WEIGHTS_FORMAT!r})")
    if doc.get("version") != WEIGHTS_VERSION:
        raise ValueError(f"{path}: weights version {doc.get('version')!r}, this code reads {WEIGHTS_VERSION}")
    try:
        net = ClusterPointNet(NetSpec.model_validate(doc["net"]))
        inputs = InputSpec.model_validate(doc["inputs"])
        fusion = Fusion.model_validate(doc["fusion"])
        net.load_state_dict(doc["state_dict"])
    except (KeyError, ValueError, RuntimeError) as exc:
        raise ValueError(f"{path} does not describe a usable cluster classifier: {exc}") from exc
    return net.eval(), inputs, fusion, dict(doc.get("meta", {}))
