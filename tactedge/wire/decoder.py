"""Wire protocol version 1: the streaming decoder, and the layouts re-exported from ``_wire``.

``firmware_protocol/PROTOCOL.md`` is the normative text. :class:`Decoder` turns
HID reports (one per read) or a bulk byte stream into :class:`FrameBatch` es. It
never raises on bad bytes: it verifies every CRC, resynchronises on garbage,
sorts every anomaly into a counter, and marks discontinuities in
``FrameBatch.lost_before`` so the runtime can split its windows there.
"""

from __future__ import annotations

import zlib
from collections import deque
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
import numpy.typing as npt

from tactedge.errors import ConfigError
from tactedge.frame import FrameBatch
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

__all__ = [
    "HID_REPORT_BYTES", "MAX_REPORT_BYTES", "PROTOCOL_VERSION", "REPORT_COMMAND", "REPORT_FRAMES",
    "REPORT_INFO", "REPORT_INFO_BYTES", "REPORT_STATUS",
    "RELEARN_AFTER", "REPORT_STATUS_BYTES", "SYNC", "TEST_PID", "TEST_VID",
    "Command", "Decoder", "DecoderCounters", "DeviceInfo", "Flag", "SampleFormat", "Status",
    "decode_status", "encode_command", "encode_report", "encode_status", "frame_bulk",
    "frames_per_report", "pack_samples", "payload_size", "report_size", "unpack_samples",
]

_U32 = 1 << 32
_MASK = _U32 - 1
_HALF = 1 << 31
_PREFIX = BULK_PREFIX.size
_FORMATS = tuple(SampleFormat)
# plain ints: IntFlag arithmetic costs microseconds per report in the hot path
_OVERRUN, _SATURATED, _BOOT = int(Flag.OVERRUN), int(Flag.SATURATED), int(Flag.BOOT)
_FAST_MIN = 4  # reports per call from which the vectorized path pays
RELEARN_AFTER = 8  # consecutive valid reports of one other layout that re-teach an unpinned decoder


