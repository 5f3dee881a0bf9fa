"""The frame every training run shares: what comes before the first epoch and after the last.

Supervised training (:mod:`tactedge.train.supervised`) and pretraining
(:mod:`tactedge.train.pretrain`) differ in their data and their loss; around
:func:`~tactedge.train.loop.train_loop` they do the same things, here once:

* :meth:`RunScaffold.open` refuses to replace what OUT holds without ``--force``
  (a run asked to resume may replace its own cut-short result), starts the
  run's clock and sets torch's CPU threads;
* :meth:`RunScaffold.on` records the device and the precision resolved for it;
* :meth:`RunScaffold.checkpoint` names the run for its epoch checkpoint: the
  caller's terms plus the device type, precision and code version. A run without
  ``--resume`` still gets one, ``OUT/resume.pt``, written only if a signal stops
  it, so that the same command with ``--resume`` goes on from the stop;
* :meth:`RunScaffold.fit` times the loop (a resumed run adds what its earlier
  processes spent) and :meth:`RunScaffold.timing` writes the timing record;
* :meth:`RunScaffold.finish` writes the result and then drops the checkpoint of
  a run that is done (a stale one of an earlier run in OUT too: OUT now holds this
  run), so a rerun does not go on from its epochs.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from tactedge._heap import freed_memory
from tactedge._version import __version__
from tactedge.train.device import resolve_precision
from tactedge.train.loop import LoopResult
from tactedge.train.resume import (
    CHECKPOINT_NAME,
    Resume,
    discard,
    refuse_to_replace,
    resumed_summary,
)

__all__ = ["RunScaffold"]


@dataclass
class RunScaffold:
    """One run's frame: where it goes, its checkpoint, its device and its clocks."""

    out: Path
    resume: Path | None  # the epoch checkpoint kept after every epoch (``--resume``), else None
    t_start: float = field(default_factory=time.perf_counter)
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    precision: str = "fp32"
    fit_seconds: float = 0.0

    @classmethod
    def open(cls, out: Path, what: str, force: bool, resume: Path | None,
             threads: int | None) -> RunScaffold:
        """Refuse to replace the ``what`` (a run, an encoder) OUT holds; start the clock."""
        refuse_to_replace(Path(out), what, force, resume)
        run = cls(Path(out), resume)
        if threads:
            torch.set_num_threads(threads)
        return run

    def on(self, device: torch.device, precision: str) -> None:
        """Train on ``device`` in ``precision`` (auto | fp32 | bf16, resolved for it)."""
        self.device = device
        self.precision = resolve_precision(precision, device)

    @property
    def checkpoint_path(self) -> Path:
        """Where the run's epoch checkpoint goes: ``--resume``'s, else ``OUT/resume.pt``."""
        return Path(self.resume) if self.resume is not None else self.out / CHECKPOINT_NAME

    def checkpoint(self, identity: Mapping[str, Any], at_stop: bool = True) -> Resume | None:
        """The run's epoch checkpoint, named by ``identity`` and the device type, precision
        and code version it trains with: written after every epoch with ``--resume``, else
        only when a signal stops the run (``at_stop``; None: not at all)."""
        if self.resume is None and not at_stop:
            return None
        return Resume(self.checkpoint_path, {**identity, "device": self.device.type,
                                             "precision": self.precision,
                                             "code_version": __version__},
                      every_epoch=self.resume is not None)

    def fit(self, loop: Callable[[], LoopResult]) -> LoopResult:
        """Run ``loop``, timing it; a resumed run's fit time includes its earlier processes."""
        t_fit = time.perf_counter()
        result = loop()
        self.fit_seconds = time.perf_counter() - t_fit + result.prior_seconds
        return result

    def timing(self, result: LoopResult) -> dict[str, Any]:
        """The run's ``timing`` record (after :meth:`fit`)."""
        epochs = max(1, len(result.history))
        return {
            "device": str(self.device),
            "precision": self.precision,
            "threads": torch.get_num_threads(),
            "freed_memory": freed_memory(),  # tactedge._heap: kept (reused) or returned
            "fit_seconds": round(self.fit_seconds, 3),
            "seconds_per_epoch": round(self.fit_seconds / epochs, 3),
            "total_seconds": round(time.perf_counter() - self.t_start, 3),
            "cpu_count": os.cpu_count(),
            "resumed": resumed_summary(result),
        }

    def finish(self, result: LoopResult, write: Callable[[], None]) -> None:
        """``write`` the result; a run that is done (not stopped) drops its checkpoint."""
        write()
        if result.stopped != "interrupted":
            discard(self.checkpoint_path)  # done: a rerun must not go on from its epochs
