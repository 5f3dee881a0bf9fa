"""SIGTERM as a clean stop: what systemd, ``timeout`` and container runtimes send.

While a command runs, SIGTERM raises :class:`Terminated`, a ``KeyboardInterrupt``,
so every place that already stops cleanly on Ctrl-C (``record`` keeps and writes
what it recorded, atomic writers remove their temporary files) does the same on
SIGTERM. The exit status is the shell's convention, 128 + the signal number:
130 for SIGINT, 143 for SIGTERM.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType

__all__ = ["Terminated", "interrupt_status", "raise_stop", "sigterm_interrupts", "stops_deferred"]

# The stop signals received inside ``sigterm_interrupts``: a loop that catches the
# interrupt to keep its work (training keeps its best epoch) can still end the command
# with the status of the signal that stopped it (``raise_stop``).
_received: list[int] = []


class Terminated(KeyboardInterrupt):
    """The process was asked to stop by a signal other than SIGINT."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"stopped by {signal.Signals(signum).name}")
        self.signum = signum


def interrupt_status(exc: BaseException) -> int:
    """The exit status for a stop by ``exc``: 128 + its signal (130 for a plain Ctrl-C)."""
    return 128 + int(getattr(exc, "signum", signal.SIGINT))


def raise_stop() -> None:
    """Raise again the stop a caller caught: :class:`Terminated` after a SIGTERM, else a
    plain ``KeyboardInterrupt`` (Ctrl-C), so the command exits 143 or 130."""
    if _received:
        raise Terminated(_received[-1])
    raise KeyboardInterrupt


def _raise_terminated(signum: int, frame: FrameType | None) -> None:
    _received.append(signum)
    raise Terminated(signum)


@contextmanager
def sigterm_interrupts() -> Iterator[None]:
    """Within the block, SIGTERM raises :class:`Terminated` in the main thread.

    A SIGTERM that the parent set to be ignored stays ignored; outside the main
    thread (where Python cannot install handlers) nothing changes.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.getsignal(signal.SIGTERM)
    if previous is not signal.SIG_DFL:
        yield
        return
    del _received[:]
    signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


_STOPS = (signal.SIGINT, signal.SIGTERM)


@contextmanager
def stops_deferred() -> Iterator[None]:
    """Within the block, a SIGINT or SIGTERM waits until the block has ended, then acts as
    it would have: for two steps that must happen both or neither (a line printed and
    counted), whatever moment the signal comes. Outside the main thread nothing changes.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    previous = {s: signal.signal(s, lambda signum, frame: pending.append(signum))
                for s in _STOPS}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        for signum in pending[:1]:
            handler = previous[signal.Signals(signum)]
            if callable(handler):
                handler(signum, None)
            elif handler == signal.SIG_DFL:
                signal.raise_signal(signum)

