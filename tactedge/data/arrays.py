"""A :class:`Dataset` from plain numpy arrays in any axis order (``tactedge data import``).

Published tactile datasets are usually a samples array plus a label array, with
the axes in whatever order their authors chose: ``[N, rows, cols, L]``,
``[N, L, T]`` (taxels already flattened), ``[N, T, L]``, ... The caller names
the order with a *layout*, one letter per axis:

======  =====================================================
``N``   samples (sweeps)
``L``   time steps of one sample
``R``   taxel rows        ``C``  taxel columns (with ``R``)
``T``   taxels flattened row-major (instead of ``R`` and ``C``)
======  =====================================================

Every check refuses with the reason (:class:`DatasetError`); nothing is guessed:
a ``T`` axis needs the grid (``rows``/``cols``), integer labels need class names.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.data.format import Dataset
from tactedge.errors import DatasetError
from tactedge.geometry import SensorGeometry

__all__ = ["dataset_from_arrays", "parse_layout"]

_AXES = frozenset("NLRCT")
_CHUNK = 256  # samples per value check: bounded memory on memory-mapped inputs


def parse_layout(layout: str | Sequence[str], ndim: int) -> tuple[str, ...]:
    """``"N,R,C,L"`` → ``("N", "R", "C", "L")``, checked against an array of ``ndim`` axes."""
    axes = tuple(a.strip().upper() for a in (layout.split(",") if isinstance(layout, str)
                                              else layout))
    bad = [a for a in axes if a not in _AXES]
    if bad:
        raise DatasetError(f"layout {','.join(axes)}: unknown axis {bad[0]!r} "
                           "(use N samples, L steps, R rows, C cols or T taxels)")
    if len(set(axes)) != len(axes):
        raise DatasetError(f"layout {','.join(axes)} names an axis twice")
    if "N" not in axes or "L" not in axes:
        raise DatasetError(f"layout {','.join(axes)} needs an N (samples) and an L (steps) axis")
    grid = {a for a in axes if a in "RCT"}
    if grid not in ({"R", "C"}, {"T"}):
        raise DatasetError(f"layout {','.join(axes)}: the taxels are either R and C "
                           "(a grid) or T (flattened row-major), not both")
    if len(axes) != ndim:
        raise DatasetError(f"layout {','.join(axes)} has {len(axes)} axes, the samples "
                           f"array has {ndim}")
    return axes


def _grid(axes: tuple[str, ...], shape: tuple[int, ...], rows: int | None,
          cols: int | None) -> tuple[int, int]:
    if "T" in axes:
        taxels = shape[axes.index("T")]
        if rows is None and cols is None:
            raise DatasetError(f"the T axis holds {taxels} taxels: give the grid "
                               "(--rows and --cols; they are flattened row-major)")
        rows = rows if rows is not None else taxels // max(1, cols or 1)
        cols = cols if cols is not None else taxels // max(1, rows)
        if rows * cols != taxels:
            raise DatasetError(f"a {rows}×{cols} grid has {rows * cols} taxels, "
                               f"the T axis holds {taxels}")
        return rows, cols
    r, c = shape[axes.index("R")], shape[axes.index("C")]
    for name, given, have in (("rows", rows, r), ("cols", cols, c)):
        if given is not None and given != have:
            raise DatasetError(f"--{name} {given} disagrees with the array's {have} {name}")
    return r, c


def _to_nlrc(samples: npt.NDArray[Any], axes: tuple[str, ...], rows: int,
             cols: int) -> npt.NDArray[Any]:
    if "T" in axes:
        order = [axes.index(a) for a in "NLT"]
        moved = np.transpose(samples, order)
        return moved.reshape(moved.shape[0], moved.shape[1], rows, cols)
    return np.transpose(samples, [axes.index(a) for a in "NLRC"])


def _chunks(n: int) -> range:
    return range(0, n, _CHUNK)


def _sample_values(x: npt.NDArray[Any], geometry: SensorGeometry) -> npt.NDArray[Any]:
    """The samples in a dtype the format stores, after checking their values."""
    adc_max = geometry.adc_max
    kind = x.dtype.kind
    n = x.shape[0]
    if kind == "b" or kind not in "uif":
        raise DatasetError(f"samples of dtype {x.dtype} are not sensor readings "
                           "(need integers or floats)")
    lo, hi = np.inf, -np.inf
    for i in _chunks(n):
        block = np.asarray(x[i : i + _CHUNK])
        fin = block[np.isfinite(block)] if kind == "f" else block
        if fin.size:
            lo, hi = min(lo, float(fin.min())), max(hi, float(fin.max()))
    if hi > adc_max:
        need = int(np.ceil(np.log2(hi + 1))) if hi < 2**16 else None
        hint = (f"give --adc-bits {need} if the ADC has {need} bits"
                if need is not None and need <= 16 else "rescale them to the ADC's digits")
        raise DatasetError(f"sample values reach {hi:g}, above the {geometry.adc_bits}-bit "
                           f"maximum {adc_max}: {hint}")
    if kind in "ui":
        if lo < 0:
            raise DatasetError(f"integer samples go down to {lo:g}: raw ADC readings are "
                               ">= 0 (store offset data as float)")
        target = np.dtype(np.uint8) if geometry.adc_bits <= 8 else np.dtype(np.uint16)
        return x if x.dtype == target else x.astype(target)
    if x.dtype.itemsize > 4 and max(abs(lo), abs(hi)) > float(np.finfo(np.float32).max):
        raise DatasetError(f"sample values reach {max(abs(lo), abs(hi)):g}: beyond float32")
    return x if x.dtype == np.float32 else x.astype(np.float32)


def _labels(labels: npt.NDArray[Any] | None, n: int,
            class_names: Sequence[str] | None) -> tuple[npt.NDArray[np.int64], tuple[str, ...]]:
    if labels is None:  # an unlabelled corpus
        return np.full(n, -1, dtype=np.int64), tuple(class_names or ())
    lab = np.asarray(labels)
    if lab.ndim == 2 and 1 in lab.shape:
        lab = lab.reshape(-1)
    if lab.shape != (n,):
        raise DatasetError(f"labels have shape {lab.shape}, the samples are {n}: need one "
                           "label per sample")
    if lab.dtype.kind in "US":  # names, not indices
        text = lab.astype(str)
        names = tuple(class_names) if class_names else tuple(sorted(set(text.tolist())))
        index = {c: i for i, c in enumerate(names)}
        unknown = sorted(set(text.tolist()) - set(index))
        if unknown:
            raise DatasetError(f"labels {unknown[:5]} are not among the class names")
        return np.array([index[t] for t in text.tolist()], dtype=np.int64), names
    if lab.dtype.kind == "f":
        if not np.isfinite(lab).all() or (lab != np.round(lab)).any():
            raise DatasetError("labels must be whole numbers (class indices, -1 = unlabelled)")
    elif lab.dtype.kind not in "ui":
        raise DatasetError(f"labels of dtype {lab.dtype} are not class indices")
    out = lab.astype(np.int64)
    top = int(out.max()) if n else -1
    if not class_names:
        raise DatasetError(f"labels run up to {top}: name the {top + 1} classes "
                           "(--classes a,b,c or --classes-file FILE, one name a line)")
    k = len(class_names)
    bad = out[(out < -1) | (out >= k)]
    if bad.size:
        raise DatasetError(f"{bad.size} labels outside -1..{k - 1} (e.g. {int(bad[0])}); "
                           f"{k} class names were given")
    return out, tuple(class_names)


def dataset_from_arrays(
    samples: npt.NDArray[Any],
    labels: npt.NDArray[Any] | None,
    *,
    layout: str | Sequence[str],
    rate_hz: float,
    adc_bits: int = 8,
    rows: int | None = None,
    cols: int | None = None,
    class_names: Sequence[str] | None = None,
    meta: dict[str, Any] | None = None,
) -> Dataset:
    """The :class:`Dataset` of ``samples`` (axes named by ``layout``) and ``labels``.

    ``labels``: ``[N]`` class indices (``-1`` = unlabelled; then ``class_names`` name
    0..K-1), class names as strings (the names are then their sorted set unless
    ``class_names`` orders them), or ``None`` for an unlabelled corpus. Integer samples
    must lie in ``0..2**adc_bits - 1`` and are stored as uint8/uint16; float samples
    (in the ADC's digits, NaN/Inf allowed and counted) as float32, their finite values
    at most ``2**adc_bits - 1``.
    """
    arr = np.asarray(samples) if not isinstance(samples, np.ndarray) else samples
    axes = parse_layout(layout, arr.ndim)
    r, c = _grid(axes, tuple(arr.shape), rows, cols)
    geometry = SensorGeometry(rows=r, cols=c, rate_hz=rate_hz, adc_bits=adc_bits)
    nlrc = _to_nlrc(arr, axes, r, c)
    n, length = int(nlrc.shape[0]), int(nlrc.shape[1])
    if n == 0 or length == 0:
        raise DatasetError(f"the samples array {tuple(arr.shape)} holds no data "
                           f"({n} samples of {length} steps)")
    lab, names = _labels(labels, n, class_names)
    values = np.ascontiguousarray(_sample_values(nlrc, geometry))
    return Dataset(samples=values, labels=lab, class_names=names, geometry=geometry,
                   meta=dict(meta or {}))
