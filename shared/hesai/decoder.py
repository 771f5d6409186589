"""Vectorised Hesai packet decoder (QT128 protocol 3.2, XT32 6.1, QT64 3.1).

``HesaiDecoder.decode`` takes a batch of UDP payloads and returns every point of the valid ones in one pass of
numpy operations over all packets (no per-point Python). Per packet it validates the start bytes, the protocol
version, the header against the model, the length against the header flags, the return mode and (optionally)
the CRC-32/MPEG-2 checksums; every rejected datagram is counted under a reason in ``DecodedBatch.drops``.

Point maths (Hesai native frame): d = raw * dis_unit, phi = block_azimuth + offset[ch] (+ firing-time term
for QT128), theta = elevation[ch]; x = d cos(theta) sin(phi), y = d cos(theta) cos(phi), z = d sin(theta),
azimuth 0 along +y, clockwise seen from above. The default output axes are the Contracts' sensor frame
(x forward, y left, z up): x_sensor = y_hesai, y_sensor = -x_hesai.
"""

from __future__ import annotations

import sys
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, field_validator

from shared.hesai import MODELS
from shared.hesai.calibration import (
    AngleCalibration,
    CalibrationError,
    load_angle_calibration,
    load_firetime_table,
)
from shared.hesai.crc import crc32_mpeg2_rows
from shared.hesai.models import Layout, ModelSpec, get_model


class ReturnKind(IntEnum):
    """Which echo a point is (``return_id`` in PointFrames)."""

    UNKNOWN = 0
    FIRST = 1
    SECOND = 2
    LAST = 3
    STRONGEST = 4
    SECOND_STRONGEST = 5
    IDENTICAL = 6  # both returns of a dual-return pair agree (the first was dropped as a (near-)duplicate)


#: Return mode byte -> the meaning of each block of a return group.
RETURN_MODES: dict[int, tuple[ReturnKind, ...]] = {
    0x33: (ReturnKind.FIRST,),
    0x34: (ReturnKind.SECOND,),
    0x37: (ReturnKind.STRONGEST,),
    0x38: (ReturnKind.LAST,),
    0x39: (ReturnKind.LAST, ReturnKind.STRONGEST),
    0x3A: (ReturnKind.FIRST, ReturnKind.SECOND),
    0x3B: (ReturnKind.FIRST, ReturnKind.LAST),
    0x3C: (ReturnKind.FIRST, ReturnKind.STRONGEST),
    0x3E: (ReturnKind.STRONGEST, ReturnKind.SECOND_STRONGEST),
}

#: Every reason a datagram can be dropped by the decoder.
DROP_REASONS: tuple[str, ...] = (
    "too_short",
    "bad_magic",
    "fault_message",
    "other_protocol",
    "bad_header",
    "unsupported_layout",
    "length_mismatch",
    "unknown_return_mode",
    "bad_time",
    "bad_azimuth",
    "crc",
)

# internal reason codes (index into DROP_REASONS, +1; 0 = accepted)
_OK = 0
_CODE = {reason: i + 1 for i, reason in enumerate(DROP_REASONS)}

_RETURN_TABLE = np.zeros((256, 2), np.uint8)  # return mode -> labels of (block 0, block 1) of a group
_N_RETURNS = np.zeros(256, np.int64)  # return mode -> returns per group, 0 = unknown
for _mode, _kinds in RETURN_MODES.items():
    _N_RETURNS[_mode] = len(_kinds)
    _RETURN_TABLE[_mode, : len(_kinds)] = _kinds


_LITTLE_ENDIAN = sys.byteorder == "little"
_AZ_STEPS = 36000  # block azimuths per turn (0.01 deg)
_UNIT_CACHE_BYTES = 16 << 20  # bound of the cached unit-direction rows per decoder
_UNIT_CACHE_RPMS = 16  # motor speeds cached at once
_MAX_RPM = 1200  # the fastest motor speed of the supported models (20 Hz)


