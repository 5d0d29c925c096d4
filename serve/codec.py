"""msgpack + numpy wire codec of openpi's websocket protocol (no pickle, strict decoding).

An ``np.ndarray`` travels as a 4-entry map whose keys are msgpack *bin* strings::

    {b"__ndarray__": True, b"data": arr.tobytes() (C order), b"dtype": arr.dtype.str, b"shape": [...]}

and a numpy scalar as ``{b"__npgeneric__": True, b"data": x.item(), b"dtype": x.dtype.str}``; everything
else is plain msgpack (``use_bin_type=True``: ``str`` -> str, ``bytes`` -> bin). This is byte-for-byte what
``openpi_client.msgpack_numpy`` writes, so either side can be openpi's.

Decoding is defensive because the bytes come from the network: only boolean / integer / float / fixed
width string dtypes are accepted (no object, structured, sub-array, complex or zero-size dtypes), the data
length must equal ``prod(shape) * itemsize`` exactly, map keys must be str or bytes, msgpack extension
types are refused, and every failure raises :class:`CodecError` with a message naming the problem.
"""

from __future__ import annotations

import math
import reprlib
from typing import Any

import msgpack
import numpy as np

__all__ = ["CodecError", "packb", "unpackb", "brief", "ALLOWED_DTYPE_KINDS", "MAX_NDIM"]

#: numpy dtype kinds accepted on the wire: bool, signed / unsigned int, float, bytes, unicode
ALLOWED_DTYPE_KINDS = "biufSU"
#: most dimensions an array may declare
MAX_NDIM = 32
_MAX_DTYPE_CHARS = 16
_NDARRAY_KEYS = frozenset({b"__ndarray__", b"data", b"dtype", b"shape"})
_NPGENERIC_KEYS = frozenset({b"__npgeneric__", b"data", b"dtype"})


class CodecError(ValueError):
    """A message that is not valid msgpack-numpy (the text says what is wrong)."""


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxstring, _REPR.maxother, _REPR.maxlist = 3, 40, 40, 6


def brief(value: Any) -> str:
    """A short, recursion-safe ``repr`` of untrusted data for error messages."""
    return _REPR.repr(value)


# ---------------------------------------------------------------------------------------------- encode
def _check_dtype(dtype: np.dtype, where: str) -> np.dtype:
    """Raise :class:`CodecError` unless ``dtype`` is a plain bool/int/float/string dtype of non-zero size."""
    if dtype.kind not in ALLOWED_DTYPE_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise CodecError(
            f"{where}: dtype {dtype.str!r} (kind {dtype.kind!r}) is not allowed; allowed kinds: bool, int, "
            "uint, float, bytes, str (no object, structured or complex arrays)"
        )
    if dtype.itemsize == 0:
        raise CodecError(f"{where}: zero-size dtype {dtype.str!r} is not allowed")
    return dtype


def _encode(obj: Any) -> Any:
    """msgpack ``default`` hook: numpy arrays / scalars -> openpi's maps (anything else: TypeError)."""
    if isinstance(obj, np.ndarray):
        _check_dtype(obj.dtype, "packing an array")
        return {
            b"__ndarray__": True,
            b"data": obj.tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": list(obj.shape),
        }
    if isinstance(obj, np.generic):
        _check_dtype(obj.dtype, "packing a numpy scalar")
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(
        f"cannot pack an object of type {type(obj).__name__} (numpy arrays and msgpack types only)"
    )


