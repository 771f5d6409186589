"""msgpack codec for :mod:`shared.messages`.

Wire format: one msgpack map with the message's fields plus ``"type"`` (the model's class name). A numpy array
field is a map ``{"__nd__": True, "dtype": "<f4", "shape": [N, 4], "data": <raw bytes, C order>}``. Decoding
accepts only the dtypes in :data:`ALLOWED_DTYPES`, checks that shape and byte length agree, enforces size limits and
then runs the model's validation (version, shapes, dtypes, finite values). Nothing is ever unpickled: msgpack
extension types are refused. Every failure raises :class:`CodecError`.
"""

from __future__ import annotations

import math
from enum import Enum
from typing import Any, TypeVar

import msgpack
import numpy as np
from pydantic import BaseModel, ValidationError

from shared.messages import MESSAGE_TYPES, Message

#: Largest encoded message accepted by :func:`decode`, bytes.
MAX_PAYLOAD_BYTES = 64 * 1024 * 1024
#: Largest number of array elements in one field.
MAX_ARRAY_ELEMENTS = 16_000_000
#: Dtypes that may travel on the wire (little-endian numeric only).
ALLOWED_DTYPES = frozenset({"<f4", "<f8", "<u4", "<u2", "|u1", "<i4", "<i8", "<u8", "|i1", "<i2", "|b1"})

M = TypeVar("M", bound=Message)


class CodecError(ValueError):
    """A payload could not be encoded or decoded into a valid message."""


def _pack_array(arr: np.ndarray) -> dict[str, Any]:
    a = np.ascontiguousarray(arr)
    if a.dtype.byteorder == ">" or (a.dtype.byteorder == "=" and not np.little_endian):
        a = a.astype(a.dtype.newbyteorder("<"))
    dtype = a.dtype.str
    if dtype not in ALLOWED_DTYPES:
        raise CodecError(f"arrays of dtype {a.dtype} cannot be encoded")
    data = a.reshape(-1).view(np.uint8).data if a.size else b""
    return {"__nd__": True, "dtype": dtype, "shape": list(a.shape), "data": data}


_SCALARS = (str, int, float, bool, type(None), bytes)