class DecoderConfig(BaseModel):
    """Options of the Hesai decoder (one sensor)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    model: str = Field(
        "qt128",
        description="Sensor model (packet protocol), a name of the registry shared.hesai.MODELS.",
        json_schema_extra={"enum": [*MODELS.names()]},
    )
    angle_calibration_path: str | None = Field(
        None, description="The unit's angle correction CSV; None uses the nominal file shipped in the package."
    )
    firetime_path: str | None = Field(
        None, description="Firetime CSV (QT128); None uses the nominal file shipped in the package."
    )
    firetime_correction: bool = Field(
        True, description="Add the firing-time azimuth term (QT128; rpm * 6e-6 deg per us of delay)."
    )
    min_range_m: float = Field(0.0, ge=0.0, description="Drop points closer than this, metres.")
    max_range_m: float = Field(1000.0, gt=0.0, description="Drop points farther than this, metres.")
    sensor_range_limits: bool = Field(
        True, description="Also apply the model's own valid range (QT128 0.05-50 m, XT32 0.05-120, QT64 0.1-60)."
    )
    dual_return_filter: bool = Field(
        True,
        description="In dual-return mode drop the first block's echo when it equals the second's or lies "
        "within dual_return_distance_threshold_m of it (the second block's copy is kept).",
    )
    dual_return_distance_threshold_m: float = Field(
        0.1, ge=0.0, description="Near-duplicate distance for the dual-return filter, metres."
    )
    emit_zero_slots: bool = Field(
        False, description="Emit every slot, with (0, 0, 0) where there is no return (the SDK's habit)."
    )
    axes: Literal["sensor", "hesai"] = Field(
        "sensor", description="'sensor': x forward, y left, z up (Contracts); 'hesai': the native frame."
    )
    point_order: Literal["channel", "block"] = Field(
        "channel",
        description="'channel': per firing round channel by channel, returns inside (nebula); "
        "'block': block by block, channels inside (Hesai SDK).",
    )
    verify_crc: bool = Field(False, description="Check the CRC-32/MPEG-2 checksums (QT128) and drop failures.")
    sdk_angle_units: bool = Field(
        False, description="Truncate calibration angles to the Hesai SDK's 1/25600 deg units (to match its output)."
    )

    @field_validator("model")
    @classmethod
    def _registered_model(cls, v: str) -> str:
        MODELS.get(v)  # ValueError listing the registered names
        return v


@dataclass
class PacketInfo:
    """Per-packet fields of the accepted packets of a batch (arrays of length P, arrival order).

    Attributes:
        stamp_ns: int64 sensor time of the packet (UTC date + microseconds), ns since the Unix epoch.
        recv_ns: int64 host receive time, ns.
        azimuth_cdeg: uint16 (P, G) raw azimuth of each firing group's first block, 0.01 deg.
        udp_sequence: int64 u32 sequence number, or -1 when the packet carries none.
        return_mode: uint8 return mode byte.
        motor_rpm: uint16 motor speed.
        lidar_state: int16 functional-safety lidar state (0 init, 1 normal, 2 fault, ...), -1 if absent.
        fault_code: int32 functional-safety fault code (0 = none), -1 if absent.
        fault_count: int16 number of active fault codes, -1 if absent.
        source_index: int64 index of each packet in the input batch.
    """

    stamp_ns: npt.NDArray[np.int64]
    recv_ns: npt.NDArray[np.int64]
    azimuth_cdeg: npt.NDArray[np.uint16]
    udp_sequence: npt.NDArray[np.int64]
    return_mode: npt.NDArray[np.uint8]
    motor_rpm: npt.NDArray[np.uint16]
    lidar_state: npt.NDArray[np.int16]
    fault_code: npt.NDArray[np.int32]
    fault_count: npt.NDArray[np.int16]
    source_index: npt.NDArray[np.int64]

    @property
    def count(self) -> int:
        """Number of packets."""
        return int(self.stamp_ns.shape[0])


@dataclass
class DecodedBatch:
    """All points of one batch of packets, in output order.

    Attributes:
        packets: per-packet fields.
        group_azimuth_deg: float64 (P, G) raw azimuth of each firing group (G = blocks / returns), degrees.
        azimuth_terms_deg: float64 (T, C) per-channel azimuth terms (offset + firing-time shift), one row per
            (motor speed, firing sequence) seen in the batch.
        term_index: int64 (P, G) row of ``azimuth_terms_deg`` that applies to each firing group.
        points: float32 (N, 4): x, y, z in metres (in the configured axes) and intensity.
        intensity: uint8 (N,) reflectivity.
        ring: uint16 (N,) 0-based channel.
        return_id: uint8 (N,) ``ReturnKind``.
        return_index: uint8 (N,) 1 for the second echo of a pair whose first echo is kept too, else 0.
        time_ns: int64 (N,) absolute sensor time of each point, ns.
        packet: int32 (N,) index of the point's packet in ``packets``.
        group: int16 (N,) firing group of the point within its packet.
        drops: datagrams dropped, by reason.
    """

    packets: PacketInfo
    group_azimuth_deg: npt.NDArray[np.float64]
    azimuth_terms_deg: npt.NDArray[np.float64]
    term_index: npt.NDArray[np.int64]
    points: npt.NDArray[np.float32]
    intensity: npt.NDArray[np.uint8]
    ring: npt.NDArray[np.uint16]
    return_id: npt.NDArray[np.uint8]
    return_index: npt.NDArray[np.uint8]
    time_ns: npt.NDArray[np.int64]
    packet: npt.NDArray[np.int32]
    group: npt.NDArray[np.int16]
    drops: Counter[str] = field(default_factory=Counter)

    @property
    def n_points(self) -> int:
        """Number of points."""
        return int(self.points.shape[0])

    @property
    def xyz(self) -> npt.NDArray[np.float32]:
        """(N, 3) view of the coordinates."""
        return self.points[:, :3]

    @property
    def n_groups(self) -> int:
        """Firing groups per packet (G)."""
        return int(self.group_azimuth_deg.shape[1])

    def firing_azimuth(self, rows: npt.NDArray[np.int64]) -> npt.NDArray[np.float64]:
        """Corrected azimuth in [0, 360) of every channel of the given firing rows (flat index p * G + g)."""
        out = (
            self.group_azimuth_deg.reshape(-1)[rows][:, None]
            + self.azimuth_terms_deg[self.term_index.reshape(-1)[rows]]
        )
        np.subtract(out, 360.0, out=out, where=out >= 360.0)  # the sum lies in (-360, 720)
        np.add(out, 360.0, out=out, where=out < 0.0)
        return out

    @property
    def firing_azimuth_deg(self) -> npt.NDArray[np.float64]:
        """float64 (P, G, C): corrected azimuth of every channel of every firing group, returned or not."""
        P, G = self.group_azimuth_deg.shape
        return self.firing_azimuth(np.arange(P * G)).reshape(P, G, -1)


def _u16(a: npt.NDArray[np.uint8], off: int) -> npt.NDArray[np.int64]:
    return a[:, off].astype(np.int64) | (a[:, off + 1].astype(np.int64) << 8)


def _u32(a: npt.NDArray[np.uint8], off: int) -> npt.NDArray[np.int64]:
    return _u16(a, off) | (_u16(a, off + 2) << 16)


_TrigTables = tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.float64]]


def _distinct(a: npt.NDArray[Any]) -> npt.NDArray[Any]:
    """Sorted distinct values; cheap when they are all the same (the usual case in a batch)."""
    if a.size == 0 or (a == a[0]).all():
        return a[:1]
    return np.unique(a)


def _days_from_civil(
    year: npt.NDArray[np.int64], month: npt.NDArray[np.int64], day: npt.NDArray[np.int64]
) -> npt.NDArray[np.int64]:
    """Days since 1970-01-01 of proleptic Gregorian dates (vectorised; month 1..12)."""
    y = year - (month <= 2)
    era = np.floor_divide(y, 400)
    yoe = y - era * 400
    mp = (month + 9) % 12
    doy = (153 * mp + 2) // 5 + day - 1
    doe = yoe * 365 + yoe // 4 - yoe // 100 + doy
    return era * 146097 + doe - 719468


class HesaiDecoder:
    """Decodes batches of one model's packets into points (see the module docstring).

    A decoder keeps caches (per-speed angle tables, the unit directions of the firing azimuths it has seen), so
    use one per thread (each ``Ingestor`` builds its own).

    Args:
        config: decoder options.
        calibration: angle calibration to use instead of ``config.angle_calibration_path`` / the nominal file.

    Raises:
        CalibrationError: a calibration file does not fit the model.
    """

    def __init__(self, config: DecoderConfig | None = None, calibration: AngleCalibration | None = None) -> None:
        self.config = config or DecoderConfig()
        self.spec: ModelSpec = get_model(self.config.model)
        spec = self.spec
        cal = calibration or load_angle_calibration(spec.name, self.config.angle_calibration_path)
        if cal.n_channels != spec.n_channels:
            raise CalibrationError(f"{spec.name} needs {spec.n_channels} channels, calibration has {cal.n_channels}")
        if self.config.sdk_angle_units:
            q = 1.0 / 25600.0
            cal = AngleCalibration(np.trunc(cal.elevation_deg / q) * q, np.trunc(cal.azimuth_offset_deg / q) * q)
        self.calibration = cal
        elev = np.deg2rad(cal.elevation_deg)
        self._cos_el = np.cos(elev)
        self._sin_el = np.sin(elev)
        self._offset_deg = cal.azimuth_offset_deg
        if spec.firetime_file is not None:
            table = load_firetime_table(spec.name, spec.n_channels, self.config.firetime_path)
            if table.n_loops != spec.n_loops:
                raise CalibrationError(f"firetime file has {table.n_loops} loops, expected {spec.n_loops}")
            self._firetime_us = table.firetime_us
            self._channel_time_ns = np.rint(table.firetime_us * 1000.0).astype(np.int64)
        else:
            self._firetime_us = np.zeros((spec.n_loops, spec.n_channels))
            self._channel_time_ns = spec.channel_time_ns
        self._apply_firetime = self.config.firetime_correction and spec.firetime_file is not None
        lo, hi = self.config.min_range_m, self.config.max_range_m
        if self.config.sensor_range_limits:
            lo, hi = max(lo, spec.min_range_m), min(hi, spec.max_range_m)
        self._min_range = np.float32(lo)
        self._max_range = np.float32(hi)
        self._dual_threshold = np.float32(self.config.dual_return_distance_threshold_m)
        # angle-sum tables for sin/cos of (block azimuth + channel term), keyed by rpm (bounded cache)
        self._trig_cache: dict[int, _TrigTables] = {}
        self._range_cache: dict[int, npt.NDArray[np.float32]] = {}
        self._raw_range_cache: dict[int, tuple[int, int]] = {}
        self._layouts: dict[int, Layout | None] = {}
        self._template_cache: dict[tuple[int, int], npt.NDArray[np.int64]] = {}
        # unit directions of whole firing groups, one (C, 4) row per (motor speed, firing sequence, block
        # azimuth) seen: the sensor fires at the same azimuths every turn, so a turn's rows are reused
        self._unit_lut: dict[int, npt.NDArray[np.int32]] = {}  # rpm -> row by loop * 36000 + azimuth
        self._unit_table = np.empty((0, spec.n_channels, 4), np.float32)
        self._unit_count = 0
        self._unit_max_rows = max(2048, _UNIT_CACHE_BYTES // (spec.n_channels * 16))

    def max_azimuth_term_deg(self, max_rpm: int = _MAX_RPM) -> float:
        """The largest magnitude of a channel's azimuth term (offset + firing-time shift up to ``max_rpm``), degrees:
        a firing's channels all lie within this of its block azimuth."""
        shift = np.abs(self._firetime_us).max() * max_rpm * 6e-6 if self._apply_firetime else 0.0
        return float(np.abs(self._offset_deg).max() + shift)

    def packet_azimuth_cdeg(self, payload: bytes) -> int:
        """Raw azimuth (0.01 deg) of a datagram's first block, read from its bytes without decoding it; -1 when the
        datagram is not a packet of this model's layout (too short, another start, an unknown layout or length).
        Cheap enough to call per datagram (the ingest watches it to decode as soon as a frame is complete)."""
        n = len(payload)
        if n < 12 or payload[0] != 0xEE or payload[1] != 0xFF:
            return -1
        layout = self._layout(payload[11])
        if layout is None or layout.size != n:
            return -1
        off = layout.body_offset
        return payload[off] | (payload[off + 1] << 8)

    # ------------------------------------------------------------------ validation / extraction
    def _layout(self, flags: int) -> Layout | None:
        """The packet layout for a header flags byte (at most 256 entries, cached per decoder)."""
        if flags not in self._layouts:
            self._layouts[flags] = self.spec.layout(flags)
        return self._layouts[flags]

    def _classify(self, arr: npt.NDArray[np.uint8], length: int) -> npt.NDArray[np.int64]:
        """Reason codes (0 = accepted) for equal-length datagrams stacked as (n, length)."""
        n = arr.shape[0]
        codes = np.zeros(n, np.int64)
        if length < 12:
            codes[:] = _CODE["too_short"]
            if length >= 2:
                codes[(arr[:, 0] == 0xCD) & (arr[:, 1] == 0xDC)] = _CODE["fault_message"]
            return codes
        spec = self.spec
        magic = (arr[:, 0] == 0xEE) & (arr[:, 1] == 0xFF)
        fault = (arr[:, 0] == 0xCD) & (arr[:, 1] == 0xDC)
        proto = (arr[:, 2] == spec.protocol[0]) & (arr[:, 3] == spec.protocol[1])
        header = (arr[:, 6] == spec.n_channels) & (arr[:, 7] == spec.n_blocks) & (arr[:, 9] > 0)
        codes[~header] = _CODE["bad_header"]
        codes[~proto] = _CODE["other_protocol"]
        codes[~magic] = _CODE["bad_magic"]
        codes[fault] = _CODE["fault_message"]
        if length == 99 and not fault.any():
            codes[~magic] = _CODE["fault_message"]
        for flags in _distinct(arr[codes == _OK, 11]):
            rows = (codes == _OK) & (arr[:, 11] == flags)
            layout = self._layout(int(flags))
            if layout is None:
                codes[rows] = _CODE["unsupported_layout"]
            elif layout.size != length:
                codes[rows] = _CODE["length_mismatch"]
            else:
                sub = arr[rows]
                sub_codes = np.zeros(sub.shape[0], np.int64)
                mode = sub[:, layout.return_mode]
                n_ret = _N_RETURNS[mode]
                sub_codes[(n_ret == 0) | (spec.n_blocks % np.maximum(n_ret, 1) != 0)] = _CODE["unknown_return_mode"]
                dt = layout.date_time
                bad_time = (_u32(sub, layout.timestamp_us) >= 1_000_000) | (
                    (sub[:, dt] != 0) & ((sub[:, dt + 1] < 1) | (sub[:, dt + 1] > 12) | (sub[:, dt + 2] < 1))
                )
                sub_codes[(sub_codes == _OK) & bad_time] = _CODE["bad_time"]
                block_len = 2 + spec.n_channels * layout.unit_size
                for b in range(spec.n_blocks):
                    bad_az = _u16(sub, layout.body_offset + b * block_len) >= 36000
                    sub_codes[(sub_codes == _OK) & bad_az] = _CODE["bad_azimuth"]
                if self.config.verify_crc and layout.crcs:
                    ok = np.ones(sub.shape[0], bool)
                    for start, stop, at in layout.crcs:
                        ok &= crc32_mpeg2_rows(sub[:, start:stop]).astype(np.int64) == _u32(sub, at)
                    sub_codes[(sub_codes == _OK) & ~ok] = _CODE["crc"]
                codes[rows] = sub_codes
        return codes

    def decode(
        self, payloads: Sequence[bytes], recv_ns: Sequence[int] | npt.NDArray[np.int64] | None = None
    ) -> DecodedBatch:
        """Decode a batch of UDP payloads (any mix of good and bad datagrams) into points.

        Args:
            payloads: the datagrams, in arrival order.
            recv_ns: host receive time of each datagram (ns); None fills zeros.
        """
        n_in = len(payloads)
        recv = np.zeros(n_in, np.int64) if recv_ns is None else np.asarray(recv_ns, np.int64)
        if recv.shape != (n_in,):
            raise ValueError(f"recv_ns has shape {recv.shape}, expected ({n_in},)")
        lengths = np.fromiter(map(len, payloads), np.int64, n_in)
        codes = np.zeros(n_in, np.int64)
        groups: list[tuple[npt.NDArray[np.int64], npt.NDArray[np.uint8], Layout]] = []
        distinct_lengths = _distinct(lengths)
        for length in distinct_lengths:
            one_length = distinct_lengths.shape[0] == 1  # the usual case: every datagram of the batch
            idx = np.arange(n_in) if one_length else np.flatnonzero(lengths == length)
            length_i = int(length)
            if length_i == 0:
                codes[idx] = _CODE["too_short"]
                continue
            joined = b"".join(payloads if one_length else [payloads[i] for i in idx.tolist()])
            arr = np.frombuffer(joined, np.uint8).reshape(idx.shape[0], length_i)
            sub_codes = self._classify(arr, length_i)
            codes[idx] = sub_codes
            ok = sub_codes == _OK
            if not ok.any():
                continue
            for flags in _distinct(arr[ok, 11]):
                rows = ok & (arr[:, 11] == flags)
                layout = self._layout(int(flags))
                assert layout is not None
                groups.append((idx[rows], arr if rows.all() else np.ascontiguousarray(arr[rows]), layout))
        drops: Counter[str] = Counter()
        bad = codes[codes != _OK]
        if bad.size:
            for code, count in enumerate(np.bincount(bad, minlength=len(DROP_REASONS) + 1).tolist()):
                if count:
                    drops[DROP_REASONS[code - 1]] += count
        return self._decode_accepted(groups, recv, drops)

    def _decode_accepted(
        self,
        groups: list[tuple[npt.NDArray[np.int64], npt.NDArray[np.uint8], Layout]],
        recv: npt.NDArray[np.int64],
        drops: Counter[str],
    ) -> DecodedBatch:
        spec = self.spec
        B, C = spec.n_blocks, spec.n_channels
        order_src = np.concatenate([g[0] for g in groups]) if groups else np.zeros(0, np.int64)
        P = order_src.shape[0]
        modes = np.concatenate([a[:, lay.return_mode] for _s, a, lay in groups]) if groups else np.zeros(0, np.uint8)
        n_returns = _N_RETURNS[modes]
        if P and (n_returns != n_returns[0]).any():  # the return mode changes inside the batch
            return self._split_mixed(groups, recv, drops)
        R = int(n_returns[0]) if P else 1
        G = B // R
        channel_order = self.config.point_order == "channel"
        # position of each accepted packet in arrival order
        rank = np.empty(P, np.int64)
        rank[np.argsort(order_src, kind="stable")] = np.arange(P)
        # slots in output order: (P, G, C, R) for channel order, (P, G, R, C) for block order
        slot_shape = (P, G, C, R) if channel_order else (P, G, R, C)
        dist = np.empty(slot_shape, np.uint16)
        refl = np.empty(slot_shape, np.uint8)
        az = np.empty((P, B), np.int64)
        stamp = np.empty(P, np.int64)
        seq = np.full(P, -1, np.int64)
        mode = np.empty(P, np.uint8)
        rpm = np.empty(P, np.int64)
        mode_flag = np.zeros(P, np.int64)
        dis_unit = np.empty(P, np.int64)
        lidar_state = np.full(P, -1, np.int16)
        fault_code = np.full(P, -1, np.int32)
        fault_count = np.full(P, -1, np.int16)
        start = 0
        for _src, arr, lay in groups:
            n = arr.shape[0]
            rows = rank[start : start + n]
            start += n
            # strided (possibly unaligned) views straight into the packet bytes: one copy per field
            L, u = arr.shape[1], lay.unit_size
            block_len = 2 + C * u
            az[rows] = np.ndarray((n, B), "<u2", buffer=arr, offset=lay.body_offset, strides=(L, block_len))
            unit_strides = (L, R * block_len, block_len, u)
            first = lay.body_offset + 2
            target = slice(None) if len(groups) == 1 else rows
            d_view = np.ndarray((n, G, R, C), "<u2", buffer=arr, offset=first, strides=unit_strides)
            if _LITTLE_ENDIAN and not d_view.flags.aligned:
                # 3-byte units: byte by byte (distance low, high, reflectivity), as strided uint8 copies are about
                # twice as fast as unaligned uint16 ones; the distance bytes land in the little-endian uint16 slots
                b_view = np.ndarray((n, G, R, C, 3), np.uint8, buffer=arr, offset=first, strides=(*unit_strides, 1))
                dist_b = dist.view(np.uint8).reshape((*dist.shape, 2))
                if channel_order:  # one copy per return: the loops run along the channels, not the R returns
                    for r in range(R):
                        for k in range(2):
                            dist_b[target, :, :, r, k] = b_view[:, :, r, :, k]
                        refl[target, :, :, r] = b_view[:, :, r, :, 2]
                else:
                    for k in range(2):
                        dist_b[target, :, :, :, k] = b_view[..., k]
                    refl[target] = b_view[..., 2]
            else:
                r_view = np.ndarray((n, G, R, C), np.uint8, buffer=arr, offset=first + 2, strides=unit_strides)
                if channel_order:  # one copy per return: the loops run along the channels, not the R returns
                    for r in range(R):
                        dist[target, :, :, r] = d_view[:, :, r, :]
                        refl[target, :, :, r] = r_view[:, :, r, :]
                else:
                    dist[target] = d_view
                    refl[target] = r_view
            dis_unit[rows] = arr[:, 9]
            mode[rows] = arr[:, lay.return_mode]
            rpm[rows] = _u16(arr, lay.motor_speed)
            dt = lay.date_time
            year = arr[:, dt].astype(np.int64)
            days = _days_from_civil(1900 + year, arr[:, dt + 1].astype(np.int64), arr[:, dt + 2].astype(np.int64))
            secs = (
                days * 86400
                + arr[:, dt + 3].astype(np.int64) * 3600
                + arr[:, dt + 4].astype(np.int64) * 60
                + arr[:, dt + 5]
            )
            if (year == 0).any():  # year 0: the remaining five bytes are big-endian Unix seconds
                be = np.zeros(n, np.int64)
                for k in range(1, 6):
                    be = (be << 8) | arr[:, dt + k]
                secs = np.where(year == 0, be, secs)
            stamp[rows] = secs * 1_000_000_000 + _u32(arr, lay.timestamp_us) * 1000
            if lay.udp_sequence >= 0:
                seq[rows] = _u32(arr, lay.udp_sequence)
            if lay.mode_flag >= 0:
                mode_flag[rows] = arr[:, lay.mode_flag]
            if lay.functional_safety >= 0:
                fs = lay.functional_safety
                lidar_state[rows] = arr[:, fs + 1] >> 5
                fault_count[rows] = arr[:, fs + 2] >> 4
                fault_code[rows] = _u16(arr, fs + 3)
        source_index = np.sort(order_src)
        packets = PacketInfo(
            stamp_ns=stamp,
            recv_ns=recv[source_index],
            azimuth_cdeg=az[:, ::R].astype(np.uint16),
            udp_sequence=seq,
            return_mode=mode,
            motor_rpm=rpm.astype(np.uint16),
            lidar_state=lidar_state,
            fault_code=fault_code,
            fault_count=fault_count,
            source_index=source_index,
        )
        return self._compute(packets, dist, refl, az, mode_flag, dis_unit, R, G, drops)

    def _split_mixed(
        self,
        groups: list[tuple[npt.NDArray[np.int64], npt.NDArray[np.uint8], Layout]],
        recv: npt.NDArray[np.int64],
        drops: Counter[str],
    ) -> DecodedBatch:
        """Decode a batch whose return mode changes, one run of equal return count at a time."""
        src = np.concatenate([g[0] for g in groups])
        arr_all = {int(i): (a[k], lay) for i_s, a, lay in groups for k, i in enumerate(i_s)}
        order = np.sort(src)
        runs: list[list[int]] = []
        last = -1
        for i in order:
            arr, lay = arr_all[int(i)]
            n = int(_N_RETURNS[arr[lay.return_mode]])
            if n != last:
                runs.append([])
                last = n
            runs[-1].append(int(i))
        parts = []
        for run in runs:
            by_layout: dict[Layout, list[int]] = {}
            for i in run:
                by_layout.setdefault(arr_all[i][1], []).append(i)
            sub_groups = [
                (np.asarray(ids, np.int64), np.stack([arr_all[i][0] for i in ids]), lay)
                for lay, ids in by_layout.items()
            ]
            parts.append(self._decode_accepted(sub_groups, recv, Counter()))
        merged = concat_batches(parts)
        merged.drops = drops
        return merged

    # ------------------------------------------------------------------ point maths
    def _trig(self, rpm: int) -> _TrigTables:
        """cos(el)·sin, cos(el)·cos (float32) and degrees of the per-(loop, channel) azimuth term at a motor speed."""
        hit = self._trig_cache.get(rpm)
        if hit is not None:
            return hit
        term = np.broadcast_to(self._offset_deg, self._firetime_us.shape).copy()
        if self._apply_firetime:
            term = term + self._firetime_us * rpm * 6e-6
        rad = np.deg2rad(term)
        # cos(el) * cos(term) and cos(el) * sin(term): the angle-sum identity then needs only the block azimuth
        out = (
            (np.sin(rad) * self._cos_el).astype(np.float32),
            (np.cos(rad) * self._cos_el).astype(np.float32),
            term,
        )
        if len(self._trig_cache) > 64:
            self._trig_cache.clear()
        self._trig_cache[rpm] = out
        return out

    def _range_lut(self, dis_unit_mm: int) -> npt.NDArray[np.float32]:
        """Distance in metres (float32, as the reference drivers compute it) of every raw u16 value."""
        hit = self._range_cache.get(dis_unit_mm)
        if hit is None:
            hit = (np.arange(65536, dtype=np.float64) * (dis_unit_mm / 1000.0)).astype(np.float32)
            if len(self._range_cache) > 8:
                self._range_cache.clear()
            self._range_cache[dis_unit_mm] = hit
        return hit

    def _in_range(self, dist: npt.NDArray[np.uint16], dis_unit_mm: int) -> npt.NDArray[np.bool_]:
        """Raw distances inside the range limits (raw 0 never is); the valid raws form one interval."""
        bounds = self._raw_range_cache.get(dis_unit_mm)
        if bounds is None:
            d = self._range_lut(dis_unit_mm)
            ok = np.flatnonzero((d >= self._min_range) & (d <= self._max_range))
            ok = ok[ok > 0]
            bounds = (int(ok[0]), int(ok[-1])) if ok.size else (-1, -1)
            self._raw_range_cache[dis_unit_mm] = bounds
        lo, hi = bounds
        if lo < 0:
            return np.zeros(dist.shape, bool)
        return (dist - np.uint16(lo)) <= np.uint16(hi - lo)

    def _near(
        self,
        d0: npt.NDArray[np.uint16],
        d1: npt.NDArray[np.uint16],
        dis_unit: npt.NDArray[np.int64],
        units: npt.NDArray[np.int64],
    ) -> npt.NDArray[np.bool_]:
        """|d1 - d0| < threshold, exactly as float32 metres compare, computed on raw counts where unambiguous."""
        thr = float(self._dual_threshold)
        if units.shape[0] != 1:
            unit_m = (dis_unit.astype(np.float64) / 1000.0).reshape((-1,) + (1,) * (d0.ndim - 1))
            f0 = (d0 * unit_m).astype(np.float32)
            f1 = (d1 * unit_m).astype(np.float32)
            return np.abs(f1 - f0) < self._dual_threshold
        unit_1 = int(units[0]) / 1000.0
        k_sure = max(int(np.ceil((thr - 1e-4) / unit_1)), 0)  # diff < k_sure: surely near
        k_far = max(int(np.floor((thr + 1e-4) / unit_1)) + 1, 0)  # diff >= k_far: surely not
        if k_far <= 1 << 15:
            # |d0 - d1| < k  <=>  (d0 - d1 + k - 1) mod 2**16 <= 2 k - 2, all in wrapping uint16
            delta = np.subtract(d0, d1)

            def below(k: int) -> npt.NDArray[np.bool_]:
                if k <= 0:
                    return np.zeros(delta.shape, bool)
                return np.less_equal(delta + np.uint16(k - 1), np.uint16(2 * k - 2))

            near = below(k_sure)
            amb = np.flatnonzero(np.greater(below(k_far), near))  # near at k_far, not surely near
        else:
            diff = np.maximum(d0, d1) - np.minimum(d0, d1)
            near = diff < k_sure
            amb = np.flatnonzero(((diff >= k_sure) & (diff < k_far)).reshape(-1))
        if amb.size:
            lut = self._range_lut(int(units[0]))
            f = np.abs(lut.take(d1.reshape(-1).take(amb)) - lut.take(d0.reshape(-1).take(amb)))
            near.reshape(-1)[amb] = f < self._dual_threshold
        return near

    def _time_template(self, G: int, R: int) -> npt.NDArray[np.int64]:
        """Per-slot time offset from the packet time (ns), in output order, for each firing-sequence combination.

        Row ``sum(loop[g] * n_loops**g)`` holds the offsets of a packet whose groups fire those loops.
        """
        key = (G, R)
        hit = self._template_cache.get(key)
        if hit is not None:
            return hit
        spec = self.spec
        C = spec.n_channels
        if self.config.point_order == "channel":
            g, c, r = (a.reshape(-1) for a in np.meshgrid(np.arange(G), np.arange(C), np.arange(R), indexing="ij"))
        else:
            g, r, c = (a.reshape(-1) for a in np.meshgrid(np.arange(G), np.arange(R), np.arange(C), indexing="ij"))
        block_ns = spec.block_time_ns((g * R + r).astype(np.int64), R)
        n_loops = spec.n_loops
        times = np.empty((n_loops**G, g.shape[0]), np.int64)
        for combo in range(n_loops**G):
            loops = np.asarray([(combo // n_loops**k) % n_loops for k in range(G)], np.int64)
            times[combo] = block_ns + self._channel_time_ns[loops[g], c]
        self._template_cache[key] = times
        return times

    def _unit_rows(
        self,
        unique_rpm: npt.NDArray[np.int64],
        rpms: npt.NDArray[np.int64],
        loop: npt.NDArray[np.int64],
        az_cdeg: npt.NDArray[np.int64],
        s_t: npt.NDArray[np.float32],
        c_t: npt.NDArray[np.float32],
        term_index: npt.NDArray[np.int64],
    ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.int64]]:
        """Unit directions of the firing groups (P, G): a (K, C, 4) float32 table and each group's row in it.

        Rows come from the cache keyed by (motor speed, firing sequence, block azimuth); missing ones are
        computed (the angle-sum identity in float64 for the block azimuth, float32 products with the per-channel
        tables ``s_t``/``c_t`` that hold cos(el) sin/cos(term)) and stored. The cache is bounded: when full it
        starts again, and a batch with more distinct firings than it holds is computed without it.
        """
        P, G = az_cdeg.shape
        key = (loop * _AZ_STEPS + az_cdeg).reshape(-1)  # within one motor speed
        single = unique_rpm.shape[0] <= 1
        rpm_key = [int(unique_rpm[0]) if P else 600] if single else [int(v) for v in unique_rpm]
        rpm_of_group = None if single else np.repeat(np.searchsorted(unique_rpm, rpms), G)
        if len(self._unit_lut) + len(rpm_key) > _UNIT_CACHE_RPMS and any(v not in self._unit_lut for v in rpm_key):
            self._reset_unit_cache()
        luts = []
        for v in rpm_key:
            lut = self._unit_lut.get(v)
            if lut is None:
                lut = self._unit_lut[v] = np.full(self.spec.n_loops * _AZ_STEPS, -1, np.int32)
            luts.append(lut)
        if rpm_of_group is None:
            rows = luts[0].take(key).astype(np.int64)
        else:
            rows = np.empty(P * G, np.int64)
            for i, lut in enumerate(luts):
                sel = rpm_of_group == i
                rows[sel] = lut.take(key[sel])
        missing = np.flatnonzero(rows < 0)
        if missing.size == 0:
            return self._unit_table, rows
        full_key = key[missing] if rpm_of_group is None else rpm_of_group[missing] * (1 << 20) + key[missing]
        uniq, first, inverse = np.unique(full_key, return_index=True, return_inverse=True)
        src = missing[first]  # a firing group of each missing row
        M = uniq.shape[0]
        if self._unit_count + M > self._unit_max_rows:
            if self._unit_count:  # full: start again with this batch's rows
                self._reset_unit_cache()
                return self._unit_rows(unique_rpm, rpms, loop, az_cdeg, s_t, c_t, term_index)
            # more distinct firings in one batch than the cache holds: no caching
            uniq_all, first_all, inverse_all = np.unique(key if rpm_of_group is None else
                rpm_of_group * (1 << 20) + key, return_index=True, return_inverse=True)  # fmt: skip
            table = np.empty((uniq_all.shape[0], self.spec.n_channels, 4), np.float32)
            self._fill_unit_rows(table, first_all, az_cdeg, s_t, c_t, term_index)
            return table, inverse_all.reshape(-1).astype(np.int64)
        need = self._unit_count + M
        if need > self._unit_table.shape[0]:
            cap = min(self._unit_max_rows, max(need, 2 * self._unit_table.shape[0], 1024))
            grown = np.empty((cap, self.spec.n_channels, 4), np.float32)
            grown[: self._unit_count] = self._unit_table[: self._unit_count]
            self._unit_table = grown
        new_rows = np.arange(self._unit_count, need, dtype=np.int64)
        self._fill_unit_rows(self._unit_table[self._unit_count : need], src, az_cdeg, s_t, c_t, term_index)
        self._unit_count = need
        if rpm_of_group is None:
            luts[0][key[src]] = new_rows
        else:
            for i, lut in enumerate(luts):
                sel = rpm_of_group[src] == i
                lut[key[src][sel]] = new_rows[sel]
        rows[missing] = new_rows[inverse.reshape(-1)]
        return self._unit_table, rows

    def _reset_unit_cache(self) -> None:
        self._unit_lut.clear()
        self._unit_count = 0

    def _fill_unit_rows(
        self,
        out: npt.NDArray[np.float32],
        groups: npt.NDArray[np.int64],
        az_cdeg: npt.NDArray[np.int64],
        s_t: npt.NDArray[np.float32],
        c_t: npt.NDArray[np.float32],
        term_index: npt.NDArray[np.int64],
    ) -> None:
        """Write the (ux, uy, uz, 0) rows of the given firing groups (flat p * G + g) into ``out`` (M, C, 4)."""
        a_rad = np.deg2rad(az_cdeg.reshape(-1)[groups] / 100.0)
        sa = np.sin(a_rad).astype(np.float32)[:, None]
        ca = np.cos(a_rad).astype(np.float32)[:, None]
        ti = term_index.reshape(-1)[groups]
        sin_t, cos_t = s_t[ti], c_t[ti]
        # cos(el) sin(phi) = sa cos_t + ca sin_t, cos(el) cos(phi) = ca cos_t - sa sin_t (tables hold cos(el))
        if self.config.axes == "hesai":
            np.multiply(sa, cos_t, out=out[..., 0])
            out[..., 0] += ca * sin_t
            np.multiply(ca, cos_t, out=out[..., 1])
            out[..., 1] -= sa * sin_t
        else:  # x forward = Hesai y, y left = -(Hesai x)
            np.multiply(ca, cos_t, out=out[..., 0])
            out[..., 0] -= sa * sin_t
            np.multiply(-sa, cos_t, out=out[..., 1])
            out[..., 1] -= ca * sin_t
        out[..., 2] = self._sin_el
        out[..., 3] = 0.0

    def _compute(
        self,
        packets: PacketInfo,
        dist: npt.NDArray[np.uint16],
        refl: npt.NDArray[np.uint8],
        az: npt.NDArray[np.int64],
        mode_flag: npt.NDArray[np.int64],
        dis_unit: npt.NDArray[np.int64],
        R: int,
        G: int,
        drops: Counter[str],
    ) -> DecodedBatch:
        """Points from slot arrays ``dist``/``refl`` laid out in output order (see ``_decode_accepted``)."""
        spec, cfg = self.spec, self.config
        P, C = dist.shape[0], spec.n_channels
        channel_order = cfg.point_order == "channel"
        # firing sequence per group (QT128 alternates two; others have one)
        loop = np.zeros((P, G), np.int64)
        if spec.n_loops == 2:
            loop = (mode_flag[:, None] + np.arange(G)[None, :] + 1) % 2
        group_az_deg = az[:, ::R] / 100.0  # (P, G)
        # per (packet, group, channel): the channel's azimuth term (offset + firing time) and its sin/cos
        rpms = packets.motor_rpm.astype(np.int64)
        unique_rpm = _distinct(rpms)
        if unique_rpm.shape[0] <= 1:
            s_t, c_t, terms = self._trig(int(unique_rpm[0]) if P else 600)
            term_index = loop
        else:  # stack the tables of every motor speed seen; each firing picks its row
            tables = [self._trig(int(v)) for v in unique_rpm]
            s_t, c_t, terms = (np.concatenate([t[k] for t in tables]) for k in range(3))
            term_index = np.searchsorted(unique_rpm, rpms)[:, None] * spec.n_loops + loop

        # validity: the raw distances in range form one interval per distance unit
        units = _distinct(dis_unit) if P else np.array([4], np.int64)
        one_unit = units.shape[0] == 1
        if one_unit:
            valid = self._in_range(dist, int(units[0]))
        else:
            valid = np.empty(dist.shape, bool)
            for u in units:
                rows = dis_unit == u
                valid[rows] = self._in_range(dist[rows], int(u))
        r_axis = 3 if channel_order else 2
        first_ret = (slice(None),) * r_axis + (0,)
        second_ret = (slice(None),) * r_axis + (1,)
        drop0: npt.NDArray[np.bool_] | None = None
        if R == 2 and cfg.dual_return_filter:
            d0, d1 = dist[first_ret], dist[second_ret]
            drop0 = self._near(d0, d1, dis_unit, units)  # identical distances are always near...
            if self._dual_threshold <= 0:  # ...unless the threshold is 0: then drop exact copies only
                drop0 |= (d0 == d1) & (refl[first_ret] == refl[second_ret])
            np.greater(valid[first_ret], drop0, out=valid[first_ret])  # valid and not dropped
        if cfg.emit_zero_slots:
            valid |= dist == 0
        # flat slot index of every point; all sizes are powers of two, so indices split by shifts. Points come
        # sorted by slot, so each firing group's points are one run: per-group values spread by np.repeat.
        S = G * C * R
        flat = np.flatnonzero(valid)
        lg_r, lg_c = R.bit_length() - 1, C.bit_length() - 1
        bounds = np.searchsorted(flat, np.arange(0, P * S + 1, C * R))  # (P * G + 1,) run starts
        group_counts = np.diff(bounds)
        packet_counts = group_counts if G == 1 else np.diff(bounds[::G])
        packet_idx = np.repeat(np.arange(P, dtype=np.int32), packet_counts)
        low = flat.astype(np.uint16)  # the slot index mod 2**16 keeps the channel bits (C * R divides 2**16)
        ring: npt.NDArray[np.uint16] = np.bitwise_and(low >> lg_r if channel_order else low, np.uint16(C - 1))
        if G > 1:
            group = np.repeat(np.tile(np.arange(G, dtype=np.int16), P), group_counts)
        else:
            group = np.zeros(flat.shape[0], np.int16)
        raw_d = dist.reshape(-1).take(flat)
        if one_unit:
            d = self._range_lut(int(units[0])).take(raw_d)
        else:
            unit_m = dis_unit[packet_idx].astype(np.float64) / 1000.0
            d = (raw_d * unit_m).astype(np.float32)
        intensity = refl.reshape(-1).take(flat)
        # unit direction (ux, uy, uz, 0) of every channel of every firing group, from a table cached per
        # (motor speed, firing sequence, block azimuth), scaled by each point's distance
        table, group_row = self._unit_rows(unique_rpm, rpms, loop, az[:, ::R], s_t, c_t, term_index)
        row_of_point = np.repeat(group_row << lg_c, group_counts)
        row_of_point += ring
        xyz = table.reshape(-1, 4).take(row_of_point, axis=0)
        for k in range(3):  # a column at a time: the multiply loops run along the points, not along 4 columns
            np.multiply(xyz[:, k], d, out=xyz[:, k])
        xyz[:, 3] = intensity
        # return labels
        labels = _RETURN_TABLE[packets.return_mode][:, :R].copy()  # (P, R)
        if spec.reverse_first_last:
            flip = packets.return_mode == 0x3B
            labels[flip] = labels[flip][:, ::-1]
        uniform_labels = P > 0 and bool((labels == labels[0]).all())  # one return mode: labels depend on r only
        if R == 2:
            # per slot, then gathered: a second echo is echo 1 of a pair when its first is kept, else the only
            # one (its first was a duplicate, empty or out of range); IDENTICAL when its first was a duplicate
            kept0 = valid[first_ret]
            ri_slot = np.empty(dist.shape, np.uint8)
            ri_slot[first_ret] = 0
            ri_slot[second_ret] = kept0
            return_index = ri_slot.reshape(-1).take(flat)
            rid_slot = np.empty(dist.shape, np.uint8)
            lab0, lab1 = (labels[0, 0], labels[0, 1]) if uniform_labels else (labels[:, :1, None], labels[:, 1:, None])
            rid_slot[first_ret] = lab0
            second_id = rid_slot[second_ret]
            if drop0 is None:
                second_id[...] = lab1
            else:
                # lab1 + identical * (IDENTICAL - lab1) in uint8 (wrapping) arithmetic: no masked copy
                identical = drop0 if not cfg.emit_zero_slots else drop0 & ~kept0  # a dropped first is not kept...
                np.multiply(identical.view(np.uint8), np.uint8(ReturnKind.IDENTICAL) - lab1, out=second_id)
                second_id += lab1  # ...unless the zero slots are emitted again
            return_id = rid_slot.reshape(-1).take(flat)
        else:
            return_index = np.zeros(flat.shape[0], np.uint8)
            if uniform_labels:
                return_id = np.full(flat.shape[0], labels[0, 0], np.uint8)
            else:
                return_id = labels.reshape(-1).take(packet_idx)
        # per-point time: packet time + the slot's block and channel offset (per firing-sequence combination)
        time_t = self._time_template(G, R)
        if time_t.shape[0] == 1:
            offsets = time_t[0].take(flat & (S - 1))
        else:
            combo = loop[:, 0].copy()
            for k in range(1, G):
                combo += loop[:, k] * spec.n_loops**k
            # row combo of the template, column = slot: flat + (combo - packet) * S
            t_idx = np.repeat((combo - np.arange(P)) * S, packet_counts)
            t_idx += flat
            offsets = time_t.reshape(-1).take(t_idx)
        time_ns = np.repeat(packets.stamp_ns, packet_counts)
        time_ns += offsets
        return DecodedBatch(
            packets=packets,
            group_azimuth_deg=group_az_deg,
            azimuth_terms_deg=terms,
            term_index=term_index,
            points=xyz,
            intensity=intensity,
            ring=ring,
            return_id=return_id,
            return_index=return_index,
            time_ns=time_ns,
            packet=packet_idx,
            group=group,
            drops=drops,
        )


def concat_batches(parts: Sequence[DecodedBatch]) -> DecodedBatch:
    """Concatenate decoded batches in order (packet indices re-based; fewer groups repeated up to the most)."""
    if len(parts) == 1:
        return parts[0]
    offsets = np.cumsum([0] + [b.packets.count for b in parts[:-1]])
    term_offsets = np.cumsum([0] + [b.azimuth_terms_deg.shape[0] for b in parts[:-1]])
    pk = [b.packets for b in parts]
    g_max = max(b.n_groups for b in parts)

    def pad(a: npt.NDArray[Any]) -> npt.NDArray[Any]:
        return a if a.shape[1] == g_max else np.repeat(a, g_max // a.shape[1], axis=1)

    drops: Counter[str] = Counter()
    for b in parts:
        drops.update(b.drops)
    return DecodedBatch(
        packets=PacketInfo(
            stamp_ns=np.concatenate([x.stamp_ns for x in pk]),
            recv_ns=np.concatenate([x.recv_ns for x in pk]),
            azimuth_cdeg=np.concatenate([pad(x.azimuth_cdeg) for x in pk]),
            udp_sequence=np.concatenate([x.udp_sequence for x in pk]),
            return_mode=np.concatenate([x.return_mode for x in pk]),
            motor_rpm=np.concatenate([x.motor_rpm for x in pk]),
            lidar_state=np.concatenate([x.lidar_state for x in pk]),
            fault_code=np.concatenate([x.fault_code for x in pk]),
            fault_count=np.concatenate([x.fault_count for x in pk]),
            source_index=np.concatenate([x.source_index for x in pk]),
        ),
        group_azimuth_deg=np.concatenate([pad(b.group_azimuth_deg) for b in parts]),
        azimuth_terms_deg=np.concatenate([b.azimuth_terms_deg for b in parts]),
        term_index=np.concatenate([pad(b.term_index) + off for b, off in zip(parts, term_offsets, strict=True)]),
        points=np.concatenate([b.points for b in parts]),
        intensity=np.concatenate([b.intensity for b in parts]),
        ring=np.concatenate([b.ring for b in parts]),
        return_id=np.concatenate([b.return_id for b in parts]),
        return_index=np.concatenate([b.return_index for b in parts]),
        time_ns=np.concatenate([b.time_ns for b in parts]),
        packet=np.concatenate([b.packet + off for b, off in zip(parts, offsets, strict=True)]).astype(np.int32),
        group=np.concatenate([b.group * (g_max // b.n_groups) for b in parts]).astype(np.int16),
        drops=drops,
    )
