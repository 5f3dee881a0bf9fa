"""The tactedge dataset: one file, memory-mappable, versioned, written atomically.

Layout (all integers little-endian; see ``docs/dataset-format.md``)::

    offset 0   magic        8 bytes  b"\\x89TDS\\r\\n\\x1a\\n"
    offset 8   version      u32      FORMAT_VERSION
    offset 12  header_crc   u32      zlib.crc32 of the header bytes
    offset 16  header_len   u64
    offset 24  header       header_len bytes of UTF-8 JSON
    ...        padding to a 64-byte boundary = data_offset
    data       raw C-order arrays, each starting on a 64-byte boundary

The JSON header names every array with its dtype, shape, offset (relative to
``data_offset``), byte count and CRC-32, so a reader can ``np.memmap`` the
samples of a corpus that does not fit in RAM, detect a truncated file from its
size alone and a corrupted one from the checksums. Only plain numeric and
fixed-width string dtypes are accepted: nothing is ever unpickled.
"""

from __future__ import annotations

import json
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge._atomic import atomic_file
from tactedge.errors import DatasetError, GeometryMismatchError
from tactedge.geometry import SensorGeometry

__all__ = [
    "FORMAT_VERSION", "MAGIC", "MAX_NONFINITE_FRACTION", "Dataset", "check_nonfinite",
    "read_tactedge", "write_tactedge",
]

MAGIC = b"\x89TDS\r\n\x1a\n"
FORMAT_VERSION = 1
_PREFIX = struct.Struct("<8sIIQ")
_ALIGN = 64
_CHUNK_BYTES = 16 << 20
_SAMPLE_DTYPES = ("uint8", "uint16", "float32")
# dtypes a provenance column may have; 'U' (fixed-width unicode) is checked separately.
_PROV_KINDS = "biuf"
# The non-finite rule (docs/dataset-format.md): a sample holding any NaN/Inf is dropped
# whole and counted; more than this fraction of the samples that count is a broken
# recording, refused.
MAX_NONFINITE_FRACTION = 0.05


def check_nonfinite(bad: npt.NDArray[np.bool_], counted: npt.NDArray[np.bool_]) -> int:
    """How many of the ``counted`` samples are non-finite (``bad``); :class:`DatasetError`
    when that is more than :data:`MAX_NONFINITE_FRACTION` of them."""
    n_bad, n = int((bad & counted).sum()), int(counted.sum())
    if n_bad > MAX_NONFINITE_FRACTION * n:
        raise DatasetError(
            f"{n_bad} of {n} samples hold NaN/Inf values (more than "
            f"{MAX_NONFINITE_FRACTION:.0%}): refusing a broken recording"
        )
    return n_bad


def _align(n: int) -> int:
    return (n + _ALIGN - 1) // _ALIGN * _ALIGN


