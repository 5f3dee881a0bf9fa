"""Class statistics: the class memory (:class:`~tactedge.runtime.head.ClassMemory`) of
labelled features, the one computation the export (over the training split) and
recalibration (over the shots, pooled with the parent's memory) both use.

Per class: the mean of the features, and of the normalized windows the mean level
and the texture's temporal spread per taxel; over all classes the pooled
within-class std of the features and, given each window's recording day, how far a
day moves the levels (``day_spread``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.errors import RecalibrationError
from tactedge.runtime.head import ClassMemory

__all__ = ["class_memory", "level_and_spread", "pooled_std"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]


def level_and_spread(x: npt.NDArray[np.float32]) -> tuple[F64, F64]:
    """Of one class's normalized windows ``x [n, L, T]``: the mean level per taxel and
    the mean over windows of each window's temporal std per taxel (its texture)."""
    level: F64 = x.mean(axis=(0, 1), dtype=np.float64)
    spread: F64 = x.std(axis=1, dtype=np.float64).mean(axis=0)
    return level, spread


def pooled_std(feat: F64, centre: npt.NDArray[Any], dof: int) -> F64:
    """The pooled within-class std of ``feat [N, D]`` about ``centre [N, D]`` (each
    sample's class mean) over ``dof`` degrees of freedom; the plain std without any."""
    resid = feat - centre
    out: F64 = np.sqrt((resid**2).sum(axis=0) / dof) if dof > 0 else feat.std(axis=0)
    return out


def class_memory(feat: F64, labels: I64, names: tuple[str, ...],
                 x: npt.NDArray[np.float32] | None = None,
                 tensor: str | None = None, days: npt.ArrayLike | None = None) -> ClassMemory:
    """Per-class means and the pooled within-class std of ``feat`` (labels index names);
    with the normalized windows ``x [N, L, T]``, each class's mean level per taxel too,
    and with each window's recording day or session ``days [N]`` (any labels), how far
    a day moves those levels (``day_spread``). ``tensor``: the graph tensor ``feat`` is
    of (``ClassMemory.tensor``)."""
    k = len(names)
    counts = np.bincount(labels, minlength=k)
    if (counts == 0).any():
        raise RecalibrationError(f"no samples of {[names[c] for c in np.flatnonzero(counts == 0)]}")
    mean = np.stack([feat[labels == c].mean(axis=0) for c in range(k)])
    std = pooled_std(feat, mean[labels], len(labels) - k)
    level = spread = None
    if x is not None:
        per_class = [level_and_spread(x[labels == c]) for c in range(k)]
        level = np.stack([lv for lv, _ in per_class]).astype(np.float32)
        spread = np.stack([sp for _, sp in per_class]).astype(np.float32)
    day_spread = None
    if x is not None and level is not None and days is not None:
        day_spread = _day_spread(x, labels, np.asarray(days), level)
    return ClassMemory(names, mean.astype(np.float32), std.astype(np.float32),
                       tuple(int(c) for c in counts), level, spread, tensor, day_spread)


def _day_spread(x: npt.NDArray[np.float32], labels: I64, days: npt.NDArray[Any],
                level: npt.NDArray[np.float32]) -> npt.NDArray[np.float32] | None:
    """Pooled std over (class, day) groups of the group's mean level about its class's."""
    if days.shape != labels.shape:
        raise RecalibrationError(f"days must give one value per window ({len(labels)}), "
                                 f"got {list(days.shape)}")
    per_window = x.mean(axis=1, dtype=np.float64)  # [N, T]
    resid, groups = [], 0
    for c in np.unique(labels):
        for d in np.unique(days[labels == c]):
            sel = (labels == c) & (days == d)
            resid.append(per_window[sel].mean(axis=0) - level[c])
            groups += 1
    dof = groups - len(np.unique(labels))
    if dof < 1:
        return None  # one day per class: nothing says how a day moves the levels
    out: npt.NDArray[np.float32] = np.sqrt((np.stack(resid) ** 2).sum(axis=0) / dof
                                           ).astype(np.float32)
    return out
