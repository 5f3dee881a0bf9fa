"""A corpus in shards: many tactedge dataset files read as one, none ever held whole.

A corpus is a folder holding shard files (each a tactedge dataset,
``docs/dataset-format.md``) and ``corpus.json``, the manifest that names them in
order with their sample counts, written last and atomically::

    {"format": "tactedge-corpus/1", "n": 120000, "length": 1000,
     "geometry": {...}, "class_names": [...], "dtype": "|u1", "meta": {...},
     "shards": [{"file": "shard-00000.tds", "n": 4096, "nonfinite": 0}, ...]}

Sample ``i`` of the corpus is sample ``i - start[s]`` of the shard ``s`` whose range
holds it. :class:`ShardedCorpus` opens a shard only when a read needs it, as a
read-only memory map, and keeps at most ``max_open`` maps (least recently used
first out), so the address space a reader takes is bounded by a few shards
whatever the corpus size. Labels are read for the whole corpus (8 bytes a sample);
samples never are.

The normalizer of a corpus is fitted in one streaming pass with one block of moments
per shard (:func:`shard_blocks`, each shard read chunk by chunk into one
:class:`~tactedge.preprocess.RunningStats`), merged in shard order by
``RunningStats.merge_blocks`` (:func:`normalizer_from_shard_blocks`). A shard's block
depends on that shard alone, so processes that each summarise only their own shards
and sum the blocks (an all-reduce) hold the very normalizer one process fits.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import OrderedDict
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from tactedge._atomic import atomic_file
from tactedge.data.format import (
    Dataset,
    check_nonfinite,
    read_header,
    read_tactedge,
    write_tactedge,
)
from tactedge.errors import DatasetError, GeometryMismatchError
from tactedge.geometry import SensorGeometry
from tactedge.preprocess import Normalizer, RunningStats

if TYPE_CHECKING:
    from tactedge.preprocess import Normalizer

__all__ = [
    "CORPUS_FORMAT",
    "MANIFEST",
    "ShardedCorpus",
    "is_corpus",
    "normalizer_from_shard_blocks",
    "shard_blocks",
    "write_corpus",
]

CORPUS_FORMAT = "tactedge-corpus/1"
MANIFEST = "corpus.json"
CHUNK_BYTES = 4 << 20  # raw sample bytes summarised per step within a shard: bounded memory

I64 = npt.NDArray[np.int64]
Blocks = tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]


def is_corpus(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a sharded corpus (a folder with ``corpus.json``, or that file)."""
    p = Path(path)
    return (p / MANIFEST).is_file() or (p.name == MANIFEST and p.is_file())


def write_corpus(out: str | os.PathLike[str], shards: Iterable[Dataset],
                 meta: dict[str, Any] | None = None) -> Path:
    """Write each dataset of ``shards`` as one shard of a corpus in folder ``out``,
    then its manifest (atomically, last: a corpus cut short has no manifest and is
    refused, never read as a smaller one). All shards must share geometry, length,
    sample dtype and class names. Returns the manifest's path."""
    folder = Path(out)
    if (folder / MANIFEST).exists():
        raise DatasetError(f"{folder} already holds a corpus; choose another folder")
    folder.mkdir(parents=True, exist_ok=True)
    entries: list[dict[str, Any]] = []
    first: Dataset | None = None
    for i, ds in enumerate(shards):
        if first is None:
            first = ds
        elif (ds.geometry != first.geometry or ds.length != first.length
              or ds.samples.dtype != first.samples.dtype
              or ds.class_names != first.class_names):
            raise GeometryMismatchError(
                f"shard {i} differs from shard 0 in geometry, length, dtype or classes")
        name = f"shard-{i:05d}.tds"
        write_tactedge(ds, folder / name)
        entries.append({"file": name, "n": len(ds), "nonfinite": int(ds.nonfinite_count)})
    if first is None:
        raise DatasetError("a corpus needs at least one shard")
    doc = {"format": CORPUS_FORMAT, "n": sum(e["n"] for e in entries), "length": first.length,
           "geometry": first.geometry.to_dict(), "class_names": list(first.class_names),
           "dtype": first.samples.dtype.str, "meta": meta or {}, "shards": entries}
    with atomic_file(folder / MANIFEST, "w") as f:
        json.dump(doc, f, indent=1, sort_keys=True)
    return folder / MANIFEST


