"""The numpy twin's :class:`Windower` and the window arithmetic both backends share."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tactedge.errors import ConfigError
from tactedge.preprocess.gate import check_frame_threshold, frames_above
from tactedge.preprocess.inputs import F32, I64, as_frames, positive_int
from tactedge.preprocess.normalization import Normalizer

__all__ = ["MAX_WINDOW_VALUES", "Windower", "Windows", "windows_in_push"]

MAX_WINDOW_VALUES = 2**31


@dataclass(frozen=True, eq=False)
class Windows:
    """Complete windows from one ``push``, oldest first.

    data: float32 [m, L, T], C-contiguous, numpy-owned. end: int64 [m]; window i
    covers pushed frames ``end[i]-L .. end[i]-1``. spans_gap: bool [m], True where a
    window holds frames from both sides of a ``mark_gap()`` (callers usually drop it).
    frames_above: int64 [m] when the windower has a ``frame_threshold`` (else None):
    per window, the frames whose :func:`frame_means` exceed it, the contact gate's
    count (:meth:`~tactedge.runtime.contact.ContactGate.in_contact_counts`).
    """

    data: F32
    end: I64
    spans_gap: NDArray[np.bool_]
    frames_above: I64 | None = None

    def __len__(self) -> int:
        return int(self.end.shape[0])


def windows_in_push(count: int, n: int, length: int, stride: int) -> int:
    """How many windows a push of ``n`` frames completes after ``count`` frames."""
    e0 = _first_end(count, length, stride)
    return 0 if e0 > count + n else (count + n - e0) // stride + 1


class Windower:
    """Sliding windows of ``length`` frames every ``stride`` frames over ``taxels`` taxels.

    ``push(frames [n, T])`` returns every window the frames complete as
    :class:`Windows`. With ``normalizer=``, windows come out normalized (the C
    backend fuses emit and normalize in one pass). With ``frame_threshold`` set (at
    construction or later), each push also counts per window the frames whose mean
    over taxels of the emitted values exceeds it (``Windows.frames_above``): the
    contact gate's statistic, fused into the same pass in the C backend. With
    ``tracker=`` (a :class:`~tactedge.preprocess.BaselineTracker`), every frame
    enters the ring minus its drift: windows are of the tracked frames (the C
    backend fuses the tracker into the ring write). With ``reuse=True`` a push may hand
    back the windower's own buffers, which the next push overwrites: for a caller that is
    done with each push's windows before the next (the live stream), so that the
    per-window path allocates no buffer (the C backend reuses; this twin allocates).
    """

    def __init__(
        self,
        length: int,
        stride: int,
        taxels: int,
        normalizer: Normalizer | None = None,
        *,
        frame_threshold: float | None = None,
        tracker: Any = None,
        reuse: bool = False,
    ) -> None:
        self.length = positive_int("window length", length)
        self.stride = positive_int("window stride", stride)
        self.taxels = positive_int("taxels", taxels)
        if self.length * self.taxels > MAX_WINDOW_VALUES:
            raise ConfigError(
                f"a {self.length}×{self.taxels} window exceeds {MAX_WINDOW_VALUES} values "
                "(8 GiB of float32); no skin needs that"
            )
        if normalizer is not None:
            if not isinstance(normalizer, Normalizer):
                raise ConfigError(f"normalizer must be a Normalizer, got {type(normalizer)}")
            if normalizer.taxels != self.taxels:
                raise ConfigError(
                    f"normalizer has {normalizer.taxels} taxels, the windower {self.taxels}"
                )
        self.normalizer = normalizer
        self.frame_threshold = frame_threshold
        if tracker is not None and getattr(tracker, "taxels", None) != self.taxels:
            raise ConfigError(f"tracker must be a BaselineTracker of {self.taxels} taxels")
        # Frames go through the tracker before the ring (tactedge.preprocess.baseline_reference).
        self.tracker = tracker
        self.reuse = bool(reuse)
        self._bufs: tuple[F32, I64, NDArray[np.bool_], I64] | None = None
        self._count = 0
        self._last_gap = 0
        self._hist: F32 = np.empty((0, self.taxels), dtype=np.float32)

    @property
    def frame_threshold(self) -> float | None:
        """Count, per window, the frames whose taxel mean exceeds this (None: do not)."""
        return self._frame_threshold

    @frame_threshold.setter
    def frame_threshold(self, value: float | None) -> None:
        self._frame_threshold = check_frame_threshold(value)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(length={self.length}, stride={self.stride}, "
            f"taxels={self.taxels}, frames_pushed={self.frames_pushed})"
        )

    @property
    def frames_pushed(self) -> int:
        return self._count

    def windows_for(self, n: int) -> int:
        """How many windows pushing ``n`` more frames would complete."""
        return windows_in_push(self.frames_pushed, n, self.length, self.stride)

    def _frames(self, frames: object) -> NDArray[Any]:
        return as_frames(frames, self.taxels)

    def _empty(self, m: int) -> Windows:
        return Windows(
            np.empty((m, self.length, self.taxels), dtype=np.float32),
            np.empty(m, dtype=np.int64),
            np.empty(m, dtype=np.bool_),
        )

    def mark_gap(self) -> None:
        """The next pushed frame does not follow the last one (frames were lost)."""
        if self._count > 0:
            self._last_gap = self._count

    def reset(self) -> None:
        """Forget every frame: the next push starts a fresh stream at frame 0."""
        self._count = 0
        self._last_gap = 0
        self._hist = np.empty((0, self.taxels), dtype=np.float32)

    def push(self, frames: object) -> Windows:
        x = self._frames(frames)
        if self.tracker is not None:
            x = self.tracker.push(x)
        n, L = x.shape[0], self.length
        m = self.windows_for(n)
        res = self._empty(m)
        buf = np.concatenate([self._hist, x.astype(np.float32)])
        if m:
            base = self._count - self._hist.shape[0]  # stream index of buf[0]
            ends = _first_end(self._count, L, self.stride) + self.stride * np.arange(
                m, dtype=np.int64
            )
            starts = ends - L - base
            view = np.lib.stride_tricks.sliding_window_view(buf, L, axis=0)  # [.., T, L]
            sel = view[starts[0] : starts[-1] + 1 : self.stride].transpose(0, 2, 1)
            np.copyto(res.data, sel)
            res.end[:] = ends
            res.spans_gap[:] = self._last_gap > ends - L
            if self.normalizer is not None:
                self.normalizer(res.data, out=res.data)
        if self._frame_threshold is not None:
            res = Windows(res.data, res.end, res.spans_gap,
                          frames_above(res.data, self._frame_threshold))
        keep = min(L - 1, buf.shape[0])
        self._hist = buf[buf.shape[0] - keep :].copy()
        self._count += n
        return res


def _first_end(count: int, length: int, stride: int) -> int:
    """The end of the first window that frame ``count`` (0-based) can complete."""
    first = count + 1
    return length if first <= length else length + -(-(first - length) // stride) * stride
