"""The TactMat reader: ``tactmat.h5`` exactly as published.

The public release is one compressed HDF5 file with ``samples``
``[materials][sweeps][steps][rows][cols]`` (36 × 100 × 1000 × 4 × 4) and
``materials``, 36 UTF-8 byte strings. It is compressed, so it is read into RAM
(58 MB as uint8) rather than memory-mapped. h5py is the ``tactmat`` extra.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.data.format import Dataset
from tactedge.errors import DatasetError, require
from tactedge.geometry import SensorGeometry

__all__ = ["TACTMAT_BLOB_SHA1", "git_blob_sha1", "read_tactmat"]

# `git hash-object tactmat.h5` of the genuine file
TACTMAT_BLOB_SHA1 = "e4c8394277da3afc341d8b34aa8e8852ed45c9f5"
TACTMAT_RATE_HZ = 750.0


def git_blob_sha1(path: str | os.PathLike[str]) -> str:
    """``sha1(b"blob %d\\0" % size + content)``, the hash ``git hash-object`` prints."""
    p = Path(path)
    h = hashlib.sha1(b"blob %d\0" % p.stat().st_size)
    with open(p, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _decode(names: Any) -> tuple[str, ...]:
    out = []
    for n in names:
        if isinstance(n, bytes | np.bytes_):
            out.append(bytes(n).decode("utf-8").strip("\0").strip())
        else:
            out.append(str(n).strip())
    return tuple(out)


def read_tactmat(path: str | os.PathLike[str], *, check_hash: bool = False) -> Dataset:
    """Read a TactMat file into a :class:`Dataset` (labels = material index).

    ``check_hash=True`` refuses any file but the genuine release
    (:data:`TACTMAT_BLOB_SHA1`). Provenance: ``sweep`` (index within the
    material), ``session`` (block of 10 sweeps between material changes) and
    ``source`` = ``"tactmat"``; the recording day is not in the file.
    """
    p = Path(path)
    if check_hash:
        digest = git_blob_sha1(p)
        if digest != TACTMAT_BLOB_SHA1:
            raise DatasetError(
                f"{p}: git blob SHA-1 {digest} is not the genuine TactMat file "
                f"({TACTMAT_BLOB_SHA1})"
            )
    h5py: Any = require("h5py", "tactmat", "reading TactMat .h5 files")
    try:
        with h5py.File(p, "r") as f:
            for key in ("samples", "materials"):
                if key not in f:
                    raise DatasetError(
                        f"{p}: no dataset {key!r}; a TactMat file holds 'samples' "
                        f"[materials][sweeps][steps][rows][cols] and 'materials' "
                        f"(found {sorted(f.keys())})"
                    )
            raw = f["samples"]
            if raw.ndim != 5:
                raise DatasetError(
                    f"{p}: 'samples' has shape {raw.shape}; TactMat's layout is "
                    "[materials][sweeps][steps][rows][cols], e.g. [36][100][1000][4][4]"
                )
            names = _decode(f["materials"][()])
            samples: npt.NDArray[Any] = raw[()]
    except OSError as exc:
        raise DatasetError(f"{p}: not a readable HDF5 file ({exc})") from exc
    k, s, length, rows, cols = samples.shape
    if len(names) != k:
        raise DatasetError(f"{p}: {len(names)} material names for {k} materials in 'samples'")
    samples = _as_raw(samples, p)
    finite = samples[np.isfinite(samples)] if samples.dtype.kind == "f" else samples
    bits = 8 if samples.dtype == np.uint8 or finite.size == 0 or finite.max() <= 255 else 16
    geometry = SensorGeometry(rows=rows, cols=cols, rate_hz=TACTMAT_RATE_HZ, adc_bits=bits)
    sweep = np.tile(np.arange(s, dtype=np.int64), k)
    labels = np.repeat(np.arange(k, dtype=np.int64), s)
    return Dataset(
        samples=samples.reshape(k * s, length, rows, cols),
        labels=labels,
        class_names=names,
        geometry=geometry,
        provenance={"sweep": sweep, "session": labels * ((s + 9) // 10) + sweep // 10,
                    "source": np.full(k * s, "tactmat")},
        meta={"generator": "tactmat", "path": str(p)},
    )


def _as_raw(samples: npt.NDArray[Any], p: Path) -> npt.NDArray[Any]:
    """Keep integer digits compact; other floats become float32 (NaN counted, not hidden)."""
    if samples.dtype in (np.uint8, np.uint16):
        return samples
    if samples.dtype.kind in "iu":
        if samples.size and (samples.min() < 0 or samples.max() > 65535):
            raise DatasetError(f"{p}: sample values outside 0..65535")
        big = samples.size and samples.max() > 255
        return samples.astype(np.uint16 if big else np.uint8)
    if samples.dtype.kind == "f":
        # Whole numbers within 0..255 are 8-bit digits stored as floats: keep them compact.
        if np.isfinite(samples).all() and samples.size:
            lo, hi = float(samples.min()), float(samples.max())
            if lo >= 0 and hi <= 255 and np.array_equal(samples, np.rint(samples)):
                return samples.astype(np.uint8)
        return samples.astype(np.float32)
    raise DatasetError(f"{p}: 'samples' has dtype {samples.dtype}, expected numbers")
