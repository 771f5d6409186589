"""Per sensor-model settings of the geometric detector that follow from the sensor (not from the scene).

Angular resolution drives the expected point count in the score; the intensity scale drives the descriptor's
histogram. Values: KITTI's Velodyne HDL-64E about 0.17 deg horizontal x 0.4 deg vertical at 10 Hz, reflectance in
[0, 1]; Hesai QT128 0.4 deg azimuth steps and about 0.8 deg average channel spacing over its 105 deg field,
intensity 0..255; XT32 0.18 deg x 1 deg; QT64 0.6 deg x 1.6 deg. Lowest beams: HDL-64E -24.8 deg, QT128 -52.6 deg,
QT64 -52.1 deg, XT32 -16 deg.
"""

from __future__ import annotations

from typing import Any

from shared.config import deep_merge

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


def backend_options(backend: str, model: str, options: dict[str, Any] | None = None) -> dict[str, Any]:
    """The options a detector backend gets for a sensor model.

    The geometric backend gets the sensor preset overridden by ``options``, and ``static_sensor`` (background
    model on) unless the sensor is a moving KITTI vehicle; every other backend (e.g. ``pillars``) takes
    ``options`` as given, since the presets are geometric settings.
    """
    if backend != "geometric":
        return dict(options or {})
    opts = with_preset(model, options)
    opts.setdefault("static_sensor", model != "kitti")
    return opts
