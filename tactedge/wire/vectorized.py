"""The decoder's common case in a few numpy operations: a run of equal-length, valid,
contiguous reports of the current boot (PROTOCOL.md §9.3 time, batched).

:func:`decode_run` either takes the whole run, advancing the stream's state, or
returns ``None`` and changes nothing, leaving every report to the careful path.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import numpy.typing as npt

from tactedge.frame import FrameBatch
from tactedge.wire.counters import DecoderCounters
from tactedge.wire.layouts import (
    HEADER,
    OVERHEAD,
    PROTOCOL_VERSION,
    REPORT_FRAMES,
    Flag,
    SampleFormat,
    payload_size,
    unpack_samples,
)
from tactedge.wire.sequence import HALF, U32, SequenceTracker

__all__ = ["FAST_MIN", "decode_run"]

FAST_MIN = 4  # reports per call from which the vectorized path pays
_FORMATS = tuple(SampleFormat)
# plain ints: IntFlag arithmetic costs microseconds per report in the hot path
_OVERRUN, _SATURATED, _BOOT = int(Flag.OVERRUN), int(Flag.SATURATED), int(Flag.BOOT)


class _Run(NamedTuple):
    """A run of reports that passed every check, as arrays."""

    arr: npt.NDArray[np.uint8]  # [k, length] the reports, one per row
    n: int  # frames per report
    size: int  # bytes of each report up to and including its CRC
    flags: npt.NDArray[np.uint8]
    period: npt.NDArray[np.int64]


def decode_run(
    reports: Sequence[bytes | bytearray | memoryview], t_host: float, taxels: int | None,
    fmt: SampleFormat | None, seq: SequenceTracker, c: DecoderCounters, exact: bool = False,
) -> FrameBatch | None:
    """The run's frames, or ``None`` when any report needs the careful path.
    ``exact``: each report is exactly as long as its header says (bulk frames)."""
    if (seq.boot is None or taxels is None or fmt is None or seq.pending_gap
            or seq.s_ref is None):
        return None
    run = _check(reports, taxels, fmt, seq, exact)
    if run is None:
        return None
    return _commit(run, t_host, taxels, fmt, seq, c)


def _check(reports: Sequence[bytes | bytearray | memoryview], taxels: int, fmt: SampleFormat,
           seq: SequenceTracker, exact: bool) -> _Run | None:
    length = len(reports[0])
    if length < OVERHEAD or any(len(r) != length for r in reports):
        return None
    k = len(reports)
    joined = b"".join(reports)
    arr = np.frombuffer(joined, np.uint8).reshape(k, length)
    head = arr[0]
    n, t, fmt_i = int(head[4]), int(head[6]) | int(head[7]) << 8, int(head[3])
    if (head[0] != REPORT_FRAMES or head[1] != PROTOCOL_VERSION or fmt_i > 2 or n == 0
            or t != taxels or _FORMATS[fmt_i] is not fmt):
        return None
    size = OVERHEAD + payload_size(fmt, n * t)
    if size > length or (exact and size != length):
        return None
    # id, version, format, count, reserved, taxels, boot id: the same in every report
    fixed = arr[:, [0, 1, 3, 4, 5, 6, 7, 8, 9]]
    if (fixed != fixed[0]).any() or (int(head[8]) | int(head[9]) << 8) != seq.boot:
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
    expect = (seq.next + n * np.arange(k, dtype=np.int64)) & (U32 - 1)
    if (seq32 != expect).any():
        return None
    return _Run(arr, n, size, flags, period)


def _commit(run: _Run, t_host: float, t: int, fmt: SampleFormat, seq: SequenceTracker,
            c: DecoderCounters) -> FrameBatch:
    arr, n, size, flags, period = run.arr, run.n, run.size, run.flags, run.period
    k = arr.shape[0]
    assert seq.s_ref is not None
    c.reports += k
    c.overruns += int(np.count_nonzero(flags & _OVERRUN))
    c.saturated += int(np.count_nonzero(flags & _SATURATED))
    # §9.3 time, batched: each report's time is the value = t_us (mod 2^32) nearest the
    # time its sequence distance from the previous delivered report predicts
    # (SequenceTracker.device_time)
    t32 = np.ascontiguousarray(arr[:, 16:20]).view("<u4").ravel().astype(np.int64)
    advance = np.full(k, n, np.int64)
    advance[0] = seq.next - seq.s_ref
    advance *= period
    prev = np.empty(k, np.int64)
    prev[0] = seq.t_ref & (U32 - 1)
    prev[1:] = t32[:-1]
    t64 = seq.t_ref + np.cumsum(advance + (t32 - prev - advance + HALF) % U32 - HALF)
    seq.t_ref = int(t64[-1])
    seq.s_ref = seq.next + (k - 1) * n
    total = k * n
    payload = np.ascontiguousarray(arr[:, HEADER.size : size - 4])
    if fmt is SampleFormat.U12 and (n * t) % 2:
        samples = np.concatenate([unpack_samples(fmt, row, n * t) for row in payload])
    else:
        samples = unpack_samples(fmt, payload.tobytes(), total * t)
    within = np.tile(np.arange(n, dtype=np.int64), k)
    first = seq.next
    seq.next += total
    c.frames += total
    return FrameBatch(
        seq=first + np.arange(total, dtype=np.int64),
        t_device=np.repeat(t64, n) + within * np.repeat(period, n),
        t_host=np.full(total, t_host, np.float64),
        taxels=samples.reshape(total, t),
        lost_before=np.zeros(total, np.int64),
    )
