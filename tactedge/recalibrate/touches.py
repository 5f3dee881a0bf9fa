"""Interactive capture: one labelled touch at a time from a live skin.

For each label and shot the technician is prompted, the stream is read until
a whole window is in contact (the bundle's contact gate, every frame; the windows
are cut as ``tactedge record`` cuts them, :mod:`tactedge.runtime.cutter`), the
window is checked (:func:`tactedge.recalibrate.shots.problems`) and, when a
check fails, the touch is asked for again. The clock and the prompt are
injectable so that tests drive it with a fake source and no terminal.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.errors import ShotError
from tactedge.frame import FrameBatch, source_restarts
from tactedge.preprocess import Normalizer
from tactedge.recalibrate.shots import Shots, problems
from tactedge.runtime.baseline import make_tracker
from tactedge.runtime.cutter import WindowCutter
from tactedge.runtime.metadata import BundleMetadata

__all__ = ["Capture"]


@dataclass
class Capture:
    """Collect ``shots`` windows per label from ``source`` (an iterable of FrameBatch)."""

    meta: BundleMetadata
    source: Iterable[FrameBatch]
    say: Callable[[str], None]
    ask: Callable[[str], str] | None = None  # None: non-interactive (accept checked touches)
    timeout_s: float = 30.0
    max_tries: int = 5
    clock: Callable[[], float] = time.monotonic

    def __post_init__(self) -> None:
        self._norm = Normalizer.from_dict(self.meta.normalization)
        self._frames: Iterator[FrameBatch] = iter(self.source)
        self.redone = 0
        # A bundle that tracks its baseline is shown its frames as its runtime hands them
        # (every frame read goes through the tracker, the idle ones between touches too),
        # as ``tactedge record --touches`` cuts its shots.
        tracking, gate = self.meta.baseline_tracking, self.meta.contact_gate
        self._tracker = None if tracking is None or gate is None else make_tracker(
            tracking, self.meta.normalization, gate.frame_threshold,
            self.meta.geometry.rate_hz)
        self._restarts = source_restarts(self.source)

    def _tracked(self, taxels: npt.NDArray[Any]) -> npt.NDArray[Any]:
        """One batch through the tracker, started afresh when the skin has restarted since
        the last batch (a new boot, maybe another skin: the old baseline no longer holds),
        as the runtime's stream and ``tactedge record --touches`` do."""
        assert self._tracker is not None
        restarts = source_restarts(self.source)
        if restarts != self._restarts:
            self._restarts = restarts
            self._tracker.reset()
        return self._tracker.push(taxels)

    def _in_contact(self, window: npt.NDArray[Any]) -> bool:
        """Every frame of a raw window in contact (the bundle's gate; no gate: any window)."""
        gate = self.meta.contact_gate
        if gate is None:
            return True
        x = self._norm(window[None])[0]
        return bool((gate.frame_statistic(x[None])[0] > gate.frame_threshold).all())

    def _next_window(self) -> npt.NDArray[Any]:
        """The first window of L frames in contact throughout (no gap inside), searched
        at every frame on the runtime's windowing path; frames before it are dropped."""
        cutter = WindowCutter(self.meta.window.length, 1, self.meta.geometry.taxels,
                              np.float32, accept=self._in_contact)
        start = self.clock()
        while self.clock() - start < self.timeout_s:
            try:
                batch = next(self._frames)
            except StopIteration:
                raise ShotError("the source ended before a touch was recorded") from None
            if not len(batch):
                continue
            frames = batch.taxels if self._tracker is None else self._tracked(batch.taxels)
            if cutter.push(frames, batch.t_device, batch.lost_before):
                return cutter.windows[0]
        raise ShotError(f"no steady contact within {self.timeout_s:g} s")

    def collect(self, labels: list[str], shots: int) -> Shots:
        raws: list[npt.NDArray[Any]] = []
        names: list[str] = []
        dtype = np.uint8 if self.meta.geometry.adc_bits <= 8 else np.uint16
        total = len(labels) * shots
        for label in labels:
            prev: npt.NDArray[Any] | None = None
            for k in range(shots):
                for _attempt in range(self.max_tries):
                    where = f"[{len(raws) + 1}/{total}] {label}: touch {k + 1} of {shots}"
                    if self.ask is not None:
                        self.ask(f"{where} — press Enter, then touch and slide")
                    else:
                        self.say(where)
                    w = self._next_window()
                    raw = np.clip(np.rint(w), 0, self.meta.geometry.adc_max).astype(dtype) \
                        if np.isfinite(w).all() else w
                    x = self._norm(raw[None])[0]
                    bad = problems(raw, x, self.meta.contact_gate, self.meta.geometry.adc_max,
                                   prev)
                    if not bad and self.ask is not None:
                        answer = self.ask("  ok — Enter to keep it, r to redo: ").strip().lower()
                        if answer.startswith("r"):
                            bad = ["redo asked for"]
                    if not bad:
                        raws.append(raw)
                        names.append(label)
                        prev = raw
                        break
                    self.redone += 1
                    self.say(f"  redo: {'; '.join(bad)}")
                else:
                    raise ShotError(f"{label}: no usable touch after {self.max_tries} tries")
        return Shots(np.stack(raws), tuple(names), source="interactive capture")


