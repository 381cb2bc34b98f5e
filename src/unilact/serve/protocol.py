"""msgpack with numpy arrays: the wire format of the openpi websocket policy protocol.

    data = packb({"observation/image": rgb, "prompt": "open the drawer"})
    obs = unpackb(data)                      # arrays come back as ordinary (writable) ndarrays

An ndarray travels as the map {b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str,
b"shape": [...]}; a numpy scalar as {b"__npgeneric__": True, b"data": its Python value, b"dtype":
dtype.str}. Only plain numeric, boolean and fixed-width string dtypes are accepted: object, void
(structured) and complex dtypes are refused both ways, and nothing is ever unpickled.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

from unilact.errors import UnilactError

ALLOWED_KINDS = "biufSU"  # bool, signed, unsigned, float, bytes, str; never O (object), V (void), c (complex)
ND, NP = b"__ndarray__", b"__npgeneric__"


class ProtocolError(UnilactError):
    """A message that is not msgpack, or whose numpy extension maps are malformed or refused."""


def _check_dtype(dtype: np.dtype, where: str) -> np.dtype:
    if dtype.kind not in ALLOWED_KINDS or dtype.hasobject or dtype.fields is not None:
        raise ProtocolError(
            f"{where}: dtype {dtype.str!r} (kind {dtype.kind!r}) is refused; "
            f"only bool, integer, float and fixed-width string dtypes travel"
        )
    return dtype


def _encode(obj: Any) -> Any:
    """msgpack's `default` hook: ndarrays and numpy scalars -> their extension maps."""
    if isinstance(obj, np.ndarray):
        _check_dtype(obj.dtype, "pack ndarray")
        return {
            ND: True,
            b"data": np.ascontiguousarray(obj).tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": list(obj.shape),
        }
    if isinstance(obj, np.generic):
        _check_dtype(obj.dtype, "pack numpy scalar")
        return {NP: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"pack: cannot serialise an object of type {type(obj).__name__}")


def packb(obj: Any) -> bytes:
    """Python/numpy object -> msgpack bytes (raises TypeError / ProtocolError on what cannot travel)."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def _field(obj: dict, key: bytes, kind: str) -> Any:
    if key not in obj:
        raise ProtocolError(f"{kind} map: field {key!r} is missing")
    return obj[key]


def _dtype(obj: dict, kind: str) -> np.dtype:
    spec = _field(obj, b"dtype", kind)
    if not isinstance(spec, str):
        raise ProtocolError(f"{kind} map: field b'dtype' must be a dtype string like '<f4', got {type(spec).__name__}")
    try:
        dtype = np.dtype(spec)
    except (TypeError, ValueError) as e:
        raise ProtocolError(f"{kind} map: field b'dtype' {spec!r} is not a numpy dtype ({e})") from None
    return _check_dtype(dtype, f"{kind} map")


def _decode_array(obj: dict) -> np.ndarray:
    dtype = _dtype(obj, "ndarray")
    data, shape = _field(obj, b"data", "ndarray"), _field(obj, b"shape", "ndarray")
    if not isinstance(data, bytes):
        raise ProtocolError(f"ndarray map: field b'data' must be bytes, got {type(data).__name__}")
    if not isinstance(shape, list | tuple) or not all(type(n) is int and n >= 0 for n in shape):
        raise ProtocolError(f"ndarray map: field b'shape' must be a list of non-negative integers, got {shape!r}")
    expected = math.prod(shape) * dtype.itemsize
    if expected != len(data):
        raise ProtocolError(
            f"ndarray map: shape {list(shape)} of {dtype.str} needs {expected} bytes, b'data' holds {len(data)}"
        )
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()


def _decode_scalar(obj: dict) -> np.generic:
    dtype = _dtype(obj, "numpy scalar")
    data = _field(obj, b"data", "numpy scalar")
    if not isinstance(data, bool | int | float | str | bytes):
        raise ProtocolError(f"numpy scalar map: field b'data' must be a number or string, got {type(data).__name__}")
    try:
        return dtype.type(data)
    except (TypeError, ValueError, OverflowError) as e:
        raise ProtocolError(f"numpy scalar map: {data!r} does not fit dtype {dtype.str} ({e})") from None


def _decode(obj: dict) -> Any:
    """msgpack's `object_hook`: extension maps -> ndarrays / numpy scalars; other maps unchanged."""
    if ND in obj:
        return _decode_array(obj)
    if NP in obj:
        return _decode_scalar(obj)
    return obj


def _refuse_ext(code: int, data: bytes) -> Any:
    raise ProtocolError(f"msgpack extension type {code} is not part of the protocol")


def unpackb(data: bytes) -> Any:
    """msgpack bytes -> Python/numpy object; anything malformed raises ProtocolError."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ProtocolError(f"unpack: expected bytes, got {type(data).__name__}")
    try:
        return msgpack.unpackb(data, object_hook=_decode, ext_hook=_refuse_ext, raw=False)
    except ProtocolError:
        raise
    except Exception as e:  # msgpack's ExtraData, FormatError, StackError, ValueError, ...
        detail = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
        raise ProtocolError(f"not a msgpack message ({detail})") from None
