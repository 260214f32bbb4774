"""msgpack with NumPy arrays, wire-compatible with openpi's ``openpi_client.msgpack_numpy``.

Our own codec so that the runtime never imports ``openpi_client`` (which pins numpy<2). The bytes
it writes are identical to openpi's for the same object, so either side can talk to the other.

Wire format (msgpack with the bin type; map keys are msgpack *bin* strings, as openpi writes them):

- ``np.ndarray`` -> ``{b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": arr.dtype.str,
  b"shape": list(arr.shape)}``; ``data`` is the C-order buffer, ``dtype`` the typestring with
  byte order (``"<f4"``, ``"|u1"``, ``"|b1"``, ...).
- NumPy scalar (``np.generic``) -> ``{b"__npgeneric__": True, b"data": x.item(), b"dtype": x.dtype.str}``.
- everything else as plain msgpack (dict, list/tuple -> array, str, bytes, int, float, bool, None).

Object (``O``), void/structured (``V``) and complex (``c``) dtypes are refused with ``ValueError``
on both encode and decode, as openpi refuses them on encode: they have no safe, portable byte
layout (object arrays would need pickle).

Decoded arrays are writable copies (openpi returns read-only views over the received bytes); the
copy costs microseconds for a 224x224x3 image.

Errors: ``unpackb`` raises ``ValueError`` (msgpack's own unpack errors are ValueErrors or are
re-raised as one) for any input it cannot decode: malformed or truncated msgpack, and tagged maps
whose ``dtype``/``shape``/``data`` are missing, of the wrong type, negative or inconsistent. No
other exception type leaves it for hostile bytes (issue 12's fuzzing found KeyError, TypeError and
OverflowError escaping before).
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

__all__ = ["REFUSED_DTYPE_KINDS", "packb", "unpackb"]

# numpy dtype.kind codes we refuse: object, void (structured / raw), complex.
REFUSED_DTYPE_KINDS = frozenset({"O", "V", "c"})

_NDARRAY = b"__ndarray__"
_NPGENERIC = b"__npgeneric__"


def _check_dtype(dtype: np.dtype, where: str) -> None:
    if dtype.kind in REFUSED_DTYPE_KINDS:
        raise ValueError(
            f"unsupported numpy dtype {dtype} ({where}): object, void/structured and complex arrays "
            "cannot be sent over the openpi msgpack protocol; convert to a numeric, bool or str dtype"
        )


def _encode(obj: Any) -> Any:
    """msgpack ``default`` hook: NumPy arrays and scalars -> tagged maps."""
    if isinstance(obj, np.ndarray):
        _check_dtype(obj.dtype, "encode")
        return {
            _NDARRAY: True,
            b"data": obj.tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": list(obj.shape),
        }
    if isinstance(obj, np.generic):
        _check_dtype(obj.dtype, "encode")
        return {_NPGENERIC: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot serialize object of type {type(obj).__name__} with msgpack")


def _decode_dtype(obj: dict[Any, Any], what: str) -> np.dtype:
    name = obj.get(b"dtype")
    if not isinstance(name, str):
        raise ValueError(f"{what}: dtype must be a typestring, got {name!r}")
    try:
        dtype = np.dtype(name)
    except Exception as err:  # numpy raises TypeError, ValueError or SyntaxError for bad strings
        raise ValueError(f"{what}: invalid dtype {name!r}: {err}") from None
    _check_dtype(dtype, "decode")
    return dtype


def _decode_array(obj: dict[Any, Any]) -> np.ndarray:
    dtype = _decode_dtype(obj, "ndarray")
    raw_shape = obj.get(b"shape")
    if not isinstance(raw_shape, list | tuple) or not all(
        isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in raw_shape
    ):
        raise ValueError(f"ndarray shape must be a list of non-negative ints, got {raw_shape!r}")
    shape = tuple(raw_shape)
    data = obj.get(b"data")
    if not isinstance(data, bytes):
        raise ValueError(f"ndarray data must be bytes, got {type(data).__name__}")
    expected_bytes = math.prod(shape) * dtype.itemsize  # Python ints: no int64 wrap-around
    if len(data) != expected_bytes:
        raise ValueError(
            f"ndarray payload has {len(data)} bytes, shape {shape} of {dtype} needs {expected_bytes}"
        )
    try:
        return np.frombuffer(data, dtype=dtype).reshape(shape).copy()
    except (ValueError, TypeError, OverflowError) as err:  # e.g. itemsize 0, dims past intp
        raise ValueError(f"ndarray of shape {shape} and dtype {dtype} cannot be built: {err}") from None


def _decode_scalar(obj: dict[Any, Any]) -> np.generic:
    dtype = _decode_dtype(obj, "npgeneric")
    if b"data" not in obj:
        raise ValueError("npgeneric without data")
    try:
        return dtype.type(obj[b"data"])
    except (ValueError, TypeError, OverflowError) as err:  # a value the dtype cannot hold
        raise ValueError(f"npgeneric data {obj[b'data']!r} is not a {dtype}: {err}") from None


def _decode(obj: dict[Any, Any]) -> Any:
    """msgpack ``object_hook``: tagged maps -> NumPy arrays and scalars (ValueError if malformed)."""
    if _NDARRAY in obj:
        return _decode_array(obj)
    if _NPGENERIC in obj:
        return _decode_scalar(obj)
    return obj


def packb(obj: Any) -> bytes:
    """Serialize ``obj`` (nested dicts/lists of NumPy arrays, scalars, str, ...) to msgpack bytes."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpackb(data: bytes) -> Any:
    """Deserialize msgpack bytes written by :func:`packb` or by openpi's ``msgpack_numpy``.

    Raises ``ValueError`` for anything it cannot decode (module docstring).
    """
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False)
    except ValueError:
        raise
    except (msgpack.UnpackException, TypeError, OverflowError) as err:  # e.g. OutOfData, unhashable keys
        raise ValueError(f"not a valid msgpack frame: {type(err).__name__}: {err}") from None
