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
"""

from __future__ import annotations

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


def _decode(obj: dict[Any, Any]) -> Any:
    """msgpack ``object_hook``: tagged maps -> NumPy arrays and scalars."""
    if _NDARRAY in obj:
        dtype = np.dtype(obj[b"dtype"])
        _check_dtype(dtype, "decode")
        shape = tuple(int(n) for n in obj[b"shape"])
        data = obj[b"data"]
        expected_bytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        if len(data) != expected_bytes:
            raise ValueError(
                f"ndarray payload has {len(data)} bytes, shape {shape} of {dtype} needs {expected_bytes}"
            )
        return np.frombuffer(data, dtype=dtype).reshape(shape).copy()
    if _NPGENERIC in obj:
        dtype = np.dtype(obj[b"dtype"])
        _check_dtype(dtype, "decode")
        return dtype.type(obj[b"data"])
    return obj


def packb(obj: Any) -> bytes:
    """Serialize ``obj`` (nested dicts/lists of NumPy arrays, scalars, str, ...) to msgpack bytes."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpackb(data: bytes) -> Any:
    """Deserialize msgpack bytes written by :func:`packb` or by openpi's ``msgpack_numpy``."""
    return msgpack.unpackb(data, object_hook=_decode, raw=False)
