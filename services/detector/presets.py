"""Per sensor-model settings of the geometric detector that follow from the sensor (not from the scene).

Angular resolution drives the expected point count in the score; the intensity scale drives the descriptor's
histogram. Values: KITTI's Velodyne HDL-64E about 0.17 deg horizontal x 0.4 deg vertical at 10 Hz, reflectance in
[0, 1]; Hesai QT128 0.4 deg azimuth steps and about 0.8 deg average channel spacing over its 105 deg field,
intensity 0..255; XT32 0.18 deg x 1 deg; QT64 0.6 deg x 1.6 deg. Lowest beams: HDL-64E -24.8 deg, QT128 -52.6 deg,
QT64 -52.1 deg, XT32 -16 deg.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from shared.config import deep_merge
from shared.registry import Registry

SENSOR_PRESETS: dict[str, dict[str, Any]] = {
    "kitti": {
        "score": {"horizontal_resolution_deg": 0.17, "vertical_resolution_deg": 0.4, "fov_min_elevation_deg": -24.8},
        "features": {"intensity_max": 1.0},
    },
    "qt128": {
        "score": {"horizontal_resolution_deg": 0.4, "vertical_resolution_deg": 0.8, "fov_min_elevation_deg": -52.6},
        "features": {"intensity_max": 255.0},
    },
    "xt32": {
        "score": {"horizontal_resolution_deg": 0.18, "vertical_resolution_deg": 1.0, "fov_min_elevation_deg": -16.0},
        "features": {"intensity_max": 255.0},
    },
    "qt64": {
        "score": {"horizontal_resolution_deg": 0.6, "vertical_resolution_deg": 1.6, "fov_min_elevation_deg": -52.1},
        "features": {"intensity_max": 255.0},
    },
}


def with_preset(model: str, options: dict[str, Any] | None = None) -> dict[str, Any]:
    """Geometric detector options for a sensor model: the preset, overridden by ``options`` (nested dicts merge).

    Raises:
        ValueError: for an unknown model, listing the valid ones.
    """
    if model not in SENSOR_PRESETS:
        raise ValueError(f"unknown sensor model {model!r}; valid: {', '.join(sorted(SENSOR_PRESETS))}")
    return deep_merge(SENSOR_PRESETS[model], options or {})


def geometric_options(model: str, options: dict[str, Any], state_path: Path | None) -> dict[str, Any]:
    """The geometric backend's options for a sensor model: the sensor preset overridden by ``options``,
    ``static_sensor`` (background model on) unless the sensor is a moving KITTI vehicle, and the background file
    ``state_path`` (unless ``options`` name one) for a static sensor."""
    opts = with_preset(model, options)
    opts.setdefault("static_sensor", model != "kitti")
    if state_path is not None and opts["static_sensor"]:
        background = dict(opts.get("background", {}))
        background.setdefault("path", str(state_path))
        opts["background"] = background
    return opts


def check_geometric_options(options: dict[str, Any]) -> None:
    """Raise ``ValueError`` (a pydantic ``ValidationError``) for options the geometric backend refuses."""
    from services.detector.geometric import GeometricConfig

    GeometricConfig.model_validate(options)


def pointnet_options(model: str, options: dict[str, Any], state_path: Path | None) -> dict[str, Any]:
    """The ``geometric+pointnet`` backend's options: its ``geometric`` part derived as the geometric backend's
    (:func:`geometric_options`), the rest as given."""
    opts = dict(options)
    opts["geometric"] = geometric_options(model, dict(opts.get("geometric", {})), state_path)
    return opts


def check_pointnet_options(options: dict[str, Any]) -> None:
    """Raise ``ValueError`` for ``geometric+pointnet`` options whose geometric part the geometric backend refuses."""
    check_geometric_options(dict(options.get("geometric", {})))


def _as_given(model: str, options: dict[str, Any], state_path: Path | None) -> dict[str, Any]:
    return dict(options)


def _no_check(options: dict[str, Any]) -> None:
    return None


#: Per backend, how it derives its options for a sensor model (backends absent here take the options as given:
#: the presets are geometric settings).
OPTION_BUILDERS: Registry[Callable[[str, dict[str, Any], Path | None], dict[str, Any]]] = Registry("backend options")
OPTION_BUILDERS.register("geometric", geometric_options)
OPTION_BUILDERS.register("geometric+pointnet", pointnet_options)
#: Per backend, a check of its options that runs at start (before the first frame); absent: none.
OPTION_CHECKS: Registry[Callable[[dict[str, Any]], None]] = Registry("backend option check")
OPTION_CHECKS.register("geometric", check_geometric_options)
OPTION_CHECKS.register("geometric+pointnet", check_pointnet_options)


def backend_options(
    backend: str, model: str, options: dict[str, Any] | None = None, state_path: Path | None = None
) -> dict[str, Any]:
    """The options a detector backend gets for a sensor model (and its per-sensor state file ``state_path``).

    The backend's entry in :data:`OPTION_BUILDERS` derives them (the geometric backend: :func:`geometric_options`);
    every other backend (e.g. ``pillars``) takes ``options`` as given.
    """
    build = OPTION_BUILDERS.get(backend) if backend in OPTION_BUILDERS else _as_given
    return build(model, dict(options or {}), state_path)


def check_options(backend: str, options: dict[str, Any]) -> None:
    """Raise ``ValueError`` for backend options the backend refuses (so that bad options fail at start)."""
    check = OPTION_CHECKS.get(backend) if backend in OPTION_CHECKS else _no_check
    check(options)
