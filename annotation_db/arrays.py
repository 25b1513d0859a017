"""Compact, exact array encoding for database columns.

An encoded array is one ``bytes`` value: a 4-byte magic ``b"UFA1"``, a 1-byte dtype code, a 1-byte ``ndim``, then
``ndim`` little-endian ``uint32`` dimensions, then the raw little-endian element bytes (C order). Decoding gives back
the identical values bit for bit (float64 poses and joint values are never rounded). Names (joint names, actuator
names, contact body names) are stored beside the array in a JSON column, never inside it.

Only numeric dtypes are allowed: ``float64`` (default), ``float32``, ``int64``, ``int32``, ``uint8``, ``bool``.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from typing import overload

import numpy as np

from server.errors import UserError

MAGIC = b"UFA1"

# code -> little-endian dtype. Codes are part of the stored format: never renumber.
_DTYPES: dict[int, np.dtype] = {
    1: np.dtype("<f8"),
    2: np.dtype("<f4"),
    3: np.dtype("<i8"),
    4: np.dtype("<i4"),
    5: np.dtype("u1"),
    6: np.dtype("?"),
}
_CODES = {dt: code for code, dt in _DTYPES.items()}


class ArrayEncodingError(UserError):
    """An array cannot be stored (wrong dtype, NaN where not allowed, wrong shape) or a stored blob is corrupt."""

    code = "array"


_F8 = np.dtype("<f8")
_HEADERS: dict[tuple[int, tuple[int, ...]], bytes] = {}


def _header(code: int, shape: tuple[int, ...]) -> bytes:
    key = (code, shape)
    header = _HEADERS.get(key)
    if header is None:
        header = MAGIC + struct.pack("<BB", code, len(shape)) + struct.pack(f"<{len(shape)}I", *shape)
        if len(_HEADERS) < 4096:
            _HEADERS[key] = header
    return header


def encode_array(values: np.ndarray | Sequence, dtype: str | np.dtype = "<f8") -> bytes:
    """Encode ``values`` as a self-describing little-endian blob (see the module docstring)."""
    if isinstance(values, np.ndarray) and values.dtype == _F8 and dtype == "<f8" and values.ndim <= 8:
        return _header(1, values.shape) + values.tobytes(order="C")  # the hot path: float64 in, float64 out
    want = np.dtype(dtype).newbyteorder("<") if np.dtype(dtype).itemsize > 1 else np.dtype(dtype)
    if want not in _CODES:
        raise ArrayEncodingError(
            f"unsupported array dtype {np.dtype(dtype)}; use float64, float32, int64, int32, uint8 or bool"
        )
    arr = np.asarray(values)
    if arr.dtype.kind not in "biuf":
        raise ArrayEncodingError(f"array must be numeric, got dtype {arr.dtype}")
    if arr.ndim > 8:
        raise ArrayEncodingError(f"array has {arr.ndim} dimensions; at most 8 are stored")
    arr = np.ascontiguousarray(arr, dtype=want)
    return _header(_CODES[want], arr.shape) + arr.tobytes(order="C")


_SHAPE_FORMATS = [struct.Struct(f"<{n}I") for n in range(9)]


@overload
def decode_array(blob: bytes | memoryview, copy: bool = True) -> np.ndarray: ...
@overload
def decode_array(blob: None, copy: bool = True) -> None: ...
@overload
def decode_array(blob: bytes | memoryview | None, copy: bool = True) -> np.ndarray | None: ...
def decode_array(blob: bytes | memoryview | None, copy: bool = True) -> np.ndarray | None:
    """Decode a blob written by :func:`encode_array` (``None`` stays ``None``).

    ``copy=True`` gives a fresh writable array; ``copy=False`` a read-only view of the blob (faster, for exports).
    """
    if blob is None:
        return None
    if type(blob) is not bytes:
        blob = bytes(blob)
    if len(blob) < 6 or blob[:4] != MAGIC:
        raise ArrayEncodingError("stored array is corrupt: bad header")
    code, ndim = blob[4], blob[5]
    dtype = _DTYPES.get(code)
    if dtype is None or ndim > 8:
        raise ArrayEncodingError(f"stored array is corrupt: unknown dtype code {code} or {ndim} dimensions")
    offset = 6 + 4 * ndim
    if len(blob) < offset:
        raise ArrayEncodingError("stored array is corrupt: truncated header")
    shape = _SHAPE_FORMATS[ndim].unpack_from(blob, 6)
    count = math.prod(shape)
    if len(blob) - offset != count * dtype.itemsize:
        raise ArrayEncodingError(
            f"stored array is corrupt: {len(blob) - offset} data bytes for shape {tuple(shape)} of {dtype}"
        )
    arr = np.frombuffer(blob, dtype=dtype, count=count, offset=offset).reshape(shape)
    return arr.copy() if copy else arr


def _shape_matches(got: tuple[int, ...], want: tuple[int | None, ...]) -> bool:
    if got == want:
        return True
    return len(got) == len(want) and None in want and all(w is None or g == w for g, w in zip(got, want))


def as_float_array(
    values: np.ndarray | Sequence | None,
    name: str,
    shape: tuple[int | None, ...] | None = None,
    allow_none: bool = False,
    allow_nan: bool = False,
) -> np.ndarray | None:
    """Validate a numeric input: float64, the given ``shape`` (``None`` = any length on that axis), finite values.

    Raises :class:`ArrayEncodingError` naming the field, so a bad capture is refused before anything is written.
    """
    if values is None:
        if allow_none:
            return None
        raise ArrayEncodingError(f"{name} is required")
    if isinstance(values, np.ndarray) and values.dtype == _F8:
        arr = values
    else:
        try:
            arr = np.asarray(values, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ArrayEncodingError(f"{name} must be numeric: {exc}") from None
    if shape is not None and not _shape_matches(arr.shape, shape):
        pretty = tuple("n" if s is None else s for s in shape)
        raise ArrayEncodingError(f"{name} must have shape {pretty}, got {arr.shape}", code="shape")
    if not allow_nan and not np.isfinite(arr).all():
        raise ArrayEncodingError(f"{name} contains NaN or infinite values", code="nan")
    return arr
