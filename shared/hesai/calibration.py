"""Hesai calibration files: per-channel angle corrections and firing times.

The nominal files for every supported model ship inside this package (``calib/``), so a decoder works with
no external files; a unit's own calibration is loaded from a path instead.

Angle correction CSV (all models): a header line, then one ``id, elevation_deg, azimuth_offset_deg`` row per
channel, ids in order 1..N. A first line starting ``EEFF`` is a version line followed by the header.
Rows that do not have exactly three fields (e.g. a trailing hash line) are ignored.

Firetime CSV (QT128): ``EEFF,...`` version line, ``...,LoopNum,<n>`` line, a column header line, then rows of
``channel_loop1, time_us, channel_loop2, time_us, ...`` in firing order; ``0`` channels are padding.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import numpy.typing as npt

from shared.hesai.models import get_model

_CALIB_PACKAGE = "shared.hesai.calib"


class CalibrationError(ValueError):
    """A calibration file is malformed or does not fit the sensor."""


@dataclass(frozen=True)
class AngleCalibration:
    """Per-channel angles, index = 0-based channel (ring).

    Attributes:
        elevation_deg: float64 (C,), elevation of each channel in degrees, up positive.
        azimuth_offset_deg: float64 (C,), horizontal offset added to the block azimuth, degrees, clockwise
            seen from above (the Hesai convention).
    """

    elevation_deg: npt.NDArray[np.float64]
    azimuth_offset_deg: npt.NDArray[np.float64]

    @property
    def n_channels(self) -> int:
        """Number of channels described."""
        return int(self.elevation_deg.shape[0])


@dataclass(frozen=True)
class FiretimeTable:
    """Firing delay of each channel within its firing round, per firing sequence (loop).

    Attributes:
        firetime_us: float64 (L, C): delay in microseconds of channel c (0-based) in loop l; 0 where the
            channel does not fire in that loop.
    """

    firetime_us: npt.NDArray[np.float64]

    @property
    def n_loops(self) -> int:
        """Number of firing sequences."""
        return int(self.firetime_us.shape[0])


def _read_text(source: str | Path | None, model: str, kind: str) -> str:
    """The file at ``source``, or the model's nominal ``kind`` ("angle" or "firetime") file in the package."""
    if source is None:
        spec = get_model(model)
        name = spec.angle_file if kind == "angle" else spec.firetime_file
        if name is None:
            raise CalibrationError(f"model {model!r} has no nominal {kind} file")
        return resources.files(_CALIB_PACKAGE).joinpath(name).read_text(encoding="utf-8")
    return Path(source).read_text(encoding="utf-8")


def parse_angle_csv(text: str, n_channels: int | None = None) -> AngleCalibration:
    """Parse an angle correction CSV (see the module docstring).

    Args:
        text: the file's text.
        n_channels: expected channel count, or None to accept any.

    Raises:
        CalibrationError: ids out of order, no rows, or a channel count other than ``n_channels``.
    """
    lines = text.splitlines()
    if not lines:
        raise CalibrationError("empty angle correction file")
    skip = 2 if lines[0].strip().upper().startswith("EEFF") else 1
    elevation: list[float] = []
    azimuth: list[float] = []
    for line_no, line in enumerate(lines[skip:], start=skip + 1):
        fields = [f.strip() for f in line.split(",")]
        if len(fields) != 3:
            continue
        try:
            laser_id = int(fields[0])
            elev, azim = float(fields[1]), float(fields[2])
        except ValueError as exc:
            raise CalibrationError(f"line {line_no}: not numeric: {line!r}") from exc
        if laser_id != len(elevation) + 1:
            raise CalibrationError(f"line {line_no}: laser id {laser_id}, expected {len(elevation) + 1}")
        elevation.append(elev)
        azimuth.append(azim)
    if not elevation:
        raise CalibrationError("angle correction file has no channel rows")
    if n_channels is not None and len(elevation) != n_channels:
        raise CalibrationError(f"angle correction file has {len(elevation)} channels, expected {n_channels}")
    return AngleCalibration(np.asarray(elevation, np.float64), np.asarray(azimuth, np.float64))


def parse_firetime_csv(text: str, n_channels: int) -> FiretimeTable:
    """Parse a firetime CSV (see the module docstring) into a (loops, channels) table in microseconds.

    Raises:
        CalibrationError: missing loop count, bad numbers or channel ids outside 1..n_channels.
    """
    lines = [ln for ln in text.splitlines() if ln.strip()]
    n_loops = 0
    start = 0
    for i, line in enumerate(lines[:4]):
        fields = [f.strip() for f in line.split(",")]
        if "LoopNum" in fields:
            try:
                n_loops = int(fields[fields.index("LoopNum") + 1])
            except (IndexError, ValueError) as exc:
                raise CalibrationError(f"bad LoopNum line: {line!r}") from exc
        if fields and fields[0].startswith("Loop1"):
            start = i + 1
    if n_loops <= 0 or start == 0:
        raise CalibrationError("firetime file lacks the LoopNum line or the Loop1 column header")
    table = np.zeros((n_loops, n_channels), np.float64)
    for line in lines[start:]:
        fields = [f.strip() for f in line.split(",")]
        if len(fields) < 2 * n_loops:
            continue
        try:
            values = [float(f) for f in fields[: 2 * n_loops]]
        except ValueError as exc:
            raise CalibrationError(f"not numeric: {line!r}") from exc
        for loop in range(n_loops):
            channel = int(values[2 * loop])
            if channel == 0:
                continue
            if not 1 <= channel <= n_channels:
                raise CalibrationError(f"channel {channel} outside 1..{n_channels}")
            table[loop, channel - 1] = values[2 * loop + 1]
    return FiretimeTable(table)


def load_angle_calibration(model: str, path: str | Path | None = None) -> AngleCalibration:
    """Load the angle calibration for ``model``: the unit's file at ``path``, or the nominal one if None."""
    return parse_angle_csv(_read_text(path, model, "angle"))


def load_firetime_table(model: str, n_channels: int, path: str | Path | None = None) -> FiretimeTable:
    """Load the firetime table for ``model``: the file at ``path``, or the nominal one if None."""
    return parse_firetime_csv(_read_text(path, model, "firetime"), n_channels)
