"""The detector backends known to the project, by name (one :class:`~shared.registry.Registry`).

A backend is listed as ``name -> "module:factory"``; the module is imported only when the backend is created, so a
backend with heavy dependencies (torch) costs nothing until used. To add a backend, register one entry on
:data:`BACKENDS` (its factory takes keyword options and returns a :class:`~services.detector.base.Detector`); how
it derives its options for a sensor model goes in :mod:`services.detector.presets`.
"""

from __future__ import annotations

from typing import Any

from services.detector.base import Detector, DetectorFactory
from shared.registry import Registry

BACKENDS: Registry[DetectorFactory] = Registry("detector backend")
BACKENDS.register("geometric", "services.detector.geometric:create")
BACKENDS.register("pillars", "services.detector.pillars.backend:create")
BACKENDS.register("geometric+pointnet", "services.detector.pointnet.backend:create")


def create_detector(name: str, **options: Any) -> Detector:
    """Build the backend ``name`` with its options (ValueError listing the valid names when unknown)."""
    return BACKENDS.get(name)(**options)
