"""Tracker checkpoints: the tracker core's state plus the service's own, in one versioned msgpack file.

Layout: a msgpack map ``{"format": "spbtrack-tracker-checkpoint", "version": 1, "site": ..., "saved_ns": ...,
"service": {...}, "tracker": <Tracker.state_dict()>}``. numpy arrays are stored as ``{"__nd__": true, "dtype",
"shape", "data"}`` maps (little-endian numeric dtypes only; nothing is ever unpickled). Files are replaced
atomically, so a crash mid-write leaves the previous checkpoint intact.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from shared.atomic import atomic_write_bytes

FORMAT = "spbtrack-tracker-checkpoint"
VERSION = 1
_DTYPES = frozenset({"<f8", "<f4", "<i8", "<i4", "|b1", "<u8", "<u4"})
MAX_CHECKPOINT_BYTES = 512 * 1024 * 1024


class CheckpointError(ValueError):
    """A checkpoint file could not be read or is not one this build understands."""


def _pack(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        a = np.ascontiguousarray(value)
        if a.dtype.byteorder == ">":
            a = a.astype(a.dtype.newbyteorder("<"))
        if a.dtype.str not in _DTYPES:
            raise CheckpointError(f"cannot store arrays of dtype {a.dtype}")
        return {"__nd__": True, "dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}
    if isinstance(value, dict):
        return {str(k): _pack(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_pack(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _unpack(value: Any) -> Any:
    if isinstance(value, dict):
        if value.get("__nd__") is True:
            dtype = value.get("dtype")
            shape = value.get("shape")
            data = value.get("data")
            if dtype not in _DTYPES or not isinstance(shape, list) or not isinstance(data, bytes):
                raise CheckpointError(f"malformed array in checkpoint (dtype {dtype!r})")
            n = int(np.prod(shape)) if shape else 1
            if n * np.dtype(dtype).itemsize != len(data):
                raise CheckpointError(f"array of shape {shape} does not match its {len(data)} bytes")
            return np.frombuffer(data, dtype=dtype).reshape(shape).copy()
        return {k: _unpack(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_unpack(v) for v in value]
    return value


def encode_checkpoint(site: str, saved_ns: int, tracker_state: dict[str, Any], service: dict[str, Any]) -> bytes:
    """The bytes of a checkpoint."""
    body = {
        "format": FORMAT,
        "version": VERSION,
        "site": site,
        "saved_ns": int(saved_ns),
        "service": service,
        "tracker": tracker_state,
    }
    out: bytes = msgpack.packb(_pack(body), use_bin_type=True)
    return out


def decode_checkpoint(data: bytes, site: str) -> dict[str, Any]:
    """Parse checkpoint bytes written for ``site``.

    Raises:
        CheckpointError: not a checkpoint, another version, another site, or malformed.
    """
    if len(data) > MAX_CHECKPOINT_BYTES:
        raise CheckpointError(f"checkpoint of {len(data)} bytes exceeds {MAX_CHECKPOINT_BYTES}")
    try:
        raw = msgpack.unpackb(data, raw=False, strict_map_key=True, ext_hook=_refuse_ext)
    except CheckpointError:
        raise
    except Exception as exc:
        raise CheckpointError(f"checkpoint is not valid msgpack: {exc}") from exc
    if not isinstance(raw, dict) or raw.get("format") != FORMAT:
        raise CheckpointError("not a tracker checkpoint")
    if raw.get("version") != VERSION:
        raise CheckpointError(f"checkpoint version {raw.get('version')!r}; this build reads {VERSION}")
    if raw.get("site") != site:
        raise CheckpointError(f"checkpoint of site {raw.get('site')!r}, expected {site!r}")
    body: dict[str, Any] = _unpack(raw)
    if not isinstance(body.get("tracker"), dict) or not isinstance(body.get("service"), dict):
        raise CheckpointError("checkpoint lacks the tracker or service state")
    return body


def _refuse_ext(code: int, data: bytes) -> Any:
    raise CheckpointError(f"msgpack extension type {code} is not allowed in a checkpoint")


def save_checkpoint(
    path: Path, site: str, saved_ns: int, tracker_state: dict[str, Any], service: dict[str, Any]
) -> int:
    """Write a checkpoint atomically; returns its size in bytes."""
    data = encode_checkpoint(site, saved_ns, tracker_state, service)
    atomic_write_bytes(path, data)
    return len(data)


def load_checkpoint(path: Path, site: str) -> dict[str, Any] | None:
    """Read the checkpoint at ``path``; None when there is none.

    Raises:
        CheckpointError: when the file exists but cannot be used.
    """
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise CheckpointError(f"cannot read checkpoint {path}: {exc}") from exc
    return decode_checkpoint(data, site)
