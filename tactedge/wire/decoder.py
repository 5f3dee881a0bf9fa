"""Wire protocol version 1: the streaming decoder, and the layouts re-exported from ``layouts``.

``firmware_protocol/PROTOCOL.md`` is the normative text. :class:`Decoder` turns
HID reports (one per read) or a bulk byte stream into :class:`FrameBatch` es. It
never raises on bad bytes: it verifies every CRC, resynchronises on garbage,
sorts every anomaly into a counter, and marks discontinuities in
``FrameBatch.lost_before`` so the runtime can split its windows there.

Its parts: :mod:`~tactedge.wire.sequence` (where the stream stands: boot, sequence,
device time), :mod:`~tactedge.wire.vectorized` (the common case in numpy),
:mod:`~tactedge.wire.reports` (one call's reports into one batch),
:mod:`~tactedge.wire.counters`.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence

from tactedge.errors import ConfigError
from tactedge.frame import FrameBatch
from tactedge.wire.counters import DecoderCounters
from tactedge.wire.layouts import (
    BULK_PREFIX,
    CRC,
    HEADER,
    HID_REPORT_BYTES,
    MAX_REPORT_BYTES,
    OVERHEAD,
    PROTOCOL_VERSION,
    REPORT_COMMAND,
    REPORT_FRAMES,
    REPORT_INFO,
    REPORT_INFO_BYTES,
    REPORT_STATUS,
    REPORT_STATUS_BYTES,
    SYNC,
    TEST_PID,
    TEST_VID,
    Command,
    DeviceInfo,
    Flag,
    SampleFormat,
    Status,
    decode_status,
    encode_command,
    encode_report,
    encode_status,
    frame_bulk,
    frames_per_report,
    pack_samples,
    payload_size,
    report_size,
    unpack_samples,
)
from tactedge.wire.reports import Accumulator
from tactedge.wire.sequence import SequenceTracker
from tactedge.wire.vectorized import FAST_MIN, decode_run

__all__ = [
    "HID_REPORT_BYTES", "MAX_REPORT_BYTES", "PROTOCOL_VERSION", "REPORT_COMMAND", "REPORT_FRAMES",
    "REPORT_INFO", "REPORT_INFO_BYTES", "REPORT_STATUS",
    "RELEARN_AFTER", "REPORT_STATUS_BYTES", "SYNC", "TEST_PID", "TEST_VID",
    "Command", "Decoder", "DecoderCounters", "DeviceInfo", "Flag", "SampleFormat", "Status",
    "decode_status", "encode_command", "encode_report", "encode_status", "frame_bulk",
    "frames_per_report", "pack_samples", "payload_size", "report_size", "unpack_samples",
]

_PREFIX = BULK_PREFIX.size
_FORMATS = tuple(SampleFormat)
# plain ints: IntFlag arithmetic costs microseconds per report in the hot path
_OVERRUN, _SATURATED = int(Flag.OVERRUN), int(Flag.SATURATED)
RELEARN_AFTER = 8  # consecutive valid reports of one other layout that re-teach an unpinned decoder


class Decoder:
    """Streaming decoder of one device's frames.

    ``taxels`` and ``fmt`` pin the stream's layout (from DEVICE_INFO:
    :meth:`for_device`); a pinned decoder drops every report of another layout.
    Left ``None`` they are taken from the first valid report, and re-learnt
    after :data:`RELEARN_AFTER` consecutive valid reports of one other layout
    (counted in ``relearns``; a stray report costs one report, not the stream).
    ``reorder_window``: a sequence number this far behind the expected one is a
    late or duplicate frame; further behind, a restart (device reset).
    """

    def __init__(
        self,
        taxels: int | None = None,
        fmt: SampleFormat | None = None,
        *,
        reorder_window: int = 1024,
    ) -> None:
        if taxels is not None and not 1 <= taxels <= 65535:
            raise ConfigError(f"taxels must be within 1..65535, got {taxels}")
        self.counters = DecoderCounters()
        self._taxels = taxels
        self._fmt = fmt
        self._pinned = taxels is not None or fmt is not None
        self._other: tuple[int, SampleFormat] | None = None  # a layout seen in a row ...
        self._streak = 0  # ... this many times ...
        self._streak_mark = 0  # ... while counters.reports (the stream's layout) stood here
        self._buf = bytearray()
        self._quiet = 0  # bulk: rejections starting before this offset of _buf are not counted
        self._seq = SequenceTracker(reorder_window)

    @classmethod
    def for_device(cls, info: DeviceInfo, *, reorder_window: int = 1024) -> Decoder:
        """A decoder pinned to the layout a skin's DEVICE_INFO announces."""
        return cls(info.geometry.taxels, info.sample_format, reorder_window=reorder_window)

    @property
    def taxels(self) -> int | None:
        return self._taxels

    @property
    def sample_format(self) -> SampleFormat | None:
        return self._fmt

    @property
    def buffered_bytes(self) -> int:
        """Bulk bytes kept for the next feed (the start of a frame not yet complete)."""
        return len(self._buf)

    def mark_gap(self) -> None:
        """The next delivered frame does not follow the last one (reconnect, host overflow).

        Buffered bulk bytes are discarded: a frame cannot straddle a reconnect."""
        self._seq.pending_gap = True
        self.counters.garbage_bytes += len(self._buf)
        self._buf.clear()
        self._quiet = 0

    # -- input --------------------------------------------------------------------------

    def feed_reports(
        self, reports: Sequence[bytes | bytearray | memoryview], t_host: float
    ) -> FrameBatch:
        """Decode HID input reports (report ID first, zero padding after the CRC allowed)."""
        if len(reports) >= FAST_MIN:
            fast = decode_run(reports, t_host, self._taxels, self._fmt, self._seq, self.counters)
            if fast is not None:
                return fast
        acc = Accumulator()
        for r in reports:
            self._report(memoryview(r), t_host, acc, padded=True)
        return self._emit(acc)

    def feed_stream(self, data: bytes | bytearray | memoryview, t_host: float) -> FrameBatch:
        """Decode bulk-endpoint bytes: any chunking, garbage between frames, partial frames."""
        buf = self._buf
        buf += data
        fast = self._fast_stream(buf, t_host)
        acc = Accumulator()
        # frames of this call already taken by the vectorized path: the call's batch holds
        # them, so a relearn waits for the next call (PROTOCOL.md §9.6)
        acc.held = fast is not None and len(fast) > 0
        c = self.counters
        pos = 0
        end = len(buf)
        # §7: a sync whose check word fails or whose length no report has is a false sync
        # (its byte is garbage, nothing else); a frame start with an impossible header is
        # malformed, one whose CRC fails a crc_error, each counted only outside the span of
        # the last counted rejection (so corrupt counts are one per corrupt frame, bounded)
        while True:
            i = buf.find(SYNC, pos)
            if i < 0:
                keep = end - 1 if end > pos and buf[end - 1] == SYNC[0] else end
                c.garbage_bytes += keep - pos
                pos = keep
                break
            c.garbage_bytes += i - pos
            pos = i
            if end - i < _PREFIX + HEADER.size:
                break  # wait for the header
            _, n, check = BULK_PREFIX.unpack_from(buf, i)
            if n ^ 0xFFFF != check or not OVERHEAD <= n <= MAX_REPORT_BYTES:
                c.garbage_bytes += 1  # a false sync
                pos = i + 1
                continue
            if self._expected_size(buf, i + _PREFIX) != n:
                if i >= self._quiet:
                    c.malformed += 1
                    self._quiet = i + _PREFIX + n
                c.garbage_bytes += 1
                pos = i + 1
                continue
            if end - i < _PREFIX + n:
                break  # wait for the rest of this frame
            counted = i >= self._quiet
            if self._report(memoryview(buf)[i + _PREFIX : i + _PREFIX + n], t_host, acc, False,
                            counted, n):
                pos = i + _PREFIX + n  # a CRC-valid frame is consumed whole, even if dropped
                self._quiet = 0
            else:
                if counted:
                    self._quiet = i + _PREFIX + n
                c.garbage_bytes += 1
                pos = i + 1
        del buf[:pos]
        self._quiet = max(0, self._quiet - pos)
        rest = self._emit(acc)
        if fast is None or not len(rest):
            return rest if fast is None else fast
        return FrameBatch.concat([fast, rest])

    def _fast_stream(self, buf: bytearray, t_host: float) -> FrameBatch | None:
        """Clean bulk streams: take the run of back-to-back frames at the start of ``buf``
        through the vectorized path and remove it; anything irregular is left for the careful
        loop (which also handles a rejected run from scratch)."""
        pos, end, slices = 0, len(buf), []
        while end - pos >= _PREFIX + HEADER.size and buf[pos : pos + 2] == SYNC:
            _, n, check = BULK_PREFIX.unpack_from(buf, pos)
            if n ^ 0xFFFF != check or end - pos < _PREFIX + n:
                break
            slices.append(bytes(buf[pos + _PREFIX : pos + _PREFIX + n]))
            pos += _PREFIX + n
        if len(slices) < FAST_MIN:
            return None
        batch = decode_run(slices, t_host, self._taxels, self._fmt, self._seq, self.counters,
                           exact=True)
        if batch is not None:
            del buf[:pos]
            self._quiet = 0
        return batch

    # -- one report ---------------------------------------------------------------------

    @staticmethod
    def _expected_size(buf: bytes | bytearray | memoryview, at: int) -> int | None:
        rid, ver, _fl, fmt, n, _rs, t, boot, period = HEADER.unpack_from(buf, at)[:9]
        if (rid != REPORT_FRAMES or ver != PROTOCOL_VERSION or fmt > 2 or n == 0 or t == 0
                or boot == 0 or period == 0):
            return None
        size = OVERHEAD + payload_size(_FORMATS[fmt], n * t)
        return size if size <= MAX_REPORT_BYTES else None

    def _report(self, r: memoryview, t_host: float, acc: Accumulator, padded: bool,
                count: bool = True, size: int | None = None) -> bool:
        """One report; ``True`` when its CRC holds (a bulk frame then is consumed whole).
        ``count``: a rejection counts as malformed / crc_error (bulk: outside a quiet span).
        ``size``: the caller has checked the header already and this is the size it implies."""
        c = self.counters
        if size is None:
            size = self._expected_size(r, 0) if len(r) >= OVERHEAD else None
            if size is None or size > len(r) or (not padded and size != len(r)):
                c.malformed += count
                return False
        (crc,) = CRC.unpack_from(r, size - CRC.size)
        if zlib.crc32(r[: size - CRC.size]) != crc:
            c.crc_errors += count
            return False
        _, _, flags, fmt_i, n, _, t, boot, period, seq32, t32 = HEADER.unpack_from(r)
        fmt = _FORMATS[fmt_i]
        if t != self._taxels or fmt is not self._fmt:
            if not self._relayout(t, fmt, not acc.rows and not acc.held):
                c.wrong_layout += 1
                return True
        c.reports += 1
        seq = self._seq
        first, lost_before = seq.advance(seq32, n, boot, flags, crc, c)
        if first >= n:
            return True  # nothing new in this report
        if flags & _OVERRUN:
            c.overruns += 1
        if flags & _SATURATED:
            c.saturated += 1
        s = seq.next - n  # this report's first frame, unwrapped
        t0 = seq.device_time(s, t32, period)
        acc.add(r[HEADER.size : size - CRC.size], fmt, n, t, first, s + first, t0, period,
                lost_before, t_host)
        return True

    def _relayout(self, t: int, fmt: SampleFormat, call_empty: bool) -> bool:
        """A valid report of a layout other than the stream's: learn it (first report, or
        RELEARN_AFTER in a row on an unpinned decoder) or say no (it is dropped). A call's
        batch holds one layout, so a relearn due in a call that already holds frames waits
        for the first report of that layout in a later call."""
        if self._taxels is None or self._fmt is None:
            self._taxels = t if self._taxels is None else self._taxels
            self._fmt = fmt if self._fmt is None else self._fmt
            if t == self._taxels and fmt is self._fmt:
                return True
        if self._pinned:
            return False
        if self._other != (t, fmt) or self._streak_mark != self.counters.reports:
            # a new run: another layout, or a report of the stream's layout came between
            self._other, self._streak, self._streak_mark = (t, fmt), 0, self.counters.reports
        self._streak += 1
        if self._streak < RELEARN_AFTER or not call_empty:
            return False
        self._taxels, self._fmt = t, fmt
        self._other = None
        self.counters.relearns += 1
        self._seq.new_stream()
        return True

    def _emit(self, acc: Accumulator) -> FrameBatch:
        taxels = self._taxels or 1
        fmt = self._fmt or SampleFormat.U8
        if not acc.rows:
            return FrameBatch.empty(taxels, fmt.dtype)
        batch = acc.build(fmt, taxels)
        self.counters.frames += len(batch)
        return batch


