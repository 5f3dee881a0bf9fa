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

if TYPE_CHECKING:
    from tactedge.data import Dataset
    from tactedge.preprocess import Normalizer

__all__ = [
    "MAX_NONFINITE_FRACTION",
    "check_matches",
    "fit_normalizer",
    "normalize",
    "supervised_labels",
]

_CHUNK = 256  # samples per normalization chunk: bounded memory on memmapped corpora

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
    from tactedge.geometry import SensorGeometry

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
        raise DatasetError(
            f"the dataset's classes {list(ds.class_names)[:4]}... differ from the model's "
            f"{list(names)[:4]}..."
        )


def _windows(ds: Dataset) -> npt.NDArray[Any]:
    n, length = ds.samples.shape[:2]
    return ds.samples.reshape(n, length, ds.geometry.taxels)


def fit_normalizer(ds: Dataset, train_idx: I64) -> Normalizer:
    """The fixed-mode, per-taxel :class:`Normalizer` of the training samples only."""
    from tactedge.preprocess import Normalizer

    if train_idx.size == 0:
        raise DatasetError("no training samples to fit the normalization on")
    raw = np.asarray(_windows(ds)[np.sort(train_idx)], dtype=np.float32)
    return Normalizer.fit(raw, adc_max=ds.geometry.adc_max)


def normalize(normalizer: Normalizer, ds: Dataset, idx: I64) -> F32:
    """``float32 [n, L, T]``: the samples ``idx`` through ``normalizer``, chunk by chunk."""
    win = _windows(ds)
    n, length, taxels = idx.size, win.shape[1], win.shape[2]
    out = np.empty((n, length, taxels), dtype=np.float32)
    for i in range(0, n, _CHUNK):
        part = np.ascontiguousarray(win[idx[i : i + _CHUNK]], dtype=np.float32)
        out[i : i + part.shape[0]] = normalizer(part)
    return out