@dataclass(frozen=True, eq=False)
class Dataset:
    """Sweeps in raw sensor units with their labels, geometry and provenance.

    ``samples: [N, L, rows, cols]`` (uint8, uint16 or float32; may be a read-only
    memmap), ``labels: int64 [N]`` with -1 meaning unlabelled, ``class_names`` for
    labels ``0..K-1``, ``provenance``: columns of length N (e.g. ``"day"``,
    ``"session"``, ``"source"``), ``meta``: free JSON (generator, seed, ...).
    """

    samples: npt.NDArray[Any]
    labels: npt.NDArray[np.int64]
    class_names: tuple[str, ...]
    geometry: SensorGeometry = field(default_factory=SensorGeometry)
    provenance: dict[str, npt.NDArray[Any]] = field(default_factory=dict)
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        s, g = self.samples, self.geometry
        if s.ndim != 4:
            raise DatasetError(f"samples must be [N, L, rows, cols], got shape {s.shape}")
        if s.shape[2:] != (g.rows, g.cols):
            raise GeometryMismatchError(
                f"samples have {s.shape[2]}×{s.shape[3]} taxels but the geometry says "
                f"{g.rows}×{g.cols}"
            )
        if s.dtype.name not in _SAMPLE_DTYPES:
            raise DatasetError(f"samples dtype must be one of {_SAMPLE_DTYPES}, got {s.dtype}")
        if s.dtype.kind == "u" and s.dtype.itemsize * 8 < g.adc_bits:
            raise DatasetError(f"{s.dtype} samples cannot hold {g.adc_bits}-bit values")
        n = s.shape[0]
        if self.labels.shape != (n,) or self.labels.dtype != np.int64:
            raise DatasetError(
                f"labels must be int64 [{n}], got {self.labels.dtype} {self.labels.shape}"
            )
        k = len(self.class_names)
        if n and (self.labels.min() < -1 or self.labels.max() >= k):
            bad = self.labels[(self.labels < -1) | (self.labels >= k)]
            raise DatasetError(
                f"{bad.size} labels out of range -1..{k - 1} (e.g. {int(bad[0])}); "
                f"there are {k} class names"
            )
        if len(set(self.class_names)) != k:
            raise DatasetError(f"class names are not unique: {self.class_names}")
        for name, col in self.provenance.items():
            if col.shape != (n,):
                raise DatasetError(f"provenance {name!r} has shape {col.shape}, expected ({n},)")
            if col.dtype.kind not in _PROV_KINDS + "U":
                raise DatasetError(f"provenance {name!r} has unsupported dtype {col.dtype}")

    def __len__(self) -> int:
        return int(self.samples.shape[0])

    @property
    def length(self) -> int:
        """Steps per sample, L."""
        return int(self.samples.shape[1])

    @property
    def n_classes(self) -> int:
        return len(self.class_names)

    def windows(self) -> npt.NDArray[Any]:
        """``[N, L, T]`` view of the samples, taxels flattened row-major (no copy)."""
        s = self.samples
        return s.reshape(s.shape[0], s.shape[1], s.shape[2] * s.shape[3])

    def class_counts(self) -> npt.NDArray[np.int64]:
        """Samples per class, ``[K]`` (unlabelled samples are not counted)."""
        lab = self.labels[self.labels >= 0]
        return np.bincount(lab, minlength=self.n_classes).astype(np.int64)

    def nonfinite_mask(self) -> npt.NDArray[np.bool_]:
        """``[N]`` True where a sample holds a NaN or Inf (never for integer samples)."""
        n = len(self)
        mask = np.zeros(n, bool)
        if self.samples.dtype.kind != "f" or n == 0:
            return mask
        for lo, hi in _sample_chunks(self.samples):
            block = np.asarray(self.samples[lo:hi]).reshape(hi - lo, -1)
            mask[lo:hi] = ~np.isfinite(block).all(axis=1)
        return mask

    @cached_property
    def nonfinite_count(self) -> int:
        """How many samples hold a NaN or Inf (computed once)."""
        return int(self.nonfinite_mask().sum())

    def subset(self, index: npt.ArrayLike) -> Dataset:
        """A new in-memory dataset holding the samples at ``index`` (in that order)."""
        idx = np.asarray(index, dtype=np.int64)
        return Dataset(
            samples=np.ascontiguousarray(self.samples[idx]),
            labels=self.labels[idx].copy(),
            class_names=self.class_names,
            geometry=self.geometry,
            provenance={k: v[idx].copy() for k, v in self.provenance.items()},
            meta=dict(self.meta),
        )

    def drop_nonfinite(self) -> Dataset:
        """The non-finite rule: a sample with any NaN/Inf is dropped whole and counted
        (``meta["dropped_nonfinite"]``); :class:`DatasetError` if more than
        :data:`MAX_NONFINITE_FRACTION` of the labelled samples (of all samples, in an
        unlabelled corpus) are non-finite. Training applies the same rule in place,
        treating such samples as unlabelled so that indices into the file stay valid."""
        bad = self.nonfinite_mask()
        labelled = self.labels >= 0
        check_nonfinite(bad, labelled if labelled.any() else np.ones(len(self), bool))
        keep = np.flatnonzero(~bad)
        if keep.size == len(self):
            return self
        out = self.subset(keep)
        out.meta["dropped_nonfinite"] = int(len(self) - keep.size)
        return out


