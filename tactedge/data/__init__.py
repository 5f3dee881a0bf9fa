"""Datasets on disk: the tactedge format, the TactMat ``.h5`` reader, the synthetic skin.

``load_dataset`` tells the formats apart by content, not by file name::

    from tactedge.data import load_dataset
    ds = load_dataset("tactmat.h5")        # or a file written by save_dataset / tactedge data synth
    ds.samples.shape                       # [N, L, rows, cols], raw sensor units
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from tactedge._cli_types import not_regular
from tactedge.data.format import Dataset, read_tactedge, write_tactedge
from tactedge.errors import DatasetError

__all__ = ["Dataset", "load_dataset", "save_dataset"]

_log = logging.getLogger(__name__)
_HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"


def _is_hdf5(path: Path) -> bool:
    # HDF5 allows a user block of 0, 512, 1024, 2048, ... bytes before the superblock.
    with open(path, "rb") as f:
        for off in (0, 512, 1024, 2048, 4096):
            f.seek(off)
            if f.read(8) == _HDF5_MAGIC:
                return True
    return False


def load_dataset(
    path: str | os.PathLike[str], *, mmap: bool = True, verify: bool = False
) -> Dataset:
    """Open a tactedge dataset or a TactMat ``.h5`` file, recognised by content.

    tactedge files are memory-mapped (``mmap=False`` reads them into RAM);
    ``verify=True`` checks every checksum (tactedge) or the genuine file's hash
    (TactMat). Samples holding NaN/Inf are counted (``ds.nonfinite_count``,
    logged as a warning), never silently dropped.
    """
    p = Path(path)
    kind = not_regular(p)
    if kind is not None:
        raise DatasetError(f"{p} is {kind}, not a dataset file")
    if not p.is_file():
        raise DatasetError(f"{p}: no such dataset file")
    try:
        if _is_hdf5(p):
            # h5py (the tactmat extra), and the reader imports this package
            from tactedge.data.tactmat import read_tactmat

            ds = read_tactmat(p, check_hash=verify)
        else:
            ds = read_tactedge(p, mmap=mmap, verify=verify)
    except OSError as exc:  # permissions, I/O errors: say which file, keep the cause
        raise DatasetError(f"{p}: cannot read the file ({exc.strerror or exc})") from exc
    if ds.nonfinite_count:
        _log.warning("%s: %d of %d samples contain NaN or Inf", p, ds.nonfinite_count, len(ds))
    return ds


def save_dataset(ds: Dataset, path: str | os.PathLike[str]) -> None:
    """Write ``ds`` in the tactedge format, atomically (temp file, fsync, ``os.replace``)."""
    write_tactedge(ds, path)