def packb(obj: Any) -> bytes:
    """Serialise ``obj`` (dicts, lists, str, bytes, numbers, numpy arrays / scalars) to msgpack bytes."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


# ---------------------------------------------------------------------------------------------- decode
def _parse_dtype(value: Any) -> np.dtype:
    """The dtype named by a wire ``dtype`` entry (e.g. ``"|u1"``, ``"<f4"``), checked."""
    if isinstance(value, bytes):
        value = value.decode("ascii", errors="replace")
    if not isinstance(value, str) or not 0 < len(value) <= _MAX_DTYPE_CHARS:
        raise CodecError(f"array dtype must be a short numpy dtype string such as '<f4', got {brief(value)}")
    try:
        dtype = np.dtype(value)
    except Exception as exc:  # TypeError / ValueError / SyntaxError from numpy's parser
        raise CodecError(f"array dtype {value!r} is not a numpy dtype ({exc})") from None
    return _check_dtype(dtype, "array")


def _parse_shape(value: Any) -> tuple[int, ...]:
    """A wire ``shape`` entry -> tuple of non-negative ints (at most :data:`MAX_NDIM`)."""
    if not isinstance(value, (list, tuple)) or len(value) > MAX_NDIM:
        raise CodecError(
            f"array shape must be a list of at most {MAX_NDIM} non-negative ints, got {brief(value)}"
        )
    if not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in value):
        raise CodecError(f"array shape must be a list of non-negative ints, got {brief(value)}")
    return tuple(value)


def _decode_ndarray(obj: dict) -> np.ndarray:
    """openpi's ndarray map -> read-only array viewing the message bytes (no copy)."""
    if set(obj) != _NDARRAY_KEYS:
        raise CodecError(
            f"an __ndarray__ map needs exactly the keys {sorted(k.decode() for k in _NDARRAY_KEYS)}"
        )
    data = obj[b"data"]
    if not isinstance(data, bytes):
        raise CodecError(f"array data must be msgpack bin, got {type(data).__name__}")
    dtype, shape = _parse_dtype(obj[b"dtype"]), _parse_shape(obj[b"shape"])
    count = math.prod(shape)
    if count * dtype.itemsize != len(data):
        raise CodecError(
            f"array data has {len(data)} bytes but shape {list(shape)} of dtype {dtype.str!r} needs "
            f"{count * dtype.itemsize} (truncated or inconsistent array)"
        )
    if count == 0:
        return np.empty(shape, dtype)
    return np.frombuffer(data, dtype=dtype, count=count).reshape(shape)


def _decode_npgeneric(obj: dict) -> np.generic:
    """openpi's numpy-scalar map -> numpy scalar."""
    if set(obj) != _NPGENERIC_KEYS:
        raise CodecError(
            f"an __npgeneric__ map needs exactly the keys {sorted(k.decode() for k in _NPGENERIC_KEYS)}"
        )
    dtype, value = _parse_dtype(obj[b"dtype"]), obj[b"data"]
    if not isinstance(value, (bool, int, float, str, bytes)):
        raise CodecError(f"numpy scalar data must be a msgpack number or string, got {type(value).__name__}")
    try:
        return dtype.type(value)
    except Exception as exc:
        raise CodecError(f"numpy scalar {brief(value)} does not fit dtype {dtype.str!r} ({exc})") from None


def _object_hook(obj: dict) -> Any:
    """msgpack ``object_hook``: decode openpi's array / scalar maps, pass other maps through."""
    if b"__ndarray__" in obj:
        return _decode_ndarray(obj)
    if b"__npgeneric__" in obj:
        return _decode_npgeneric(obj)
    return obj


def _refuse_ext(code: int, data: bytes) -> Any:
    raise CodecError(f"msgpack extension types are not accepted (got ext type {code})")


def unpackb(data: bytes) -> Any:
    """Deserialise one msgpack-numpy message; raises :class:`CodecError` for anything malformed.

    Arrays come back read-only, viewing ``data`` (copy them to write)."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CodecError(f"a message must be bytes, got {type(data).__name__}")
    try:
        return msgpack.unpackb(data, object_hook=_object_hook, ext_hook=_refuse_ext, raw=False)
    except CodecError:
        raise
    except msgpack.ExtraData:
        raise CodecError("malformed msgpack: extra bytes after the message") from None
    except (msgpack.StackError, RecursionError):
        raise CodecError("malformed msgpack: nested too deeply") from None
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        # truncated input, invalid bytes, non-str/bytes map keys, unhashable keys, bad utf-8, too deep ...
        text = str(exc) or type(exc).__name__
        if "incomplete" in text.lower() or "unexpected end" in text.lower():
            text = f"truncated message ({text})"
        raise CodecError(f"malformed msgpack: {text}") from None
