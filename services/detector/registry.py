"""The detector backends known to the project, loaded lazily by name.

A backend is listed as ``name -> "module:factory"``; the module is imported only when the backend is created, so a
backend with heavy dependencies (torch) costs nothing until used. To add a backend, add one entry to
``BUILTIN_BACKENDS`` (its factory takes keyword options and returns a :class:`~services.detector.base.Detector`).
"""

from __future__ import annotations

import importlib
from typing import Any

from services.detector.base import Detector, DetectorRegistry

BUILTIN_BACKENDS: dict[str, str] = {
    "geometric": "services.detector.geometric:create",
    "pillars": "services.detector.pillars.backend:create",
}


def _lazy(target: str) -> Any:
    module_name, _, attr = target.partition(":")

    def factory(**options: Any) -> Detector:
        module = importlib.import_module(module_name)
        built: Detector = getattr(module, attr)(**options)
        return built

    return factory


def default_registry() -> DetectorRegistry:
    """A new registry holding every built-in backend."""
    registry = DetectorRegistry()
    for name, target in BUILTIN_BACKENDS.items():
        registry.register(name, _lazy(target))
    return registry


def create_detector(name: str, **options: Any) -> Detector:
    """Build the backend ``name`` (ValueError listing the valid names when unknown)."""
    return default_registry().create(name, **options)
