"""The detector interface shared by every backend, and the registry that picks a backend by name.

A detector is pure: points in the sensor frame and the sensor pose go in, person boxes in the site frame come out.
It imports no transport, codec or metrics library, so the offline evaluation and the live worker run the same code.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from shared.geometry import Pose

F32 = npt.NDArray[np.float32]


@dataclass(frozen=True)
class Detections:
    """The boxes found in one frame.

    Attributes:
        boxes: ``(M, 7)`` float32 ``(x, y, z, l, w, h, yaw)`` in the site frame, gravity-aligned, z = box centre,
            metres and radians (yaw in (-pi, pi]).
        scores: ``(M,)`` float32 probabilities in [0, 1] that the box holds a person.
        features: ``(M, D)`` float32 L2-normalised appearance descriptors, or None when the backend has none.
        extras: backend-specific diagnostics (counts, timings); never needed by consumers.
    """

    boxes: F32
    scores: F32
    features: F32 | None = None
    extras: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        boxes = np.asarray(self.boxes)
        scores = np.asarray(self.scores)
        if boxes.ndim != 2 or boxes.shape[1] != 7:
            raise ValueError(f"boxes must have shape (M, 7), got {boxes.shape}")
        if scores.shape != (boxes.shape[0],):
            raise ValueError(f"scores must have shape ({boxes.shape[0]},), got {scores.shape}")
        if self.features is not None and (self.features.ndim != 2 or self.features.shape[0] != boxes.shape[0]):
            raise ValueError(f"features must have shape ({boxes.shape[0]}, D), got {self.features.shape}")

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    @staticmethod
    def empty(feature_dim: int | None = None) -> Detections:
        """No boxes (with an empty ``(0, feature_dim)`` feature array when ``feature_dim`` is given)."""
        features = None if feature_dim is None else np.zeros((0, feature_dim), dtype=np.float32)
        return Detections(np.zeros((0, 7), np.float32), np.zeros(0, np.float32), features)


@runtime_checkable
class Detector(Protocol):
    """A person detector backend.

    ``detect`` takes ``(N, 4+)`` float32 points ``x, y, z, intensity, ...`` in the sensor frame, the sensor's pose in
    the site frame and the frame's stamp (ns, Unix epoch; backends with state, such as a background model, use it
    for time) and returns boxes in the site frame. Bad input (wrong shape, non-finite values) raises ValueError.
    """

    name: str
    version: str

    def detect(self, points: F32, pose: Pose, stamp_ns: int) -> Detections:
        """Detect people in one frame."""
        ...

    def close(self) -> None:
        """Release resources and persist state (for example a learned background); idempotent."""
        ...


DetectorFactory = Callable[..., Detector]


class DetectorRegistry:
    """Backends by name. Each instance holds its own table (no module-level mutable state beyond the default)."""

    def __init__(self) -> None:
        self._factories: dict[str, DetectorFactory] = {}

    def register(self, name: str, factory: DetectorFactory) -> None:
        """Add a backend; ``factory(**options)`` must build a :class:`Detector`."""
        if not name or not name.replace("_", "").replace("-", "").isalnum():
            raise ValueError(f"backend name must be alphanumeric (with - or _), got {name!r}")
        if name in self._factories:
            raise ValueError(f"detector backend {name!r} is already registered")
        self._factories[name] = factory

    def names(self) -> list[str]:
        """The registered backend names, sorted."""
        return sorted(self._factories)

    def create(self, name: str, **options: Any) -> Detector:
        """Build the backend ``name`` with its options; raises ValueError listing the valid names when unknown."""
        try:
            factory = self._factories[name]
        except KeyError:
            raise ValueError(f"unknown detector backend {name!r}; valid names: {', '.join(self.names())}") from None
        return factory(**options)


def validate_points(points: npt.ArrayLike) -> tuple[F32, int]:
    """Check an ``(N, 4+)`` point array; return it as float32 without non-finite rows, and how many were dropped.

    Raises:
        ValueError: on a wrong shape (not two-dimensional or fewer than 4 columns).
    """
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] < 4:
        raise ValueError(f"points must have shape (N, 4+) [x, y, z, intensity, ...], got {arr.shape}")
    arr32 = arr.astype(np.float32, copy=False)
    finite = np.isfinite(arr32[:, :4]).all(axis=1)
    if finite.all():
        return arr32, 0
    return arr32[finite], int((~finite).sum())
