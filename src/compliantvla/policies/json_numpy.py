"""JSON with NumPy arrays, wire-compatible with the ``json-numpy`` package OpenVLA-OFT's server uses.

OpenVLA-OFT's ``vla-scripts/deploy.py`` calls ``json_numpy.patch()``, so the JSON bodies of its
``POST /act`` requests and replies carry arrays in json-numpy's format. Our own codec, so the
runtime needs no extra package; the tests check it against the real ``json_numpy`` when installed.

Wire format (as json-numpy 2.x writes it):

- ``np.ndarray`` -> ``{"__numpy__": base64(C-order bytes), "dtype": descr, "shape": [d0, d1, ...]}``
  where ``descr`` is ``numpy.lib.format.dtype_to_descr(dtype)``, i.e. the typestring with byte
  order for plain dtypes (``"<f4"``, ``"|u1"``, ``"|b1"``);
- NumPy scalar (``np.generic``) -> the same map with ``"shape": []``; it decodes to a scalar;
- everything else is plain JSON.

As in :mod:`compliantvla.policies.msgpack_numpy`, object (``O``), void/structured (``V``) and
complex (``c``) dtypes are refused on encode and decode (json-numpy accepts complex and
structured; OpenVLA-OFT never sends them). Decoded arrays are writable copies, and a payload whose
length does not match its shape and dtype is refused.
"""

from __future__ import annotations

import base64
import binascii
import json
from typing import Any

import numpy as np

__all__ = ["REFUSED_DTYPE_KINDS", "dumps", "loads"]

REFUSED_DTYPE_KINDS = frozenset({"O", "V", "c"})

_TAG = "__numpy__"


def _check_dtype(dtype: np.dtype, where: str) -> None:
    if dtype.kind in REFUSED_DTYPE_KINDS:
        raise ValueError(
            f"unsupported numpy dtype {dtype} ({where}): object, void/structured and complex arrays "
            "cannot be sent as json-numpy; convert to a numeric or bool dtype"
        )


def _encode(obj: Any) -> Any:
    """``json.dumps`` ``default`` hook: NumPy arrays and scalars -> tagged maps."""
    if isinstance(obj, np.ndarray | np.generic):
        _check_dtype(obj.dtype, "encode")
        arr = np.asarray(obj)
        return {
            _TAG: base64.b64encode(np.ascontiguousarray(arr).tobytes()).decode("ascii"),
            "dtype": arr.dtype.str,
            "shape": list(arr.shape),
        }
    raise TypeError(f"Object of type {type(obj).__name__} is not JSON serializable")


def _decode(obj: dict[str, Any]) -> Any:
    """``json.loads`` ``object_hook``: tagged maps -> NumPy arrays and scalars."""
    if _TAG not in obj:
        return obj
    descr = obj.get("dtype")
    if not isinstance(descr, str):
        raise ValueError(f"json-numpy dtype must be a typestring, got {descr!r}")
    dtype = np.dtype(descr)
    _check_dtype(dtype, "decode")
    shape = tuple(int(n) for n in obj.get("shape", []))
    try:
        data = base64.b64decode(obj[_TAG], validate=True)
    except (binascii.Error, TypeError) as exc:
        raise ValueError(f"json-numpy payload is not base64: {exc}") from exc
    expected_bytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if len(data) != expected_bytes:
        raise ValueError(
            f"json-numpy payload has {len(data)} bytes, shape {shape} of {dtype} needs {expected_bytes}"
        )
    arr = np.frombuffer(data, dtype=dtype).reshape(shape).copy()
    return arr[()] if shape == () else arr


def dumps(obj: Any) -> str:
    """Serialize ``obj`` (nested dicts/lists of NumPy arrays, scalars, str, ...) to json-numpy text."""
    return json.dumps(obj, default=_encode)


def loads(text: str | bytes) -> Any:
    """Deserialize json-numpy text written by :func:`dumps` or by the ``json_numpy`` package."""
    return json.loads(text, object_hook=_decode)
