"""The reports one decoder call accepted, built into one :class:`FrameBatch` with a few
numpy operations (the per-report path's output side)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from tactedge.frame import FrameBatch
from tactedge.wire.layouts import SampleFormat, unpack_samples

__all__ = ["Accumulator"]


class Accumulator:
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
