"""Raw windows cut from a stream of frames, on the runtime's own windowing path.

Every consumer of a live stream cuts it the same way: a batch is split into runs
with no gap inside (:func:`gap_runs`, from ``FrameBatch.lost_before``), and each run
goes into a :class:`~tactedge.preprocess.Windower`. :class:`PredictionStream` marks
the gap and drops the windows that span it; :class:`WindowCutter`, for recording
(``tactedge record``) and for collecting labelled touches (``tactedge recalibrate
--source``), starts the window grid afresh after it, so the first window after a gap
begins at its first frame.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.preprocess import Windower
from tactedge.preprocess.windowing import Windows

__all__ = ["WindowCutter", "gap_runs"]


def gap_runs(lost_before: npt.NDArray[np.int64]) -> list[tuple[int, int]]:
    """``[a, b)`` runs of a batch with no gap inside, in order; a run whose first frame
    has ``lost_before[a] > 0`` comes after a gap."""
    n = len(lost_before)
    if n == 0:
        return []
    cuts = np.flatnonzero(lost_before > 0)
    starts = [0, *[int(c) for c in cuts if c > 0], n]
    return list(zip(starts[:-1], starts[1:], strict=True))


class WindowCutter:
    """Windows of ``length`` raw frames every ``stride`` frames, restarting at every gap.

    Kept windows are in ``windows`` (in the frames' own dtype) with the device time of
    their first frame in ``t_start``. With ``accept``, only windows it accepts are kept
    and the next one starts where the kept one ends (touches never overlap); the others
    are counted in ``rejected``. A gap that cuts off frames a window had begun to
    gather counts in ``dropped_partial``.
    """

    def __init__(self, length: int, stride: int, taxels: int, dtype: Any,
                 accept: Callable[[npt.NDArray[Any]], bool] | None = None) -> None:
        self.length, self.stride = length, stride
        self.accept = accept
        self.dtype = np.dtype(dtype)
        self.windows: list[npt.NDArray[Any]] = []
        self.t_start: list[int] = []
        self.rejected = 0
        self.dropped_partial = 0
        self.frames = 0
        self._windower = Windower(length, stride, taxels)
        self._t = np.empty(0, np.int64)  # device times of the frames a window may still use
        self._t0 = 0  # ... _t[0] is this frame of the run (counted from its start)
        self._emitted = 0  # windows the run has completed, kept or not

    def push(self, taxels: npt.NDArray[Any], t_device: npt.NDArray[np.int64],
             lost_before: npt.NDArray[np.int64]) -> int:
        """Cut one batch's frames; returns how many windows were kept from them."""
        kept = len(self.windows)
        self.frames += len(taxels)
        for a, b in gap_runs(lost_before):
            if lost_before[a] > 0:
                self.restart()
            self._feed(taxels[a:b], t_device[a:b])
        return len(self.windows) - kept

    def restart(self) -> None:
        """A gap: the frames gathered since the last window can never complete one."""
        if self._windower.frames_pushed > self._emitted * self.stride:
            self.dropped_partial += 1
        self._new_run()

    def _new_run(self) -> None:
        self._windower.reset()
        self._t = self._t[:0]
        self._t0 = 0
        self._emitted = 0

    def _feed(self, x: npt.NDArray[Any], t: npt.NDArray[np.int64]) -> None:
        while len(x):
            base = self._windower.frames_pushed
            self._t = np.concatenate([self._t, t])
            resume = self._take(self._windower.push(x))
            if resume is None:
                keep = min(len(self._t), self.length - 1)
                self._t0 += len(self._t) - keep
                self._t = self._t[len(self._t) - keep:]
                return
            # a kept touch: the search starts again where it ends
            x, t = x[resume - base:], t[resume - base:]
            self._new_run()

    def _take(self, out: Windows) -> int | None:
        """Keep the windows of one push; with ``accept``, stop at the first kept one and
        return where it ends (a frame count of this run)."""
        ends: list[int] = out.end.tolist()
        for i, end in enumerate(ends):
            self._emitted += 1
            window = out.data[i].astype(self.dtype)  # raw units: exact in float32
            if self.accept is not None and not self.accept(window):
                self.rejected += 1
                continue
            self.windows.append(window)
            self.t_start.append(int(self._t[end - self.length - self._t0]))
            if self.accept is not None:
                return end
        return None
