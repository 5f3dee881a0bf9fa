"""The C backend: the numpy twin's classes with their hot loops in ``tactedge._core``.

Imported by :mod:`tactedge.preprocess` only when the core is built and current. It
checks every return code, turns failures into :mod:`tactedge.errors` exceptions,
and owns every buffer it hands to C (ring, outputs, accumulators are numpy arrays).
"""

from __future__ import annotations

import threading
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from tactedge._core import ffi, lib
from tactedge.errors import PreprocessError
from tactedge.preprocess import baseline_reference as _baseline_ref
from tactedge.preprocess import reference as _ref
from tactedge.preprocess.gate import check_frame_threshold, frames_above
from tactedge.preprocess.windowing import Windows

__all__ = ["BaselineTracker", "Normalizer", "RunningStats", "Windower", "softmax_argmax"]

F32 = NDArray[np.float32]
_F32 = np.dtype(np.float32)

_DTYPE = {
    np.dtype(np.uint8): lib.TE_U8,
    np.dtype(np.uint16): lib.TE_U16,
    np.dtype(np.float32): lib.TE_F32,
    np.dtype(np.float64): lib.TE_F64,
}
_FRAME_DTYPE = {k: v for k, v in _DTYPE.items() if k != np.dtype(np.float64)}
_ERRORS = {
    lib.TE_EINVAL: "a size or parameter out of range",
    lib.TE_EDTYPE: "an unsupported input dtype",
    lib.TE_ESIZE: "an output buffer too small",
    lib.TE_ESTATE: "an uninitialised state",
}

# Values per tiled run in the C loops: long enough to amortise loop overhead,
# short enough for the z-score accumulators (4 × 8 bytes each) to stay in L1.
_RUN = 256

def _check(rc: int, what: str) -> int:
    if rc < 0:
        raise PreprocessError(f"C core refused {what}: {_ERRORS.get(rc, f'error {rc}')}")
    return rc

from_buffer = ffi.from_buffer

def _ptr(kind: str, arr: NDArray[Any]) -> Any:
    return ffi.from_buffer(kind, arr)

