"""From a dataset on disk to normalized float32 windows the model trains on.

Training uses exactly the robot's preprocessing: a :class:`tactedge.Normalizer`
fitted (fixed mode, per taxel) on the *training* split only, its ``to_dict()``
stored in the run so export and the runtime apply the very same transform.

Bad input is refused with a message, never silently trained on:

* a dataset whose geometry or window length disagrees with the model →
  :class:`GeometryMismatchError`;
* a label outside ``0..K-1`` (``-1`` = unlabelled is allowed and skipped), or a
  class with no labelled sample → :class:`DatasetError`;
* **non-finite samples** (NaN/Inf, possible in float32 recordings): the dataset
  rule (``tactedge.data.format.check_nonfinite``, ``docs/dataset-format.md``) is
  *dropped whole and counted*. Here such a sample is treated as unlabelled, so it
  is in no train / val / test part (the split is still drawn over the whole
  dataset, so indices stay valid and eval applies the same rule to the same
  file). The count goes into the run's ``data.nonfinite_samples``. If more than
  :data:`MAX_NONFINITE_FRACTION` of the labelled samples are non-finite the
  dataset is refused: that is a broken recording, not noise.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from tactedge.data.format import MAX_NONFINITE_FRACTION, check_nonfinite
from tactedge.errors import DatasetError, GeometryMismatchError
from tactedge.geometry import SensorGeometry
from tactedge.preprocess import Normalizer, RunningStats

if TYPE_CHECKING:
    from tactedge.data import Dataset
    from tactedge.preprocess import Normalizer

__all__ = [
    "CHUNK",
    "MAX_NONFINITE_FRACTION",
    "check_matches",
    "class_difference",
    "fit_normalizer",
    "normalize",
    "normalizer_blocks",
    "normalizer_from_blocks",
    "supervised_labels",
]

CHUNK = 256  # samples per normalization chunk: bounded memory on memmapped corpora

F32 = npt.NDArray[np.float32]
I64 = npt.NDArray[np.int64]


def supervised_labels(ds: Dataset) -> tuple[I64, int]:
    """``(labels, n_nonfinite)``: the labels with non-finite samples set to -1.

    Raises :class:`DatasetError` for out-of-range labels, an empty class, or too
    many non-finite samples (see the module docstring).
    """
    k = len(ds.class_names)
    labels = np.asarray(ds.labels, dtype=np.int64).copy()
    if labels.shape != (ds.samples.shape[0],):
        raise DatasetError(f"{labels.shape[0]} labels for {ds.samples.shape[0]} samples")
    if k < 2:
        raise DatasetError(f"supervised training needs >= 2 classes, the dataset names {k}")
    out = (labels < -1) | (labels >= k)
    if out.any():
        bad = sorted({int(v) for v in labels[out]})[:5]
        raise DatasetError(
            f"{int(out.sum())} labels out of range 0..{k - 1} (e.g. {bad}); -1 means unlabelled"
        )
    labelled = int((labels >= 0).sum())
    if labelled == 0:
        raise DatasetError("the dataset has no labelled sample (an unlabelled corpus?)")
    nonfinite = ds.nonfinite_mask() & (labels >= 0)
    n_bad = check_nonfinite(nonfinite, labels >= 0)
    labels[nonfinite] = -1
    counts = np.bincount(labels[labels >= 0], minlength=k)
    empty = [ds.class_names[c] for c in np.flatnonzero(counts == 0)]
    if empty:
        raise DatasetError(f"classes without any usable labelled sample: {empty[:5]}")
    return labels, n_bad


def check_matches(ds: Dataset, config: dict[str, Any]) -> None:
    """Refuse a dataset whose geometry, window length or classes disagree with a run."""

    want = SensorGeometry.from_dict(config["geometry"])
    g = ds.geometry
    if (g.rows, g.cols) != (want.rows, want.cols):
        raise GeometryMismatchError(
            f"the dataset is {g.rows}×{g.cols} taxels, the model was trained on "
            f"{want.rows}×{want.cols}"
        )
    length = int(config["window"]["length"])
    if ds.samples.shape[1] != length:
        raise GeometryMismatchError(
            f"the dataset has {ds.samples.shape[1]}-step samples, the model takes {length}-step "
            "windows"
        )
    names = tuple(config["class_names"])
    if tuple(ds.class_names) != names:
        raise DatasetError(class_difference(tuple(ds.class_names), names))


def class_difference(data: tuple[str, ...], model: tuple[str, ...], limit: int = 6) -> str:
    """What differs between a dataset's classes and a model's, named: the classes only
    one side has, or (same set) the first index where the orders part."""

    def names(xs: list[str]) -> str:
        more = f" and {len(xs) - limit} more" if len(xs) > limit else ""
        return ", ".join(xs[:limit]) + more

    only_data = [c for c in data if c not in set(model)]
    only_model = [c for c in model if c not in set(data)]
    head = (f"the dataset's {len(data)} classes differ from the model's {len(model)}")
    parts = []
    if only_data:
        parts.append(f"only in the dataset: {names(only_data)}")
    if only_model:
        parts.append(f"only in the model: {names(only_model)}")
    if not parts:
        i = next(i for i, (a, b) in enumerate(zip(data, model, strict=True)) if a != b)
        parts.append(f"same classes in another order: index {i} is {data[i]!r} in the "
                     f"dataset, {model[i]!r} in the model")
    return f"{head}: " + "; ".join(parts)


def _windows(ds: Dataset) -> npt.NDArray[Any]:
    n, length = ds.samples.shape[:2]
    return ds.samples.reshape(n, length, ds.geometry.taxels)


Blocks = tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], npt.NDArray[np.float64]]
"""Per-chunk statistics ``(counts, means, m2)``, each ``float64 [chunks, T]``."""


def normalizer_blocks(ds: Dataset, idx: I64, rank: int = 0, world: int = 1,
                      chunk: int = CHUNK) -> Blocks:
    """The per-taxel statistics of samples ``idx``, one block per chunk of samples.

    The chunks are fixed by ``idx`` and ``chunk`` alone (sorted, ``chunk`` samples each);
    chunk ``c`` is read and summarised only by ``rank == c % world``, the other
    ranks leave its rows at zero. Summing the arrays over ranks (an all-reduce)
    therefore gives every rank the same blocks, bit for bit, whatever ``world``
    is: a sharded fit equals the one-process fit exactly, and no process ever
    holds more than one chunk of the corpus.
    """

    if not 0 <= rank < world or chunk < 1:
        raise DatasetError(f"rank {rank} outside a world of {world}, or chunk {chunk} < 1")
    win = _windows(ds)
    order = np.sort(np.asarray(idx, dtype=np.int64))
    taxels = win.shape[2]
    chunks = max(1, -(-order.size // chunk))
    counts = np.zeros((chunks, taxels), np.float64)
    means = np.zeros((chunks, taxels), np.float64)
    m2 = np.zeros((chunks, taxels), np.float64)
    for c in range(rank, chunks, world):
        part = order[c * chunk : (c + 1) * chunk]
        if part.size == 0:
            continue
        stats = RunningStats(taxels)
        stats.update(np.asarray(win[part], dtype=np.float32).reshape(-1, taxels))
        n, mean, dev = stats.summary()
        counts[c], means[c], m2[c] = n, np.where(n > 0, mean, 0.0), dev
    return counts, means, m2


def normalizer_from_blocks(ds: Dataset, blocks: Blocks) -> Normalizer:
    """The fixed-mode :class:`Normalizer` of summed :func:`normalizer_blocks`."""

    counts, means, m2 = blocks
    stats = RunningStats(means.shape[1])
    stats.merge_blocks(counts.astype(np.int64), means, m2)
    return Normalizer.from_stats(stats, adc_max=ds.geometry.adc_max)


def fit_normalizer(ds: Dataset, train_idx: I64) -> Normalizer:
    """The fixed-mode, per-taxel :class:`Normalizer` of the training samples only.

    Read chunk by chunk (bounded memory on a memory-mapped corpus); the
    distributed pretraining builds the same normalizer from shards with
    :func:`normalizer_blocks` and an all-reduce.
    """
    if train_idx.size == 0:
        raise DatasetError("no training samples to fit the normalization on")
    return normalizer_from_blocks(ds, normalizer_blocks(ds, train_idx))


def normalize(normalizer: Normalizer, ds: Dataset, idx: I64) -> F32:
    """``float32 [n, L, T]``: the samples ``idx`` through ``normalizer``, chunk by chunk."""
    win = _windows(ds)
    n, length, taxels = idx.size, win.shape[1], win.shape[2]
    out = np.empty((n, length, taxels), dtype=np.float32)
    for i in range(0, n, CHUNK):
        part = np.ascontiguousarray(win[idx[i : i + CHUNK]], dtype=np.float32)
        out[i : i + part.shape[0]] = normalizer(part)
    return out
