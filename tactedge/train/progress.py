"""A plain progress line on stderr (no dependency): redrawn in place on a terminal,
one line per epoch in a log file or CI."""

from __future__ import annotations

import sys
import time
from typing import TextIO

__all__ = ["Progress"]


class Progress:
    def __init__(self, total: int, what: str = "epoch", enabled: bool = True,
                 stream: TextIO | None = None, first: int = 1) -> None:
        self.total = total
        self.first = first  # the first epoch this process runs (a resumed run starts later)
        self.what = what
        self.enabled = enabled
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._t0 = time.perf_counter()
        self._last_draw = 0.0

    def step(self, epoch: int, done: int, of: int, note: str = "") -> None:
        """Within an epoch: ``done`` of ``of`` batches (drawn on a terminal only, ≤ 10 Hz)."""
        if not (self.enabled and self.tty):
            return
        now = time.perf_counter()
        if now - self._last_draw < 0.1 and done < of:
            return
        self._last_draw = now
        width = 24
        fill = int(width * done / max(1, of))
        bar = "#" * fill + "." * (width - fill)
        self.stream.write(f"\r{self.what} {epoch}/{self.total} [{bar}] {done}/{of} {note}   ")
        self.stream.flush()

    def end_epoch(self, epoch: int, summary: str) -> None:
        if not self.enabled:
            return
        elapsed = time.perf_counter() - self._t0
        eta = elapsed / max(1, epoch - self.first + 1) * (self.total - epoch)
        prefix = "\r" if self.tty else ""
        self.stream.write(
            f"{prefix}{self.what} {epoch}/{self.total} {summary} "
            f"[{elapsed:.0f}s, eta {eta:.0f}s]" + " " * 10 + "\n"
        )
        self.stream.flush()
