"""The numpy twin's :class:`RunningStats` (per-taxel Welford, Chan's merge)."""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from tactedge.errors import PreprocessError
from tactedge.preprocess.inputs import F64, I64, INPUT_DTYPES, native_order, positive_int

__all__ = ["RunningStats"]


class RunningStats:
    """Per-taxel running mean and variance (Welford, float64), for tare and drift.

    ``update(frames [n, T])`` accepts uint8/uint16/float32/float64; non-finite
    values are skipped and counted in ``nonfinite``. ``merge`` and ``merge_blocks``
    combine summaries (Chan et al.'s parallel formula). ``mean``/``var`` are NaN
    for a taxel that has seen no finite value; ``var`` is the population variance.
    """

    def __init__(self, taxels: int) -> None:
        self.taxels = positive_int("taxels", taxels)
        self._n: I64 = np.zeros(self.taxels, dtype=np.int64)
        # Values are accumulated relative to the first finite value per taxel, so
        # a large offset (1e7 + 1e-2 noise) costs no digits.
        self._shift: F64 = np.zeros(self.taxels, dtype=np.float64)
        self._mean: F64 = np.zeros(self.taxels, dtype=np.float64)
        self._m2: F64 = np.zeros(self.taxels, dtype=np.float64)
        self.frames = 0
        self.nonfinite = 0

    def reset(self) -> None:
        self._n[:] = 0
        self._shift[:] = 0.0
        self._mean[:] = 0.0
        self._m2[:] = 0.0
        self.frames = 0
        self.nonfinite = 0

    @property
    def count(self) -> int:
        """Frames seen (including ones with non-finite values)."""
        return self.frames

    @property
    def counts(self) -> I64:
        """Finite values accumulated, per taxel."""
        return self._n.copy()

    @property
    def mean(self) -> F64:
        return np.where(self._n > 0, self._shift + self._mean, np.nan)

    @property
    def var(self) -> F64:
        return np.where(self._n > 0, self._m2 / np.maximum(self._n, 1), np.nan)

    @property
    def std(self) -> F64:
        return np.sqrt(self.var)

    def summary(self) -> tuple[I64, F64, F64]:
        """(counts, mean, m2) per taxel: what ``merge_blocks`` takes, one block."""
        return self._n.copy(), self._shift + self._mean, self._m2.copy()

    def _frames64(self, frames: object) -> NDArray[Any]:
        arr = native_order(np.asarray(frames))
        if arr.dtype not in (*INPUT_DTYPES, np.dtype(np.float64)):
            raise PreprocessError(
                f"frames must be uint8, uint16, float32 or float64, got {arr.dtype}"
            )
        if arr.ndim == 1:
            arr = arr.reshape(1, -1)
        if arr.ndim != 2 or arr.shape[1] != self.taxels:
            raise PreprocessError(f"frames must be [n, {self.taxels}], got {arr.shape}")
        return np.ascontiguousarray(arr)

    def update(self, frames: object) -> None:
        x = self._frames64(frames)
        if x.shape[0] == 0:
            return
        x64 = x.astype(np.float64)
        fin = np.isfinite(x64)
        nb = fin.sum(axis=0).astype(np.int64)
        first = np.take_along_axis(x64, fin.argmax(axis=0)[None, :], axis=0)[0]
        fresh = (self._n == 0) & (nb > 0)
        self._shift = np.where(fresh, first, self._shift)
        self._mean = np.where(fresh, 0.0, self._mean)
        with np.errstate(invalid="ignore"):
            u = np.where(fin, x64 - self._shift, 0.0)
            mb = u.sum(axis=0) / np.maximum(nb, 1)
            m2b = np.where(fin, (u - mb) ** 2, 0.0).sum(axis=0)
        self._n, self._mean, self._m2 = _chan(self._n, self._mean, self._m2, nb, mb, m2b)
        self.frames += int(x.shape[0])
        self.nonfinite += int(x64.size - np.count_nonzero(fin))

    def merge(self, other: RunningStats) -> None:
        """Fold another accumulator's statistics into this one."""
        if not isinstance(other, RunningStats) or other.taxels != self.taxels:
            raise PreprocessError("merge needs a RunningStats with the same taxels")
        n, mean, m2 = other.summary()
        frames, nonfinite = other.frames, other.nonfinite
        self.merge_blocks(n[None, :], mean[None, :], m2[None, :])
        self.frames += frames
        self.nonfinite += nonfinite

    def _blocks(self, counts: object, means: object, m2s: object) -> tuple[I64, F64, F64]:
        n = np.asarray(counts)
        mean = np.ascontiguousarray(means, dtype=np.float64)
        m2 = np.ascontiguousarray(m2s, dtype=np.float64)
        if n.ndim == 1:
            n = np.repeat(n[:, None], self.taxels, axis=1)
        n = np.ascontiguousarray(n, dtype=np.int64)
        shape = (n.shape[0], self.taxels)
        if n.shape != shape or mean.shape != shape or m2.shape != shape:
            raise PreprocessError(f"block summaries must be [k, {self.taxels}] (counts may be [k])")
        if np.any(n < 0) or not (np.all(np.isfinite(mean)) and np.all(np.isfinite(m2))):
            raise PreprocessError("block summaries need counts >= 0 and finite means and m2")
        if np.any(m2 < 0):
            raise PreprocessError("block m2 (sum of squared deviations) must be >= 0")
        return n, mean, m2

    def merge_blocks(self, counts: object, means: object, m2s: object) -> None:
        """Fold k block summaries (counts [k] or [k, T], means [k, T], m2 [k, T]) in.

        m2 is the block's sum of squared deviations from its mean. Frame counters are
        left alone: blocks are summaries, not frames.
        """
        n, mean, m2 = self._blocks(counts, means, m2s)
        # Pairwise tree, vectorized: log2(k) numpy steps instead of k Python ones.
        while n.shape[0] > 1:
            if n.shape[0] % 2:
                pad = ((0, 1), (0, 0))
                n, mean, m2 = np.pad(n, pad), np.pad(mean, pad), np.pad(m2, pad)
            n, mean, m2 = _chan(n[0::2], mean[0::2], m2[0::2], n[1::2], mean[1::2], m2[1::2])
        if n.shape[0]:
            self._combine(n[0], mean[0], m2[0])

    def _combine(self, nb: I64, mb: F64, m2b: F64) -> None:
        """Fold one summary with absolute means ``mb`` into the shifted state."""
        fresh = (self._n == 0) & (nb > 0)
        self._shift = np.where(fresh, mb, self._shift)
        self._mean = np.where(fresh, 0.0, self._mean)
        rel = np.where(nb > 0, mb - self._shift, 0.0)
        self._n, self._mean, self._m2 = _chan(self._n, self._mean, self._m2, nb, rel, m2b)


def _chan(
    na: I64, ma: F64, m2a: F64, nb: I64, mb: F64, m2b: F64
) -> tuple[I64, F64, F64]:
    """Chan, Golub & LeVeque's pairwise combine; exact copies where one side is empty."""
    n = na + nb
    nt = na.astype(np.float64) + nb.astype(np.float64)
    safe = np.where(nt > 0, nt, 1.0)
    d = mb - ma
    mean = ma + d * (nb / safe)
    m2 = m2a + m2b + d * d * (na.astype(np.float64) * nb.astype(np.float64) / safe)
    mean = np.where(na == 0, mb, np.where(nb == 0, ma, mean))
    m2 = np.where(na == 0, m2b, np.where(nb == 0, m2a, m2))
    return n, mean, m2