def _sample_chunks(samples: npt.NDArray[Any]) -> Iterator[tuple[int, int]]:
    per = max(1, _CHUNK_BYTES // max(1, samples[:1].nbytes))
    n = samples.shape[0]
    for lo in range(0, n, per):
        yield lo, min(n, lo + per)


def _columns(ds: Dataset) -> dict[str, npt.NDArray[Any]]:
    cols: dict[str, npt.NDArray[Any]] = {"samples": ds.samples, "labels": ds.labels}
    for name, col in ds.provenance.items():
        cols[f"provenance/{name}"] = col
    return cols


def write_tactedge(ds: Dataset, path: str | os.PathLike[str]) -> None:
    """Write ``ds`` to ``path`` atomically (temp file in the same folder, fsync, rename)."""
    path = Path(path)
    cols = _columns(ds)
    table: dict[str, dict[str, Any]] = {}
    offset = end = 0
    for name, arr in cols.items():
        dt = arr.dtype.newbyteorder("<") if arr.dtype.byteorder == ">" else arr.dtype
        # A fixed-width placeholder keeps the header the same length once the CRC is known.
        table[name] = {"dtype": dt.str, "shape": list(arr.shape), "offset": offset,
                       "nbytes": int(arr.nbytes), "crc32": "00000000"}
        end = offset + int(arr.nbytes)
        offset = _align(end)
    header: dict[str, Any] = {
        "format": "tactedge-dataset",
        "version": FORMAT_VERSION,
        "n": len(ds),
        "length": ds.length,
        "geometry": ds.geometry.to_dict(),
        "class_names": list(ds.class_names),
        "nonfinite": int(ds.nonfinite_count),
        "meta": ds.meta,
        "arrays": table,
    }

    def encode() -> bytes:
        try:
            return json.dumps(header, sort_keys=True, allow_nan=False).encode()
        except (TypeError, ValueError) as exc:
            raise DatasetError(f"dataset meta is not plain JSON: {exc}") from exc

    blob = encode()
    data_offset = _align(_PREFIX.size + len(blob))
    header["file_size"] = data_offset + end
    header["data_offset"] = data_offset
    blob = encode()
    data_offset2 = _align(_PREFIX.size + len(blob))
    if data_offset2 != data_offset:  # the two new fields crossed an alignment boundary
        header["data_offset"] = data_offset = data_offset2
        header["file_size"] = data_offset + end
        blob = encode()
    with atomic_file(path, "wb") as f:
        f.write(_PREFIX.pack(MAGIC, FORMAT_VERSION, 0, len(blob)))
        f.write(blob)
        for name, arr in cols.items():
            f.seek(data_offset + table[name]["offset"])
            table[name]["crc32"] = f"{_write_array(f, arr):08x}"
        f.truncate(header["file_size"])
        blob2 = encode()
        assert len(blob2) == len(blob)
        f.seek(0)
        f.write(_PREFIX.pack(MAGIC, FORMAT_VERSION, zlib.crc32(blob2), len(blob2)))
        f.write(blob2)


def _write_array(f: Any, arr: npt.NDArray[Any]) -> int:
    crc = 0
    if arr.ndim == 0 or arr.shape[0] == 0:
        return crc
    for lo, hi in _sample_chunks(arr):
        block = np.ascontiguousarray(arr[lo:hi])
        if block.dtype.byteorder == ">":
            block = block.astype(block.dtype.newbyteorder("<"))
        buf = block.tobytes()
        crc = zlib.crc32(buf, crc)
        f.write(buf)
    return crc


def _check_dtype(name: str, s: str) -> np.dtype[Any]:
    try:
        dt = np.dtype(s)
    except TypeError as exc:
        raise DatasetError(f"array {name!r}: unknown dtype {s!r}") from exc
    if dt.kind not in _PROV_KINDS + "U" or dt.hasobject:
        raise DatasetError(f"array {name!r}: dtype {s!r} is not allowed")
    return dt


def read_header(path: Path) -> dict[str, Any]:
    """Read and check the prefix and JSON header of a tactedge dataset file."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        prefix = f.read(_PREFIX.size)
        if len(prefix) < _PREFIX.size:
            raise DatasetError(f"{path}: truncated ({size} bytes), not even a header")
        magic, version, crc, hlen = _PREFIX.unpack(prefix)
        if magic != MAGIC:
            raise DatasetError(f"{path}: not a tactedge dataset (bad magic)")
        if version > FORMAT_VERSION or version < 1:
            raise DatasetError(
                f"{path}: dataset format version {version}; this tactedge reads up to "
                f"{FORMAT_VERSION} (upgrade tactedge)"
            )
        if _PREFIX.size + hlen > size:
            raise DatasetError(f"{path}: truncated inside the header ({size} bytes)")
        blob = f.read(hlen)
    if zlib.crc32(blob) != crc:
        raise DatasetError(f"{path}: header checksum mismatch (corrupt file)")
    try:
        header: dict[str, Any] = json.loads(blob)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"{path}: header is not valid JSON") from exc
    if header.get("file_size") != size:
        raise DatasetError(
            f"{path}: file is {size} bytes but its header says {header.get('file_size')} "
            "(truncated or appended to)"
        )
    return header


def read_tactedge(path: str | os.PathLike[str], *, mmap: bool = True,
                  verify: bool = False) -> Dataset:
    """Open a tactedge dataset; samples are a read-only memmap unless ``mmap=False``.

    ``verify=True`` also checks every array's CRC-32 (reads the whole file).
    """
    path = Path(path)
    h = read_header(path)
    try:
        data_offset = int(h["data_offset"])
        table: dict[str, Any] = h["arrays"]
        arrays: dict[str, npt.NDArray[Any]] = {}
        for name, spec in table.items():
            dt = _check_dtype(name, spec["dtype"])
            shape = tuple(int(x) for x in spec["shape"])
            nbytes = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
            start = data_offset + int(spec["offset"])
            if nbytes != int(spec["nbytes"]) or start + nbytes > h["file_size"]:
                raise DatasetError(f"{path}: array {name!r} does not fit the file")
            arr: npt.NDArray[Any]
            if nbytes == 0:
                arr = np.zeros(shape, dt)
            elif mmap and name == "samples":
                arr = np.memmap(path, dtype=dt, mode="r", offset=start, shape=shape)
            else:
                arr = np.fromfile(path, dtype=dt, count=nbytes // dt.itemsize,
                                  offset=start).reshape(shape)
            if verify and nbytes and _crc_of(arr) != int(spec["crc32"], 16):
                raise DatasetError(f"{path}: array {name!r} checksum mismatch (corrupt file)")
            arrays[name] = arr
        prov = {k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith("provenance/")}
        ds = Dataset(
            samples=arrays["samples"],
            labels=arrays["labels"].astype(np.int64, copy=False),
            class_names=tuple(str(c) for c in h["class_names"]),
            geometry=SensorGeometry.from_dict(h["geometry"]),
            provenance=prov,
            meta=dict(h.get("meta") or {}),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise DatasetError(f"{path}: inconsistent header ({exc})") from exc
    # The writer counted non-finite samples; trust it unless asked to verify.
    ds.__dict__["nonfinite_count"] = (
        int(ds.nonfinite_mask().sum()) if verify else int(h.get("nonfinite", 0))
    )
    return ds


def _crc_of(arr: npt.NDArray[Any]) -> int:
    crc = 0
    for lo, hi in _sample_chunks(arr):
        crc = zlib.crc32(np.ascontiguousarray(arr[lo:hi]).tobytes(), crc)
    return crc
