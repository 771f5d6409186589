"""The detector interface shared by every backend (the backends by name: :mod:`services.detector.registry`).

A detector is pure: points in the sensor frame and the sensor pose go in, person boxes in the site frame come out.
It imports no transport, codec or metrics library, so the offline evaluation and the live worker run the same code.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, Protocol, TypeVar, runtime_checkable

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel

from shared.detections import Detections
from shared.geometry import Pose

__all__ = ["F32", "Detections", "Detector", "DetectorFactory", "Relearnable", "validate_points"]

F32 = npt.NDArray[np.float32]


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


@runtime_checkable
class Relearnable(Protocol):
    """A backend with learned per-sensor state (a background) that can start learning afresh."""

    def relearn_background(self) -> None:
        """Start a new learning period."""
        ...


DetectorFactory = Callable[..., Detector]


ConfigT = TypeVar("ConfigT", bound=BaseModel)


def backend_config(cls: type[ConfigT], config: ConfigT | Mapping[str, Any] | None) -> ConfigT:
    """A backend's options: ``config`` itself, the defaults for None, or a mapping validated into ``cls``.

    Raises:
        pydantic.ValidationError: a mapping with unknown or out-of-range options.
    """
    if config is None:
        return cls()
    if isinstance(config, cls):
        return config
    return cls.model_validate(dict(config))


def validate_points(points: npt.ArrayLike) -> tuple[F32, int]:
    """Check an ``(N, 4+)`` point array; return it as float32 without non-finite rows, and how many were dropped.

    Raises:
        ValueError: on a wrong shape (not two-dimensional or fewer than 4 columns).
    """
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] < 4:
        raise ValueError(f"points must have shape (N, 4+) [x, y, z, intensity, ...], got {arr.shape}")
    arr32 = arr.astype(np.float32, copy=False)
    # Fast path: a finite sum means every value is finite (NaN and inf propagate; an overflow to inf of finite
    # values only sends the frame down the row-wise check).
    with np.errstate(over="ignore", invalid="ignore"):
        if np.isfinite(arr32[:, :4].sum()):
            return arr32, 0
    finite = np.isfinite(arr32[:, :4]).all(axis=1)
    if finite.all():
        return arr32, 0
    return arr32[finite], int((~finite).sum())
