"""Option presets that reproduce the reference drivers' output, for users comparing against them.

* ``nebula`` (tier4/nebula): per-channel cut on the corrected azimuth at 0 deg, no firing-time correction, the
  sensor's range limits plus nebula's default 0.3-300 m, dual-return near-duplicate filter at 0.1 m, points in
  channel order, the Hesai native axes.
* ``sdk`` (HesaiLidar SDK 2.0): cut when a packet's azimuth crosses 0 deg, firing-time correction on (the SDK
  applies it when a firetime file is loaded), no range limits, no dual-return filtering, block order, angles in
  the SDK's 1/25600 deg units, the Hesai native axes. The SDK's zero-filled slots are a separate option.
* ``default``: the ingest service's settings: per-channel cut, firing-time correction, the sensor's limits,
  the dual-return filter, the Contracts' sensor frame (x forward, y left, z up).
"""

from __future__ import annotations

from typing import Any, Literal

from services.ingestor.frames import AssemblerConfig
from shared.hesai.decoder import DecoderConfig

Profile = Literal["default", "nebula", "sdk"]
PROFILES: tuple[str, ...] = ("default", "nebula", "sdk")

_DECODER_PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    "nebula": {
        "firetime_correction": False,
        "min_range_m": 0.3,
        "max_range_m": 300.0,
        "sensor_range_limits": True,
        "dual_return_filter": True,
        "dual_return_distance_threshold_m": 0.1,
        "point_order": "channel",
        "axes": "hesai",
    },
    "sdk": {
        "firetime_correction": True,
        "min_range_m": 0.0,
        "max_range_m": 1000.0,
        "sensor_range_limits": False,
        "dual_return_filter": False,
        "point_order": "block",
        "axes": "hesai",
        "sdk_angle_units": True,
    },
}
_ASSEMBLER_PRESETS: dict[str, dict[str, Any]] = {
    "default": {},
    "nebula": {"cut": "channel", "cut_angle_deg": 0.0},
    "sdk": {"cut": "packet", "cut_angle_deg": 0.0},
}


def profile_configs(profile: str, model: str = "qt128", **overrides: Any) -> tuple[DecoderConfig, AssemblerConfig]:
    """Decoder and assembler configs of a profile, with ``overrides`` (fields of either config) applied.

    Raises:
        ValueError: unknown profile or override name (the message lists the valid ones).
    """
    if profile not in _DECODER_PRESETS:
        raise ValueError(f"unknown profile {profile!r}; valid: {list(PROFILES)}")
    dec = {"model": model, **_DECODER_PRESETS[profile]}
    asm = dict(_ASSEMBLER_PRESETS[profile])
    for key, value in overrides.items():
        if key in DecoderConfig.model_fields:
            dec[key] = value
        elif key in AssemblerConfig.model_fields:
            asm[key] = value
        else:
            valid = sorted([*DecoderConfig.model_fields, *AssemblerConfig.model_fields])
            raise ValueError(f"unknown option {key!r}; valid: {valid}")
    return DecoderConfig(**dec), AssemblerConfig(**asm)
