"""Frames: what a skin delivers, one sample of every taxel at one instant."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["Frame", "FrameBatch", "source_restarts"]


@dataclass(frozen=True, slots=True)
class Frame:
    """One frame.

    ``seq``: the device's frame sequence number (monotonic per device boot).
    ``t_device``: device timestamp in microseconds. ``t_host``: host receive time,
    ``time.monotonic()`` seconds. ``taxels``: ``[T]`` raw sensor units, row-major.
    """

    seq: int
    t_device: int
    t_host: float
    taxels: npt.NDArray[np.generic]


@dataclass(frozen=True)
class FrameBatch:
    """Many consecutive frames as arrays, the unit sources and decoders hand over.

    Shapes: ``seq: [n] int64``, ``t_device: [n] int64`` (µs), ``t_host: [n] float64``,
    ``taxels: [n, T]`` raw units (uint8/uint16/float32), ``lost_before: [n] int64``:
    how many frames the stream lost immediately before each frame (0 when contiguous;
    a device reset or reconnect counts as a gap of at least 1), so a consumer can
    split windows at discontinuities.
    """

    seq: npt.NDArray[np.int64]
    t_device: npt.NDArray[np.int64]
    t_host: npt.NDArray[np.float64]
    taxels: npt.NDArray[np.generic]
    lost_before: npt.NDArray[np.int64]

    def __len__(self) -> int:
        return int(self.seq.shape[0])

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield Frame(
                int(self.seq[i]), int(self.t_device[i]), float(self.t_host[i]), self.taxels[i]
            )

    @property
    def has_gap(self) -> bool:
        return bool(self.lost_before.any())

    @classmethod
    def empty(cls, taxels: int, dtype: npt.DTypeLike = np.uint8) -> FrameBatch:
        return cls(
            seq=np.empty(0, np.int64),
            t_device=np.empty(0, np.int64),
            t_host=np.empty(0, np.float64),
            taxels=np.empty((0, taxels), dtype),
            lost_before=np.empty(0, np.int64),
        )

    @classmethod
    def concat(cls, batches: list[FrameBatch]) -> FrameBatch:
        if not batches:
            raise ValueError("concat needs at least one batch")
        return cls(
            seq=np.concatenate([b.seq for b in batches]),
            t_device=np.concatenate([b.t_device for b in batches]),
            t_host=np.concatenate([b.t_host for b in batches]),
            taxels=np.concatenate([b.taxels for b in batches]),
            lost_before=np.concatenate([b.lost_before for b in batches]),
        )


def source_restarts(source: Any) -> int:
    """Device resets and reconnects a frame source has counted so far (``FrameSource.
    restarts``): a new boot of the skin, or maybe another skin, so that a tracked baseline
    no longer holds. 0 for an iterable of batches that counts neither (a replay, a test's
    list). Read once a batch by every consumer that tracks the baseline."""
    n = getattr(source, "restarts", None)
    return n if isinstance(n, int) and not isinstance(n, bool) else 0
