"""Raw input as both preprocessing backends take it: dtypes, shapes, byte order.

Shared by the C facade and the numpy twin so the two refuse the same inputs with the
same words.
"""

from __future__ import annotations

from typing import Any, NoReturn

import numpy as np
from numpy.typing import NDArray

from tactedge.errors import ConfigError, PreprocessError

__all__ = ["F32", "F64", "I64", "INPUT_DTYPES", "as_frames", "as_input", "native_order",
           "positive_int"]

INPUT_DTYPES = (np.dtype(np.uint8), np.dtype(np.uint16), np.dtype(np.float32))

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


def positive_int(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ConfigError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


def native_order(arr: NDArray[Any]) -> NDArray[Any]:
    """Foreign byte order (e.g. big-endian HDF5 data) converted, losslessly."""
    if arr.dtype.byteorder == (">" if np.little_endian else "<"):
        return arr.astype(arr.dtype.newbyteorder("="))
    return arr


def as_input(x: object, what: str, min_ndim: int, narrow: bool = True) -> NDArray[Any]:
    """Raw input as a C-contiguous uint8/uint16/float32 array (float64 is narrowed,
    unless ``narrow=False``, which lets float64 through as it is)."""
    arr = native_order(np.asarray(x))
    if arr.dtype == np.float64 and not narrow:
        return np.ascontiguousarray(arr) if arr.ndim >= min_ndim else _too_few(arr, what, min_ndim)
    if arr.dtype == np.float64:
        # Narrowing is the documented policy: beyond float32 range becomes ±Inf,
        # which the Normalizer then clips and counts.
        with np.errstate(over="ignore"):
            arr = arr.astype(np.float32)
    if arr.dtype not in INPUT_DTYPES:
        raise PreprocessError(
            f"{what} must be uint8, uint16 or float32 (or float64, narrowed), got {arr.dtype}"
        )
    if arr.ndim < min_ndim:
        _too_few(arr, what, min_ndim)
    return np.ascontiguousarray(arr)


def as_frames(frames: object, taxels: int) -> NDArray[Any]:
    """Frames ``[n, taxels]`` (or one ``[taxels]``) as :func:`as_input` gives them."""
    x = as_input(frames, "frames", 1)
    if x.ndim == 1:
        x = x.reshape(1, -1)
    if x.ndim != 2 or x.shape[1] != taxels:
        raise PreprocessError(f"frames must be [n, {taxels}], got {x.shape}")
    return x


def _too_few(arr: NDArray[Any], what: str, min_ndim: int) -> NoReturn:
    raise PreprocessError(f"{what} needs at least {min_ndim} dimensions, got {arr.shape}")