@dataclass
class DecoderCounters:
    """What the decoder saw (PROTOCOL.md §9 defines each). Corrupt input is
    ``crc_errors + malformed``; on a bulk stream each of those is one frame start (§7)."""

    reports: int = 0  # CRC-valid reports of the stream's layout, delivered or not
    frames: int = 0  # frames delivered
    crc_errors: int = 0  # reports (bulk: frame starts) with a plausible header whose CRC failed
    malformed: int = 0  # impossible header: id/version/format/count/taxels/boot id/period/length
    wrong_layout: int = 0  # CRC-valid reports whose taxel count or format is not the stream's
    relearns: int = 0  # an unpinned decoder adopted another layout (RELEARN_AFTER reports)
    lost: int = 0  # frames missing by sequence number within one boot (exact count)
    gaps: int = 0  # discontinuities marked in lost_before (losses, resets, reconnects)
    duplicates: int = 0  # frames received again, dropped
    late: int = 0  # frames that arrived after their gap was reported, dropped
    resets: int = 0  # device resets: boot id changed or sequence restarted
    overruns: int = 0  # delivered reports the device flagged OVERRUN
    saturated: int = 0  # delivered reports the device flagged SATURATED
    garbage_bytes: int = 0  # bulk bytes not part of a CRC-valid frame (each counted once)

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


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
        self._window = reorder_window
        self._buf = bytearray()
        self._quiet = 0  # bulk: rejections starting before this offset of _buf are not counted
        self._boot: int | None = None
        self._next = 0  # expected next sequence number, unwrapped (64-bit)
        self._s_ref: int | None = None  # seq of the last delivered report's first frame ...
        self._t_ref = 0  # ... and its unwrapped device time in µs (s_ref None: none yet)
        self._pending_gap = False
        self._holes: deque[tuple[int, int]] = deque()  # recent [start, end) seq ranges lost
        # (seq, CRC) of the BOOT report that started the stream: its duplicate is no reboot
        self._boot_start: tuple[int, int] | None = None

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
        self._pending_gap = True
        self.counters.garbage_bytes += len(self._buf)
        self._buf.clear()
        self._quiet = 0

    # -- input --------------------------------------------------------------------------

    def feed_reports(
        self, reports: Sequence[bytes | bytearray | memoryview], t_host: float
    ) -> FrameBatch:
        """Decode HID input reports (report ID first, zero padding after the CRC allowed)."""
        if len(reports) >= _FAST_MIN:
            fast = self._fast_reports(reports, t_host)
            if fast is not None:
                return fast
        acc = _Accumulator()
        for r in reports:
            self._report(memoryview(r), t_host, acc, padded=True)
        return self._emit(acc)

    def _fast_reports(
        self, reports: Sequence[bytes | bytearray | memoryview], t_host: float,
        exact: bool = False,
    ) -> FrameBatch | None:
        """The common case, vectorized: equal-length, valid, contiguous reports of the current
        boot. Returns ``None`` (and changes nothing) when any report needs the careful path."""
        if (self._boot is None or self._taxels is None or self._fmt is None or self._pending_gap
                or self._s_ref is None):
            return None
        length = len(reports[0])
        if length < OVERHEAD or any(len(r) != length for r in reports):
            return None
        k = len(reports)
        joined = b"".join(reports)
        arr = np.frombuffer(joined, np.uint8).reshape(k, length)
        head = arr[0]
        n, t, fmt_i = int(head[4]), int(head[6]) | int(head[7]) << 8, int(head[3])
        if (head[0] != REPORT_FRAMES or head[1] != PROTOCOL_VERSION or fmt_i > 2 or n == 0
                or t != self._taxels or _FORMATS[fmt_i] is not self._fmt):
            return None
        size = OVERHEAD + payload_size(self._fmt, n * t)
        if size > length or (exact and size != length):
            return None
        # id, version, format, count, reserved, taxels, boot id: the same in every report
        fixed = arr[:, [0, 1, 3, 4, 5, 6, 7, 8, 9]]
        if (fixed != fixed[0]).any() or (int(head[8]) | int(head[9]) << 8) != self._boot:
            return None
        flags = arr[:, 2]
        if (flags & _BOOT).any():
            return None
        period = arr[:, 10].astype(np.int64) | arr[:, 11].astype(np.int64) << 8
        if not period.all():
            return None
        view = memoryview(joined)
        crc = np.fromiter(
            (zlib.crc32(view[i : i + size - 4]) for i in range(0, k * length, length)),
            np.uint32, k,
        )
        if (crc != np.ascontiguousarray(arr[:, size - 4 : size]).view("<u4").ravel()).any():
            return None
        seq32 = np.ascontiguousarray(arr[:, 12:16]).view("<u4").ravel().astype(np.int64)
        expect = (self._next + n * np.arange(k, dtype=np.int64)) & (_U32 - 1)
        if (seq32 != expect).any():
            return None
        # all good: commit the state
        c = self.counters
        c.reports += k
        c.overruns += int(np.count_nonzero(flags & _OVERRUN))
        c.saturated += int(np.count_nonzero(flags & _SATURATED))
        # §9.3 time, batched: each report's time is the value = t_us (mod 2^32) nearest the
        # time its sequence distance from the previous delivered report predicts (_report)
        t32 = np.ascontiguousarray(arr[:, 16:20]).view("<u4").ravel().astype(np.int64)
        advance = np.full(k, n, np.int64)
        advance[0] = self._next - self._s_ref
        advance *= period
        prev = np.empty(k, np.int64)
        prev[0] = self._t_ref & (_U32 - 1)
        prev[1:] = t32[:-1]
        t64 = self._t_ref + np.cumsum(advance + (t32 - prev - advance + _HALF) % _U32 - _HALF)
        self._t_ref = int(t64[-1])
        self._s_ref = self._next + (k - 1) * n
        total = k * n
        payload = np.ascontiguousarray(arr[:, HEADER.size : size - 4])
        if self._fmt is SampleFormat.U12 and (n * t) % 2:
            samples = np.concatenate([unpack_samples(self._fmt, row, n * t) for row in payload])
        else:
            samples = unpack_samples(self._fmt, payload.tobytes(), total * t)
        within = np.tile(np.arange(n, dtype=np.int64), k)
        seq = self._next + np.arange(total, dtype=np.int64)
        self._next += total
        c.frames += total
        return FrameBatch(
            seq=seq,
            t_device=np.repeat(t64, n) + within * np.repeat(period, n),
            t_host=np.full(total, t_host, np.float64),
            taxels=samples.reshape(total, t),
            lost_before=np.zeros(total, np.int64),
        )

    def feed_stream(self, data: bytes | bytearray | memoryview, t_host: float) -> FrameBatch:
        """Decode bulk-endpoint bytes: any chunking, garbage between frames, partial frames."""
        buf = self._buf
        buf += data
        fast = self._fast_stream(buf, t_host)
        acc = _Accumulator()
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
        if len(slices) < _FAST_MIN:
            return None
        batch = self._fast_reports(slices, t_host, exact=True)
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

    def _report(self, r: memoryview, t_host: float, acc: _Accumulator, padded: bool,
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
        first, lost_before = self._sequence(seq32, n, boot, flags, crc)
        if first >= n:
            return True  # nothing new in this report
        if flags & _OVERRUN:
            c.overruns += 1
        if flags & _SATURATED:
            c.saturated += 1
        s = self._next - n  # this report's first frame, unwrapped
        # §9.3, inline (the per-report path): the first report of a stream is taken as sent;
        # later ones get the value = t32 (mod 2^32) nearest to the time predicted from the
        # last delivered report, t_ref + (s - s_ref) * period_us, so a gap of any length
        # within a boot unwraps exactly while period_us is right to 1/2 µs
        if self._s_ref is None:
            t0 = t32
        else:
            pred = self._t_ref + (s - self._s_ref) * period
            t0 = pred + ((t32 - pred + _HALF) & _MASK) - _HALF
        self._t_ref = t0
        self._s_ref = s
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
        self._boot = None  # a new stream: nothing counted lost, a discontinuity marked
        self._pending_gap = True
        return True

    def _sequence(self, seq32: int, n: int, boot: int, flags: int, crc: int
                  ) -> tuple[int, int]:
        """Advance the sequence state; returns (index of first new frame, lost_before it)."""
        c = self.counters
        if self._boot is None:
            restart = True
        else:
            delta = ((seq32 - self._next + _HALF) % _U32) - _HALF
            restart = (
                boot != self._boot
                or delta < -self._window
                # §9.2: BOOT behind the stream is a reboot, unless it is the very report
                # that started this stream sent again (a duplicate, dropped as such)
                or (bool(flags & _BOOT) and delta < 0 and self._boot_start != (seq32, crc))
            )
        if restart:
            self._boot_start = (seq32, crc) if flags & _BOOT else None
            # §9: a reset starts a new stream; lost counts gaps within one boot only, so
            # nothing before the new stream's first report is lost (a discontinuity of 1)
            lost = 1 if self._boot is not None or self._pending_gap else 0
            if self._boot is not None:
                c.resets += 1
            self._boot = boot
            self._next = seq32 + n
            self._s_ref = None
            self._holes.clear()
            self._pending_gap = False
            if lost:
                c.gaps += 1
            return 0, lost
        s = self._next + delta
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
            self._holes.append((self._next, s))
            while self._holes and self._holes[0][1] < s - self._window:
                self._holes.popleft()
        if self._pending_gap:
            lost = max(lost, 1)
            self._pending_gap = False
        if lost:
            c.gaps += 1
        self._next = s + (n - first)
        return first, lost

    def _in_hole(self, s: int) -> bool:
        return any(a <= s < b for a, b in self._holes)

    def _emit(self, acc: _Accumulator) -> FrameBatch:
        taxels = self._taxels or 1
        fmt = self._fmt or SampleFormat.U8
        if not acc.rows:
            return FrameBatch.empty(taxels, fmt.dtype)
        batch = acc.build(fmt, taxels)
        self.counters.frames += len(batch)
        return batch


class _Accumulator:
    """Collects accepted reports of one call and builds the batch with a few numpy ops."""

    __slots__ = ("payloads", "rows", "aligned", "held")

    def __init__(self) -> None:
        self.held = False  # the call's batch already holds frames from elsewhere
        self.payloads: list[bytes] = []
        # per report: n, first, seq of first delivered, t0, period, lost_before, t_host
        self.rows: list[tuple[int, int, int, int, int, int, float]] = []
        self.aligned = True

    def add(
        self, payload: memoryview, fmt: SampleFormat, n: int, t: int, first: int, seq: int,
        t0: int, period: int, lost: int, t_host: float,
    ) -> None:
        self.payloads.append(bytes(payload))
        self.rows.append((n, first, seq, t0, period, lost, t_host))
        if fmt is SampleFormat.U12 and (n * t) % 2:
            self.aligned = False  # a half byte of padding ends each payload

    def build(self, fmt: SampleFormat, taxels: int) -> FrameBatch:
        if len(self.rows) == 1:  # a real-time HID reader's usual call: keep it to a few ops
            n, first, seq0, t0, period, lost, t_host = self.rows[0]
            m = n - first
            frames = unpack_samples(fmt, self.payloads[0], n * taxels).reshape(n, taxels)
            lost_before = np.zeros(m, np.int64)
            lost_before[0] = lost
            return FrameBatch(
                seq=np.arange(seq0, seq0 + m, dtype=np.int64),
                t_device=np.arange(t0 + first * period, t0 + n * period, period, dtype=np.int64)
                if period else np.full(m, t0, np.int64),
                t_host=np.full(m, t_host, np.float64),
                taxels=frames[first:] if first else frames,
                lost_before=lost_before,
            )
        info = np.array([r[:6] for r in self.rows], np.int64)
        host = np.array([r[6] for r in self.rows], np.float64)
        n, first, seq0, t0, period, lost = info.T
        total = int(n.sum())
        if self.aligned:
            samples = unpack_samples(fmt, b"".join(self.payloads), total * taxels)
        else:
            parts = zip(self.payloads, n, strict=True)
            samples = np.concatenate([unpack_samples(fmt, p, int(k) * taxels) for p, k in parts])
        frames = samples.reshape(total, taxels)
        # index of each frame within its report, and which report it came from
        rep = np.repeat(np.arange(len(self.rows)), n)
        starts = np.cumsum(n) - n
        idx = np.arange(total) - starts[rep]
        keep = idx >= first[rep]
        rep, idx = rep[keep], idx[keep]
        lost_before = np.where(idx == first[rep], lost[rep], 0)
        seq: npt.NDArray[np.int64] = seq0[rep] + (idx - first[rep])
        t_dev: npt.NDArray[np.int64] = t0[rep] + idx * period[rep]
        return FrameBatch(
            seq=seq, t_device=t_dev, t_host=host[rep], taxels=frames[keep],
            lost_before=lost_before.astype(np.int64),
        )
