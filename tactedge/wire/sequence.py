"""One stream's position: boot id, the next sequence number, lost ranges, device time.

PROTOCOL.md §9.2 (sequence numbers, resets, late and duplicate frames) and §9.3
(unwrapping the 32-bit device clock) as one piece of state that the per-report and
the vectorized decoding paths advance alike.
"""

from __future__ import annotations

from collections import deque

from tactedge.wire.counters import DecoderCounters
from tactedge.wire.layouts import Flag

__all__ = ["SequenceTracker"]

U32 = 1 << 32
MASK = U32 - 1
HALF = 1 << 31
_BOOT = int(Flag.BOOT)  # a plain int: IntFlag arithmetic costs microseconds per report


class SequenceTracker:
    """Where the stream stands. ``window``: a sequence number this far behind the expected
    one is a late or duplicate frame; further behind, a restart (device reset)."""

    __slots__ = ("boot", "next", "s_ref", "t_ref", "pending_gap", "holes", "boot_start",
                 "window")

    def __init__(self, window: int) -> None:
        self.window = window
        self.boot: int | None = None
        self.next = 0  # expected next sequence number, unwrapped (64-bit)
        self.s_ref: int | None = None  # seq of the last delivered report's first frame ...
        self.t_ref = 0  # ... and its unwrapped device time in µs (s_ref None: none yet)
        self.pending_gap = False
        self.holes: deque[tuple[int, int]] = deque()  # recent [start, end) seq ranges lost
        # (seq, CRC) of the BOOT report that started the stream: its duplicate is no reboot
        self.boot_start: tuple[int, int] | None = None

    def new_stream(self) -> None:
        """The layout changed: a new stream, nothing counted lost, a discontinuity marked."""
        self.boot = None
        self.pending_gap = True

    def advance(self, seq32: int, n: int, boot: int, flags: int, crc: int,
                c: DecoderCounters) -> tuple[int, int]:
        """Take a report of ``n`` frames; returns (index of first new frame, lost_before it)."""
        if self.boot is None:
            restart = True
        else:
            delta = ((seq32 - self.next + HALF) % U32) - HALF
            restart = (
                boot != self.boot
                or delta < -self.window
                # §9.2: BOOT behind the stream is a reboot, unless it is the very report
                # that started this stream sent again (a duplicate, dropped as such)
                or (bool(flags & _BOOT) and delta < 0 and self.boot_start != (seq32, crc))
            )
        if restart:
            return self._restart(seq32, n, boot, flags, crc, c)
        s = self.next + delta
        first = 0
        if delta < 0:  # some or all frames are old: duplicates or late arrivals
            first = min(n, -delta)
            for k in range(first):
                if self._in_hole(s + k):
                    c.late += 1
                else:
                    c.duplicates += 1
            s += first
            if first == n:
                return n, 0
            delta = 0
        lost = delta
        if delta > 0:
            c.lost += delta
            self.holes.append((self.next, s))
            while self.holes and self.holes[0][1] < s - self.window:
                self.holes.popleft()
        if self.pending_gap:
            lost = max(lost, 1)
            self.pending_gap = False
        if lost:
            c.gaps += 1
        self.next = s + (n - first)
        return first, lost

    def _restart(self, seq32: int, n: int, boot: int, flags: int, crc: int,
                 c: DecoderCounters) -> tuple[int, int]:
        self.boot_start = (seq32, crc) if flags & _BOOT else None
        # §9: a reset starts a new stream; lost counts gaps within one boot only, so
        # nothing before the new stream's first report is lost (a discontinuity of 1)
        lost = 1 if self.boot is not None or self.pending_gap else 0
        if self.boot is not None:
            c.resets += 1
        self.boot = boot
        self.next = seq32 + n
        self.s_ref = None
        self.holes.clear()
        self.pending_gap = False
        if lost:
            c.gaps += 1
        return 0, lost

    def _in_hole(self, s: int) -> bool:
        return any(a <= s < b for a, b in self.holes)

    def device_time(self, s: int, t32: int, period: int) -> int:
        """The unwrapped device time of the report whose first frame is ``s``; it becomes
        the reference for the next.

        §9.3, inline (the per-report path): the first report of a stream is taken as sent;
        later ones get the value = t32 (mod 2^32) nearest to the time predicted from the
        last delivered report, t_ref + (s - s_ref) * period_us, so a gap of any length
        within a boot unwraps exactly while period_us is right to 1/2 µs."""
        if self.s_ref is None:
            t0 = t32
        else:
            pred = self.t_ref + (s - self.s_ref) * period
            t0 = pred + ((t32 - pred + HALF) & MASK) - HALF
        self.t_ref = t0
        self.s_ref = s
        return t0
