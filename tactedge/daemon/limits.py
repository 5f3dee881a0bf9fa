"""What one client can make the daemon do besides answering it: bounded.

A client may send any number of requests; each gets its reply. What a request makes
the daemon write to its log is not the client's to spend: a client looping over
refused reload names once made 543 warning lines in 5 s. :class:`LogBudget` gives each
client a burst of lines, then one per interval, and says how many it held back.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Hashable

__all__ = ["LogBudget"]


class LogBudget:
    """A token bucket per key: ``burst`` lines at once, refilled one per ``interval`` s.

    :meth:`take` answers whether a line may be written now, and how many lines of that
    key were held back since the last one written (to say so in it)."""

    def __init__(self, burst: int = 5, interval: float = 10.0, keys: int = 1024,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if burst < 1 or not interval > 0:
            raise ValueError(f"burst must be >= 1 and interval > 0, got {burst}, {interval}")
        self.burst = burst
        self.interval = interval
        self._keys = keys
        self._clock = clock
        self._state: dict[Hashable, list[float]] = {}  # key -> [tokens, at, held back]

    def take(self, key: Hashable) -> tuple[bool, int]:
        now = self._clock()
        st = self._state.get(key)
        if st is None:
            if len(self._state) >= self._keys:  # bounded: the stalest key goes
                del self._state[min(self._state, key=lambda k: self._state[k][1])]
            st = self._state[key] = [float(self.burst), now, 0.0]
        st[0] = min(float(self.burst), st[0] + (now - st[1]) / self.interval)
        st[1] = now
        if st[0] < 1.0:
            st[2] += 1
            return False, 0
        st[0] -= 1.0
        held, st[2] = int(st[2]), 0.0
        return True, held

    def forget(self, key: Hashable) -> None:
        self._state.pop(key, None)