def _to_wire(value: Any) -> Any:
    if isinstance(value, _SCALARS):  # the common case first: a TrackFrame is mostly floats
        return value
    if isinstance(value, np.ndarray):
        return _pack_array(value)
    if isinstance(value, dict):
        return {k: _to_wire(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_to_wire(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def encode(message: Message) -> bytes:
    """Encode a message to msgpack bytes.

    Raises:
        CodecError: when the message holds a value msgpack cannot carry.
    """
    body: dict[str, Any] = {name: getattr(message, name) for name in type(message).model_fields}
    body["type"] = type(message).__name__
    try:
        # msgpack packs the plain values itself (floats, ints, strings, lists, tuples, str / int enums as their
        # values) and hands everything else to _wire_default: nested models, numpy arrays and scalars.
        return msgpack.packb(body, use_bin_type=True, default=_wire_default)
    except (TypeError, ValueError, OverflowError) as exc:
        raise CodecError(f"cannot encode {type(message).__name__}: {exc}") from exc


def _wire_default(value: Any) -> Any:
    """The wire form of a value msgpack does not pack itself (the same as ``_to_wire(_dump(value))``)."""
    if isinstance(value, BaseModel):
        return {name: getattr(value, name) for name in type(value).model_fields}
    if isinstance(value, np.ndarray):
        return _pack_array(value)
    if isinstance(value, Enum | np.generic):
        return _to_wire(_dump(value))
    raise TypeError(f"can not serialize {type(value).__name__!r} object")


def _dump(value: Any) -> Any:
    """Turn nested pydantic models and enums into plain values, keeping numpy arrays as they are."""
    if isinstance(value, Enum):
        return value.value
    if isinstance(value, _SCALARS):
        return value
    if isinstance(value, BaseModel):
        return {name: _dump(getattr(value, name)) for name in type(value).model_fields}
    if isinstance(value, dict):
        return {k: _dump(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_dump(v) for v in value]
    return value


def _unpack_array(obj: dict[str, Any]) -> np.ndarray:
    if set(obj) != {"__nd__", "dtype", "shape", "data"}:
        raise CodecError(f"array map has keys {sorted(obj)}")
    dtype, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if not isinstance(dtype, str) or dtype not in ALLOWED_DTYPES:
        raise CodecError(f"array dtype {dtype!r} is not allowed")
    if not isinstance(shape, list) or len(shape) > 4 or not all(isinstance(d, int) and d >= 0 for d in shape):
        raise CodecError(f"array shape {shape!r} is invalid")
    if not isinstance(data, bytes):
        raise CodecError("array data must be bytes")
    count = math.prod(shape)  # exact (a product in int64 can wrap around for a forged shape)
    if count > MAX_ARRAY_ELEMENTS:
        raise CodecError(f"array of {count} elements exceeds the limit of {MAX_ARRAY_ELEMENTS}")
    dt = np.dtype(dtype)
    if count * dt.itemsize != len(data):
        raise CodecError(f"array data has {len(data)} bytes, shape {shape} of {dtype} needs {count * dt.itemsize}")
    return np.frombuffer(data, dtype=dt).reshape(shape)


def _from_wire(value: Any, depth: int = 0) -> Any:
    if depth > 16:
        raise CodecError("message nesting is too deep")
    if isinstance(value, dict):
        if "__nd__" in value:
            return _unpack_array(value)
        return {k: _from_wire(v, depth + 1) for k, v in value.items()}
    if isinstance(value, list):
        return [_from_wire(v, depth + 1) for v in value]
    return value


def _refuse_ext(code: int, data: bytes) -> Any:
    raise CodecError(f"msgpack extension type {code} is not accepted")


def _unpack(payload: bytes | bytearray | memoryview) -> dict[str, Any]:
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise CodecError(f"payload must be bytes, got {type(payload).__name__}")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise CodecError(f"payload of {len(payload)} bytes exceeds the limit of {MAX_PAYLOAD_BYTES}")
    try:
        body = msgpack.unpackb(
            payload,
            raw=False,
            use_list=True,
            strict_map_key=True,
            ext_hook=_refuse_ext,
        )
    except CodecError:
        raise
    except Exception as exc:  # msgpack raises several unrelated types for corrupt input
        raise CodecError(f"payload is not valid msgpack: {type(exc).__name__}: {exc}") from exc
    if not isinstance(body, dict):
        raise CodecError(f"payload must be a msgpack map, got {type(body).__name__}")
    return body


def _build(cls: type[M], body: dict[str, Any]) -> M:
    fields = _from_wire(body)
    fields.pop("type", None)
    try:
        return cls.model_validate(fields)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ())) or "message"
        raise CodecError(f"invalid {cls.__name__}: {where}: {first.get('msg')}") from exc
    except (ValueError, TypeError) as exc:
        raise CodecError(f"invalid {cls.__name__}: {exc}") from exc


def decode(payload: bytes | bytearray | memoryview, cls: type[M]) -> M:
    """Decode and validate a payload as ``cls``.

    Raises:
        CodecError: for any malformed, truncated, oversized, wrong-type or wrong-version payload.
    """
    body = _unpack(payload)
    kind = body.get("type")
    if kind != cls.__name__:
        raise CodecError(f"expected a {cls.__name__}, got type {kind!r}")
    return _build(cls, body)


def decode_any(payload: bytes | bytearray | memoryview) -> Message:
    """Decode a payload of any known message type (dispatch on its ``type`` field).

    Raises:
        CodecError: as :func:`decode`, and for an unknown type.
    """
    body = _unpack(payload)
    kind = body.get("type")
    if not isinstance(kind, str) or kind not in MESSAGE_TYPES:
        raise CodecError(f"unknown message type {kind!r}; known: {sorted(MESSAGE_TYPES)}")
    return _build(MESSAGE_TYPES[kind], body)
