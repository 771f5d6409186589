"""Per sensor-model settings of the geometric detector that follow from the sensor (not from the scene).

Angular resolution drives the expected point count in the score; the intensity scale drives the descriptor's
histogram. Values: KITTI's Velodyne HDL-64E about 0.17 deg horizontal x 0.4 deg vertical at 10 Hz, reflectance in
[0, 1]; Hesai QT128 0.4 deg azimuth steps and about 0.8 deg average channel spacing over its 105 deg field,
intensity 0..255; XT32 0.18 deg x 1 deg; QT64 0.6 deg x 1.6 deg. Lowest beams: HDL-64E -24.8 deg, QT128 -52.6 deg,
QT64 -52.1 deg, XT32 -16 deg.
"""

from __future__ import annotations

from typing import Any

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


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def with_preset(model: str, options: dict[str, Any] | None = None) -> dict[str, Any]:
    """Detector options for a sensor model: the preset, overridden by ``options`` (nested dicts merge).

    Raises:
        ValueError: for an unknown model, listing the valid ones.
    """
    if model not in SENSOR_PRESETS:
        raise ValueError(f"unknown sensor model {model!r}; valid: {', '.join(sorted(SENSOR_PRESETS))}")
    return _merge(SENSOR_PRESETS[model], options or {})