class ShardedCorpus:
    """The shards of a corpus as one sequence of samples (see the module docstring).

    ``opened``: the shards this reader has mapped so far, for checking that a process
    read only its own.
    """

    def __init__(self, path: str | os.PathLike[str], max_open: int = 2) -> None:
        p = Path(path)
        self.manifest = p if p.name == MANIFEST else p / MANIFEST
        self.folder = self.manifest.parent
        if max_open < 1:
            raise DatasetError(f"max_open must be >= 1, got {max_open}")
        self.max_open = max_open
        try:
            doc = json.loads(self.manifest.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DatasetError(f"{self.manifest}: not a readable corpus manifest ({exc})") from exc
        if not isinstance(doc, dict) or doc.get("format") != CORPUS_FORMAT:
            raise DatasetError(f"{self.manifest}: not a {CORPUS_FORMAT} manifest")
        try:
            self.geometry = SensorGeometry.from_dict(doc["geometry"])
            self.length = int(doc["length"])
            self.class_names = tuple(str(c) for c in doc["class_names"])
            self.meta: dict[str, Any] = dict(doc.get("meta") or {})
            self.files = [self.folder / str(e["file"]) for e in doc["shards"]]
            counts = [int(e["n"]) for e in doc["shards"]]
            self._nonfinite = [int(e.get("nonfinite", 0)) for e in doc["shards"]]
        except (KeyError, TypeError, ValueError) as exc:
            raise DatasetError(f"{self.manifest}: inconsistent manifest ({exc})") from exc
        if not self.files or sum(counts) != int(doc.get("n", -1)):
            raise DatasetError(f"{self.manifest}: its shard counts do not add up to its n")
        self.start: I64 = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self._check_shards(counts)
        self.opened: set[int] = set()
        self._maps: OrderedDict[int, Dataset] = OrderedDict()
        self._labels: I64 | None = None

    def _check_shards(self, counts: Sequence[int]) -> None:
        """Every shard's header against the manifest (headers only: nothing is mapped)."""
        for i, (f, n) in enumerate(zip(self.files, counts, strict=True)):
            if not f.is_file():
                raise DatasetError(f"{self.manifest}: shard {i} ({f.name}) is missing")
            h = read_header(f)  # refuses a truncated or corrupt header
            shape = h.get("arrays", {}).get("samples", {}).get("shape")
            want = [n, self.length, self.geometry.rows, self.geometry.cols]
            if h.get("n") != n or shape != want or \
                    SensorGeometry.from_dict(h["geometry"]) != self.geometry:
                raise DatasetError(f"{f}: shard {i} is not the one the manifest names "
                                   f"(expected samples {want}, found {shape})")

    def __len__(self) -> int:
        return int(self.start[-1])

    @property
    def shards(self) -> int:
        return len(self.files)

    def shard_size(self, s: int) -> int:
        return int(self.start[s + 1] - self.start[s])

    def shard(self, s: int) -> Dataset:
        """Shard ``s`` as a memory-mapped :class:`Dataset` (kept among the last
        ``max_open`` used)."""
        ds = self._maps.get(s)
        if ds is not None:
            self._maps.move_to_end(s)
            return ds
        while len(self._maps) >= self.max_open:  # make room first: never max_open + 1 maps
            self._maps.popitem(last=False)  # its map goes with its last reference
        ds = read_tactedge(self.files[s], mmap=True)
        self.opened.add(s)
        self._maps[s] = ds
        return ds

    @property
    def labels(self) -> I64:
        """``int64 [N]`` for the whole corpus (read once from every shard)."""
        if self._labels is None:
            self._labels = np.concatenate(
                [read_tactedge(f, mmap=True).labels for f in self.files]).astype(np.int64)
        return self._labels

    def locate(self, idx: npt.ArrayLike) -> tuple[I64, I64]:
        """``(shard, index within it)`` of corpus samples ``idx``."""
        i = np.asarray(idx, dtype=np.int64)
        if i.size and (i.min() < 0 or i.max() >= len(self)):
            raise DatasetError(f"sample index out of range 0..{len(self) - 1}")
        s = np.searchsorted(self.start, i, side="right") - 1
        return s.astype(np.int64), (i - self.start[s]).astype(np.int64)

    def read(self, idx: npt.ArrayLike) -> npt.NDArray[Any]:
        """Raw windows ``[n, L, T]`` of corpus samples ``idx``, in that order (a copy)."""
        shard, local = self.locate(idx)
        t = self.geometry.taxels
        out: npt.NDArray[Any] | None = None
        for s in np.unique(shard).tolist():
            at = np.flatnonzero(shard == s)
            part = self.shard(int(s)).windows()[local[at]]
            if out is None:
                out = np.empty((shard.size, self.length, t), dtype=part.dtype)
            out[at] = part
        if out is None:
            return np.empty((0, self.length, t), dtype=np.float32)
        return out

    def nonfinite_mask(self) -> npt.NDArray[np.bool_]:
        """``[N]`` True where a sample holds NaN/Inf; shards whose writer counted none are
        not read."""
        mask = np.zeros(len(self), bool)
        for s, bad in enumerate(self._nonfinite):
            if bad:
                mask[self.start[s]:self.start[s + 1]] = self.shard(s).nonfinite_mask()
        return mask

    def usable(self) -> tuple[I64, int]:
        """``(indices of every finite sample, non-finite count)``, the dataset rule applied."""
        bad = self.nonfinite_mask()
        n_bad = check_nonfinite(bad, np.ones(len(self), dtype=bool))
        return np.flatnonzero(~bad).astype(np.int64), n_bad

    def groups(self, n: int) -> list[I64]:
        """The shards split into ``n`` contiguous groups of about equal sample counts
        (a shard goes to the group its first sample falls in)."""
        if not 1 <= n <= self.shards:
            raise DatasetError(f"{self.shards} shards cannot make {n} groups; write the "
                               "corpus in at least as many shards as there are groups")
        owner = np.minimum(self.start[:-1] * n // max(1, len(self)), n - 1)
        out = [np.flatnonzero(owner == g).astype(np.int64) for g in range(n)]
        if any(g.size == 0 for g in out):  # one huge shard swallowed a neighbour's share
            out = [a.astype(np.int64) for a in np.array_split(np.arange(self.shards), n)]
        return out

    def identity(self) -> dict[str, Any]:
        """The corpus by content: the manifest and every shard's header (with its CRCs)."""
        h = hashlib.sha256(self.manifest.read_bytes())
        for f in self.files:
            h.update(json.dumps(read_header(f), sort_keys=True).encode())
        return {"sha256": h.hexdigest(), "shards": self.shards, "samples": len(self)}


def shard_blocks(corpus: ShardedCorpus, idx: I64, shards: Iterable[int]) -> Blocks:
    """Per-taxel moments ``(counts, means, m2)``, each ``float64 [shards, T]``: row ``s``
    summarises the samples of ``idx`` in shard ``s``, for the shards named (the other
    rows stay zero). Read a few MB at a time; a row depends on its shard alone."""

    t = corpus.geometry.taxels
    counts = np.zeros((corpus.shards, t), np.float64)
    means = np.zeros((corpus.shards, t), np.float64)
    m2 = np.zeros((corpus.shards, t), np.float64)
    shard_of, local = corpus.locate(np.sort(np.asarray(idx, dtype=np.int64)))
    for s in shards:
        rows = local[shard_of == s]
        if rows.size == 0:
            continue
        win = corpus.shard(int(s)).windows()
        chunk = max(1, CHUNK_BYTES // max(1, win[:1].nbytes))
        stats = RunningStats(t)
        for i in range(0, rows.size, chunk):
            stats.update(np.asarray(win[rows[i:i + chunk]], np.float32).reshape(-1, t))
        n, mean, dev = stats.summary()
        counts[s], means[s], m2[s] = n, np.where(n > 0, mean, 0.0), dev
    return counts, means, m2


def normalizer_from_shard_blocks(blocks: Blocks, adc_max: int | None) -> Normalizer:
    """The fixed-mode per-taxel :class:`Normalizer` of (summed) :func:`shard_blocks`."""

    counts, means, m2 = blocks
    stats = RunningStats(means.shape[1])
    stats.merge_blocks(counts.astype(np.int64), means, m2)
    return Normalizer.from_stats(stats, adc_max=adc_max)