class Normalizer(_ref.Normalizer):
    __doc__ = _ref.Normalizer.__doc__

    def __init__(
        self,
        offset: object,
        scale: object,
        clip: float = 8.0,
        mode: str = "fixed",
        adc_max: int | None = 255,
    ) -> None:
        super().__init__(offset, scale, clip=clip, mode=mode, adc_max=adc_max)
        T = self.taxels
        self._period = T * max(1, _RUN // T)
        reps = self._period // T
        self._tiled = (np.tile(self.offset, reps), np.tile(self.inv_scale, reps))
        self._c, self._scratch = self._cparams()
        # cffi drops the GIL during the call, and z-score scratch is per struct.
        self._lock = threading.Lock()

    def _cparams(self) -> tuple[Any, NDArray[np.float64]]:
        """A fresh C parameter struct with its own scratch (one per user: a Windower
        fusing this normalizer gets its own, so windowers never share scratch)."""
        scratch = np.zeros(4 * self._period + 5 * self.taxels, dtype=np.float64)
        p = ffi.new("te_norm *")
        p.mode = lib.TE_ZSCORE if self.mode == "zscore" else lib.TE_FIXED
        p.check_saturation = 0 if self.adc_max is None else 1
        p.taxels = self.taxels
        p.period = self._period
        # The struct points into numpy buffers; the owner keeps `scratch` and
        # `self._tiled` alive for as long as it keeps the struct.
        p.offset = _ptr("float[]", self._tiled[0])
        p.inv_scale = _ptr("float[]", self._tiled[1])
        p.scratch = _ptr("double[]", scratch)
        p.clip = self.clip
        p.adc_max = float(self.adc_max or 0)
        return p, scratch

    @staticmethod
    def _stats_type() -> type[_ref.RunningStats]:
        return RunningStats

    def _apply(self, x3: NDArray[Any], o3: NDArray[np.float32]) -> tuple[int, int]:
        c = ffi.new("te_counts *")
        xp, op = _ptr("char[]", x3), _ptr("float[]", o3)
        with self._lock:
            rc = lib.te_normalize(
                self._c, xp, _FRAME_DTYPE[x3.dtype], x3.shape[0], x3.shape[1], op, c
            )
        _check(rc, "to normalize")
        return int(c.nonfinite), int(c.saturated)

class BaselineTracker(_baseline_ref.BaselineTracker):
    __doc__ = _baseline_ref.BaselineTracker.__doc__

    def __init__(self, reference: object, **kw: Any) -> None:
        super().__init__(reference, **kw)
        self._acc = np.zeros(self.taxels, np.float64)
        self._iacc32 = np.zeros(self.taxels, np.int32)
        self._b = self.reference.copy()
        self._drift32 = np.zeros(self.taxels, np.float32)
        c = ffi.new("te_tracker *")
        c.taxels, c.block, c.hold_max = self.taxels, self.block, self.hold_blocks_max
        c.acquire_max = self.acquire_blocks
        c.alpha, c.step, c.inv_block = self.alpha, self.step, self.inv_block
        self._work = np.zeros(self.taxels, np.float64)
        c.work = _ptr("double[]", self._work)
        c.band, c.threshold = self.band_digits, self.frame_threshold
        # The struct points into these numpy buffers, which live as long as self.
        c.reference = _ptr("double[]", self.reference)
        c.offset, c.inv_scale = _ptr("double[]", self._off), _ptr("double[]", self._inv)
        c.baseline, c.acc = _ptr("double[]", self._b), _ptr("double[]", self._acc)
        c.iacc = _ptr("int32_t[]", self._iacc32)
        c.drift = _ptr("float[]", self._drift32)
        _check(lib.te_tracker_init(c), "the baseline tracker")
        self._c = c

    def _count(self, name: str) -> int:
        return int(getattr(self._c, name))  # the state lives in the C struct

    @property
    def acquired(self) -> int:
        return int(self._c.acquired)

    @property
    def state(self) -> str:
        if self._c.last_contact:
            return "contact"
        return "hold" if self._c.hold > 0 else "tracking"

    def _reset_state(self) -> None:
        if hasattr(self, "_c"):
            lib.te_tracker_reset(self._c)

    def push(self, frames: object) -> F32:
        x = self._frames(frames)
        out = np.empty(x.shape, np.float32)
        _check(lib.te_tracker_push(self._c, from_buffer("char[]", x), _FRAME_DTYPE[x.dtype],
                                   x.shape[0], from_buffer("float[]", out)),
               "the tracker push")
        return out

# Most windows one push keeps buffers for (``Windower(reuse=True)``): a live stream
# completes one or two a read.
REUSE_MAX = 8


class Windower(_ref.Windower):
    __doc__ = _ref.Windower.__doc__

    def __init__(
        self,
        length: int,
        stride: int,
        taxels: int,
        normalizer: _ref.Normalizer | None = None,
        *,
        frame_threshold: float | None = None,
        tracker: Any = None,
        reuse: bool = False,
    ) -> None:
        super().__init__(length, stride, taxels, normalizer, frame_threshold=frame_threshold,
                         tracker=tracker, reuse=reuse)
        L, T = self.length, self.taxels
        try:
            self._ring = np.zeros(2 * L * T, dtype=np.float32)
        except (MemoryError, ValueError) as exc:
            raise PreprocessError(f"no memory for a ring of {L}×{T} frames") from exc
        self._ring_c = _ptr("float[]", self._ring)
        self._c = ffi.new("te_windower *")
        _check(lib.te_windower_init(self._c, L, self.stride, T, self._ring_c), "the window")
        # Fused emit + normalize when the normalizer is C-backed too.
        self._norm_c = ffi.NULL
        if isinstance(normalizer, Normalizer):
            self._norm_c, self._norm_scratch = cast(Any, normalizer)._cparams()
        none = self._empty(0)
        for a in (none.data, none.end, none.spans_gap):
            a.setflags(write=False)
        self._none = none  # one shared, read-only answer for pushes that complete nothing
        self._counts = ffi.new("te_counts *")

    @property
    def frame_threshold(self) -> float | None:
        return self._frame_threshold

    @frame_threshold.setter
    def frame_threshold(self, value: float | None) -> None:
        t = check_frame_threshold(value)
        self._frame_threshold = t
        self._thr_on = t is not None
        if t is None:
            self._thr_c = ffi.NULL
            return
        # numpy compares a float32 array with a Python float in float32: the same
        # rounding of the threshold here (np.float32 saturates to inf, never UB)
        with np.errstate(over="ignore"):
            self._thr_c = ffi.new("float *", float(np.float32(t)))

    @property
    def frames_pushed(self) -> int:
        return int(self._c.count)

    def mark_gap(self) -> None:
        lib.te_windower_mark_gap(self._c)

    def reset(self) -> None:
        lib.te_windower_reset(self._c)

    @property
    def tracker(self) -> Any:
        return self._tracker

    @tracker.setter
    def tracker(self, value: Any) -> None:
        self._tracker = value
        # fused into the ring write when both are C; a numpy tracker runs first
        fused = isinstance(value, BaselineTracker)
        self._tr_c = value._c if fused else ffi.NULL
        self._tr_front = value is not None and not fused

    def push(self, frames: object) -> Windows:
        x = frames
        if self._tr_front:
            x = self._tracker.push(x)
        # The daemon pushes small chunks many times a second: skip the general
        # checks when the chunk is already exactly what the core takes.
        if not (
            type(x) is np.ndarray
            and x.ndim == 2
            and x.shape[1] == self.taxels
            and x.dtype in _FRAME_DTYPE
            and x.flags.c_contiguous
        ):
            x = self._frames(frames)
        # Every window costs each of the calls below on a cold CPU (the daemon's
        # case): return codes are looked at inline, buffers handed over directly.
        n = x.shape[0]
        m = lib.te_windower_count(self._c, n)
        if m <= 0:
            rc = m if m < 0 else lib.te_windower_push_tracked(
                self._c, from_buffer("char[]", x), _FRAME_DTYPE[x.dtype], n,
                ffi.NULL, 0, ffi.NULL, ffi.NULL, ffi.NULL, ffi.NULL, ffi.NULL, ffi.NULL,
                self._tr_c,
            )
            if rc < 0:
                _check(rc, "the push")
            return self._none
        # with a normalizer in numpy, the count must be taken after it: below
        fused = self._thr_on and (self.normalizer is None or self._norm_c != ffi.NULL)
        if self.reuse:
            data, end, spans, above = self._reused(m, fused)
        else:
            data = np.empty((m, self.length, self.taxels), dtype=np.float32)
            end = np.empty(m, dtype=np.int64)
            spans = np.empty(m, dtype=np.bool_)
            above = np.empty(m, dtype=np.int64) if fused else None
        c = self._counts
        c.nonfinite = c.saturated = 0
        rc = lib.te_windower_push_tracked(
            self._c, from_buffer("char[]", x), _FRAME_DTYPE[x.dtype], n,
            from_buffer("float[]", data), m, from_buffer("int64_t[]", end),
            from_buffer("uint8_t[]", spans), self._norm_c, c,  # bool: one byte each
            self._thr_c if fused else ffi.NULL,
            from_buffer("int64_t[]", above) if above is not None else ffi.NULL,
            self._tr_c,
        )
        if rc < 0:
            _check(rc, "the push")
        norm = self.normalizer
        if norm is not None:
            if self._norm_c == ffi.NULL:
                norm(data, out=data)
            else:
                norm.nonfinite += int(c.nonfinite)
                norm.saturated += int(c.saturated)
        if self._thr_on and above is None:
            above = frames_above(data, cast(float, self._frame_threshold))
        return Windows(data, end, spans, above)

    def _reused(self, m: int, counted: bool) -> tuple[F32, Any, Any, Any]:
        """The windower's own output buffers for ``m`` windows, grown to the most windows
        a push has completed; a backlog of more than ``REUSE_MAX`` (a read after a stall)
        gets buffers of its own instead, so that one stall does not hold memory for good."""
        bufs = self._bufs
        if bufs is None or bufs[1].shape[0] < m:
            fresh = (np.empty((m, self.length, self.taxels), np.float32), np.empty(m, np.int64),
                     np.empty(m, np.bool_), np.empty(m, np.int64))
            if m > REUSE_MAX:
                return fresh[0], fresh[1], fresh[2], fresh[3] if counted else None
            bufs = self._bufs = fresh
        if bufs[1].shape[0] == m:
            return bufs[0], bufs[1], bufs[2], bufs[3] if counted else None
        return bufs[0][:m], bufs[1][:m], bufs[2][:m], bufs[3][:m] if counted else None


def softmax_argmax(logits: object, *, inplace: bool = False) -> tuple[F32, list[int]]:
    z = logits
    # carray: C-contiguous, aligned and writeable
    if not (inplace and type(z) is np.ndarray and z.dtype == _F32 and z.ndim == 2
            and z.flags.carray):
        z = np.array(logits, dtype=np.float32, ndmin=2)
    rows, k = z.shape
    if rows == 1:  # the daemon's case: the argmax comes back as the return value
        best1 = lib.te_softmax(from_buffer("float[]", z), 1, k, ffi.NULL)
        return z, [best1 if best1 >= 0 else _check(best1, "the softmax")]
    if rows == 0:
        return z, []
    best = ffi.new("int64_t[]", rows)
    _check(lib.te_softmax(_ptr("float[]", z), rows, k, best), "the softmax")
    return z, ffi.unpack(best, rows)

softmax_argmax.__doc__ = (_ref.softmax_argmax.__doc__ or "") + """

C backend: one pass per row; libm's ``expf`` may differ from numpy's ``exp`` in
the last bit (probabilities agree to a few 1e-7 relative), the rest is numpy's
order of operations."""

class RunningStats(_ref.RunningStats):
    __doc__ = _ref.RunningStats.__doc__

    def _state(self) -> tuple[Any, Any, Any, Any]:
        return (
            _ptr("int64_t[]", self._n),
            _ptr("double[]", self._shift),
            _ptr("double[]", self._mean),
            _ptr("double[]", self._m2),
        )

    def update(self, frames: object) -> None:
        x = self._frames64(frames)
        bad = ffi.new("int64_t *")
        _check(
            lib.te_stats_update(
                self.taxels, *self._state(), _ptr("char[]", x), _DTYPE[x.dtype],
                x.shape[0], bad,
            ),
            "the statistics update",
        )
        self.frames += int(x.shape[0])
        self.nonfinite += int(bad[0])

    def merge_blocks(self, counts: object, means: object, m2s: object) -> None:
        n, mean, m2 = self._blocks(counts, means, m2s)
        _check(
            lib.te_stats_merge(
                self.taxels, *self._state(), _ptr("int64_t[]", n), _ptr("double[]", mean),
                _ptr("double[]", m2), n.shape[0],
            ),
            "the statistics merge",
        )
