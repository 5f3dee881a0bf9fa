"""The numpy twin of the C preprocessing core: identical semantics, vectorized numpy.

This module *defines* the semantics that ``csrc/tactedge_core.c`` implements;
the tests hold the two to agreement, and ``tactedge.preprocess`` falls back to
these classes (with a warning) where the C core is not built. Everything
shared by both backends (validation, window arithmetic, serialisation) lives
here so the two cannot drift apart.

Semantics, in brief:

* Windows end (exclusively) at frame counts ``L, L+S, L+2S, ...`` counted from
  the first pushed frame (or the last ``reset()``); window ``i`` covers frames
  ``end[i]-L .. end[i]-1``, oldest first. ``S > L`` skips frames between windows.
* ``mark_gap()`` says the next frame does not follow the last one; every window
  holding frames from both sides is flagged in ``Windows.spans_gap``.
* Fixed normalization: ``y = clip((x - offset[t]) * float32(1/scale[t]), ±clip)``
  in float32 (the C core is bit-identical). Z-score: per window and taxel,
  ``(x - mean) / std`` (population std) in float64 over the finite values,
  shifted by the taxel's first value (here in two passes; the C core in one
  pass with a proven error bound, plus a second where the bound is too weak);
  a taxel with zero variance gives 0. C and numpy agree within float32 rounding.
* Non-finite inputs, both modes: NaN → 0, +Inf → +clip, −Inf → −clip; each is
  counted in ``nonfinite``. Finite inputs ``>= adc_max`` are counted in
  ``saturated``. Counters count values of the windows normalized (a frame shared
  by overlapping windows counts once per window).
* Running statistics skip non-finite values (counted) and keep per-taxel counts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NoReturn

import numpy as np
from numpy.typing import NDArray

from tactedge.errors import ConfigError, PreprocessError

__all__ = [
    "Normalizer",
    "RunningStats",
    "Windower",
    "Windows",
    "frame_means",
    "frames_above",
    "softmax_argmax",
    "windows_in_push",
]

MODES = ("fixed", "zscore")
MAX_WINDOW_VALUES = 2**31
INPUT_DTYPES = (np.dtype(np.uint8), np.dtype(np.uint16), np.dtype(np.float32))

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


@dataclass(frozen=True, eq=False)
class Windows:
    """Complete windows from one ``push``, oldest first.

    data: float32 [m, L, T], C-contiguous, numpy-owned. end: int64 [m]; window i
    covers pushed frames ``end[i]-L .. end[i]-1``. spans_gap: bool [m], True where a
    window holds frames from both sides of a ``mark_gap()`` (callers usually drop it).
    frames_above: int64 [m] when the windower has a ``frame_threshold`` (else None):
    per window, the frames whose :func:`frame_means` exceed it, the contact gate's
    count (:meth:`~tactedge.runtime.contact.ContactGate.in_contact_counts`).
    """

    data: F32
    end: I64
    spans_gap: NDArray[np.bool_]
    frames_above: I64 | None = None

    def __len__(self) -> int:
        return int(self.end.shape[0])


def frame_means(x: F32) -> F32:
    """``x: [..., L, T]`` float32 → ``[..., L]``: each frame's mean over taxels, in float32.

    numpy's pairwise float32 sum and one division, which the C core repeats operation
    for operation, so a threshold on it gives the same verdict in both backends."""
    out: F32 = x.mean(axis=-1, dtype=np.float32)
    return out


def frames_above(x: F32, threshold: float) -> I64:
    """``x: [m, L, T]`` float32 → int64 ``[m]``: frames per window whose mean over taxels
    exceeds ``threshold`` (compared in float32, as numpy compares a float32 array with
    a Python float)."""
    with np.errstate(over="ignore"):  # a threshold beyond float32: inf, nothing above
        above = frame_means(x) > threshold
    out: I64 = np.count_nonzero(above, axis=1).astype(np.int64)
    return out


def _frame_threshold(value: object) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating) or not (
        math.isfinite(float(value))
    ):
        raise ConfigError(f"frame_threshold must be a finite number or None, got {value!r}")
    return float(value)


def _positive_int(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ConfigError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


def windows_in_push(count: int, n: int, length: int, stride: int) -> int:
    """How many windows a push of ``n`` frames completes after ``count`` frames."""
    e0 = _first_end(count, length, stride)
    return 0 if e0 > count + n else (count + n - e0) // stride + 1


def _native(arr: NDArray[Any]) -> NDArray[Any]:
    """Foreign byte order (e.g. big-endian HDF5 data) converted, losslessly."""
    if arr.dtype.byteorder == (">" if np.little_endian else "<"):
        return arr.astype(arr.dtype.newbyteorder("="))
    return arr


def as_input(x: object, what: str, min_ndim: int, narrow: bool = True) -> NDArray[Any]:
    """Raw input as a C-contiguous uint8/uint16/float32 array (float64 is narrowed,
    unless ``narrow=False``, which lets float64 through as it is)."""
    arr = _native(np.asarray(x))
    if arr.dtype == np.float64 and not narrow:
        return np.ascontiguousarray(arr) if arr.ndim >= min_ndim else _too_few(arr, what, min_ndim)
    if arr.dtype == np.float64:
        # Narrowing is the documented policy: beyond float32 range becomes ±Inf,
        # which the Normalizer then clips and counts.
        with np.errstate(over="ignore"):
            arr = arr.astype(np.float32)
    if arr.dtype not in INPUT_DTYPES:
        raise PreprocessError(
            f"{what} must be uint8, uint16 or float32 (or float64, narrowed), got {arr.dtype}"
        )
    if arr.ndim < min_ndim:
        _too_few(arr, what, min_ndim)
    return np.ascontiguousarray(arr)


def as_frames(frames: object, taxels: int) -> NDArray[Any]:
    """Frames ``[n, taxels]`` (or one ``[taxels]``) as :func:`as_input` gives them."""
    x = as_input(frames, "frames", 1)
    if x.ndim == 1:
        x = x.reshape(1, -1)
    if x.ndim != 2 or x.shape[1] != taxels:
        raise PreprocessError(f"frames must be [n, {taxels}], got {x.shape}")
    return x


def _too_few(arr: NDArray[Any], what: str, min_ndim: int) -> NoReturn:
    raise PreprocessError(f"{what} needs at least {min_ndim} dimensions, got {arr.shape}")


# ------------------------------------------------------------------ normalizer


class Normalizer:
    """Per-taxel normalization of windows ``[..., L, T]``; never emits NaN or Inf.

    ``mode="fixed"`` (default): ``(x - offset[t]) / scale[t]`` clipped to ±clip, with
    offset/scale from the model (``fit`` derives them from training data).
    ``mode="zscore"``: each window is standardised per taxel over its own L steps;
    offset and scale are kept (and serialised) but not used.
    ``adc_max``: the raw saturation level counted in ``saturated`` (None: off).
    """

    def __init__(
        self,
        offset: object,
        scale: object,
        clip: float = 8.0,
        mode: str = "fixed",
        adc_max: int | None = 255,
    ) -> None:
        if mode not in MODES:
            raise ConfigError(f"normalization mode must be one of {MODES}, got {mode!r}")
        try:
            with np.errstate(over="ignore", under="ignore"):
                off = np.array(offset, dtype=np.float64).astype(np.float32)
                sc = np.array(scale, dtype=np.float64).astype(np.float32)
        except (TypeError, ValueError, OverflowError) as exc:
            raise ConfigError(f"offset and scale must be numeric arrays: {exc}") from exc
        if off.ndim != 1 or off.shape[0] < 1 or off.shape != sc.shape:
            raise ConfigError(
                f"offset and scale must be 1-D of one length (taxels), got {off.shape}, {sc.shape}"
            )
        # Checked after narrowing to float32: that is the value the arithmetic uses.
        if not np.all(np.isfinite(off)):
            raise ConfigError("offset must be finite (in float32)")
        if not np.all(np.isfinite(sc)) or not np.all(sc > 0):
            raise ConfigError("scale must be finite and > 0 (in float32); a zero scale is refused")
        with np.errstate(over="ignore", divide="ignore"):
            inv = (1.0 / sc.astype(np.float64)).astype(np.float32)
        if not np.all(np.isfinite(inv)):
            raise ConfigError("scale too small: its reciprocal overflows float32 (< 2.9e-39)")
        try:
            c = float(clip)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"clip must be a number, got {clip!r}") from exc
        c32 = float(np.float32(c))
        if not (math.isfinite(c32) and c32 > 0):
            raise ConfigError(f"clip must be finite and > 0, got {clip!r}")
        if adc_max is not None:
            if isinstance(adc_max, bool) or not isinstance(adc_max, int | np.integer):
                raise ConfigError(f"adc_max must be an integer or None, got {adc_max!r}")
            if adc_max < 1:
                raise ConfigError(f"adc_max must be >= 1, got {adc_max}")
            adc_max = int(adc_max)
        off.setflags(write=False)
        sc.setflags(write=False)
        inv.setflags(write=False)
        self.offset: F32 = off
        self.scale: F32 = sc
        self.inv_scale: F32 = inv
        self.clip = c32
        self.mode = mode
        self.adc_max = adc_max
        self.nonfinite = 0
        self.saturated = 0

    @property
    def taxels(self) -> int:
        return int(self.offset.shape[0])

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(taxels={self.taxels}, mode={self.mode!r}, "
            f"clip={self.clip}, adc_max={self.adc_max})"
        )

    def reset_counters(self) -> None:
        self.nonfinite = 0
        self.saturated = 0

    def to_dict(self) -> dict[str, Any]:
        return {
            "mode": self.mode,
            "offset": [float(v) for v in self.offset],
            "scale": [float(v) for v in self.scale],
            "clip": self.clip,
            "adc_max": self.adc_max,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Normalizer:
        if not isinstance(d, dict):
            raise ConfigError(f"not a normalization dict: {d!r}")
        unknown = set(d) - {"mode", "offset", "scale", "clip", "adc_max"}
        if unknown or not {"offset", "scale"} <= set(d):
            raise ConfigError(f"not a normalization dict (keys {sorted(d)})")
        return cls(
            d["offset"],
            d["scale"],
            clip=d.get("clip", 8.0),
            mode=d.get("mode", "fixed"),
            adc_max=d.get("adc_max", 255),
        )

    @classmethod
    def fit(
        cls, samples: object, clip: float = 8.0, adc_max: int | None = 255
    ) -> Normalizer:
        """Fixed-mode parameters from raw samples ``[N, L, T]``: per-taxel mean and std.

        A taxel with zero or undefined spread (dead, constant, all non-finite) gets
        scale 1 so that it stays finite rather than blowing up.
        """
        x = as_input(samples, "samples", 2)
        stats = cls._stats_type()(x.shape[-1])
        stats.update(x.reshape(-1, x.shape[-1]))
        return cls.from_stats(stats, clip=clip, adc_max=adc_max)

    @classmethod
    def from_stats(
        cls, stats: RunningStats, clip: float = 8.0, adc_max: int | None = 255
    ) -> Normalizer:
        """Fixed-mode parameters from accumulated per-taxel statistics (what :meth:`fit`
        does after its one pass; a corpus read in chunks, or in shards on several
        processes, folds its summaries into one :class:`RunningStats` and ends here)."""
        mean = np.nan_to_num(stats.mean, nan=0.0)
        std = stats.std.astype(np.float32)
        # Below float32's smallest normal the reciprocal overflows and the
        # constructor would refuse it: such a taxel is dead for all purposes.
        usable = np.isfinite(std) & (std >= np.finfo(np.float32).tiny)
        std = np.where(usable, std, np.float32(1.0))
        return cls(mean, std, clip=clip, mode="fixed", adc_max=adc_max)

    @staticmethod
    def _stats_type() -> type[RunningStats]:
        return RunningStats

    def __call__(self, x: object, out: F32 | None = None) -> F32:
        """Normalize ``x [..., L, T]`` (uint8/uint16/float32) into float32 of the same shape.

        float64 input is narrowed to float32 first, except in z-score mode: there each
        window's taxels are shifted by their first finite value in float64 before
        narrowing (z-scores do not change under a shift), so 1e7 + 1e-2 noise keeps
        its noise.
        """
        arr = as_input(x, "windows", 2, narrow=self.mode != "zscore")
        if arr.shape[-1] != self.taxels:
            raise PreprocessError(
                f"windows have {arr.shape[-1]} taxels, the normalizer {self.taxels}"
            )
        if out is None:
            out = np.empty(arr.shape, dtype=np.float32)
        elif (
            not isinstance(out, np.ndarray)
            or out.dtype != np.float32
            or out.shape != arr.shape
            or not out.flags.c_contiguous
            or not out.flags.writeable
        ):
            raise PreprocessError(
                f"out must be a writable C-contiguous float32 array of shape {arr.shape}"
            )
        length = arr.shape[-2]
        x3 = arr.reshape(-1, length, self.taxels)
        o3 = out.reshape(-1, length, self.taxels)
        if x3.shape[0] and length:
            if x3.dtype == np.float64:
                nonfinite, saturated = self._counts(x3)
                self._apply(_shift_narrow(x3), o3)
            else:
                nonfinite, saturated = self._apply(x3, o3)
            self.nonfinite += nonfinite
            self.saturated += saturated
        return out

    def _counts(self, x3: NDArray[Any]) -> tuple[int, int]:
        if x3.dtype.kind == "f":
            fin = np.isfinite(x3)
            nonfinite = int(x3.size - np.count_nonzero(fin))
            sat = 0 if self.adc_max is None else int(np.count_nonzero(fin & (x3 >= self.adc_max)))
        else:
            nonfinite = 0
            sat = 0 if self.adc_max is None else int(np.count_nonzero(x3 >= self.adc_max))
        return nonfinite, sat

    def _apply(self, x3: NDArray[Any], o3: F32) -> tuple[int, int]:
        counts = self._counts(x3)
        c = np.float32(self.clip)
        if self.mode == "fixed":
            with np.errstate(invalid="ignore", over="ignore"):
                np.subtract(x3, self.offset, out=o3, dtype=np.float32)
                np.multiply(o3, self.inv_scale, out=o3)
            np.clip(o3, -c, c, out=o3)
            np.copyto(o3, np.float32(0.0), where=np.isnan(o3))
        elif counts[0] == 0:
            _zscore_finite(x3, o3, float(c))
        else:
            _zscore(x3, o3, float(c))
        return counts


def _shift_narrow(x3: F64) -> F32:
    """float64 windows [m, L, T] minus each taxel's first finite value, as float32."""
    fin = np.asarray(np.isfinite(x3))
    first = np.take_along_axis(x3, fin.argmax(axis=1)[:, None, :], axis=1)
    has = np.asarray(fin.any(axis=1))
    k = np.where(has[:, None, :], first, 0.0)
    with np.errstate(invalid="ignore", over="ignore"):
        return (x3 - k).astype(np.float32)


def _zscore_finite(x3: NDArray[Any], o3: F32, c: float) -> None:
    """Z-score of windows without NaN/Inf: shifted two-pass, in place on one temporary."""
    d = x3.astype(np.float64)
    d -= d[:, :1, :].copy()  # shift by each taxel's first value
    d -= (d.sum(axis=1) / d.shape[1])[:, None, :]
    sd = np.sqrt(np.einsum("mlt,mlt->mt", d, d) / d.shape[1])
    inv = np.divide(1.0, sd, out=np.zeros_like(sd), where=sd > 0)
    d *= inv[:, None, :]
    np.clip(d, -c, c, out=d)
    np.copyto(o3, d, casting="same_kind")


def _zscore(x3: NDArray[Any], o3: F32, c: float) -> None:
    """The general z-score: statistics over each taxel's finite values only."""
    x = x3.astype(np.float64)
    fin = np.isfinite(x)
    has = fin.any(axis=1)
    first = np.take_along_axis(x, fin.argmax(axis=1)[:, None, :], axis=1)[:, 0, :]
    k = np.where(has, first, 0.0)
    cnt = fin.sum(axis=1).astype(np.float64)
    div = np.where(cnt > 0, cnt, 1.0)
    with np.errstate(invalid="ignore", over="ignore"):
        mean = k + np.where(fin, x - k[:, None, :], 0.0).sum(axis=1) / div
        dev = x - mean[:, None, :]
        m2 = np.where(fin, dev * dev, 0.0).sum(axis=1)
        sd = np.sqrt(m2 / div)
        inv = np.divide(1.0, sd, out=np.zeros_like(sd), where=sd > 0)
        y = np.clip(dev * inv[:, None, :], -c, c)
    nf = np.where(x > 0, c, np.where(x < 0, -c, 0.0))
    np.copyto(o3, np.where(fin, y, nf), casting="same_kind")


# -------------------------------------------------------------------- windower


class Windower:
    """Sliding windows of ``length`` frames every ``stride`` frames over ``taxels`` taxels.

    ``push(frames [n, T])`` returns every window the frames complete as
    :class:`Windows`. With ``normalizer=``, windows come out normalized (the C
    backend fuses emit and normalize in one pass). With ``frame_threshold`` set (at
    construction or later), each push also counts per window the frames whose mean
    over taxels of the emitted values exceeds it (``Windows.frames_above``): the
    contact gate's statistic, fused into the same pass in the C backend. With
    ``tracker=`` (a :class:`~tactedge.preprocess.BaselineTracker`), every frame
    enters the ring minus its drift: windows are of the tracked frames (the C
    backend fuses the tracker into the ring write).
    """

    def __init__(
        self,
        length: int,
        stride: int,
        taxels: int,
        normalizer: Normalizer | None = None,
        *,
        frame_threshold: float | None = None,
        tracker: Any = None,
    ) -> None:
        self.length = _positive_int("window length", length)
        self.stride = _positive_int("window stride", stride)
        self.taxels = _positive_int("taxels", taxels)
        if self.length * self.taxels > MAX_WINDOW_VALUES:
            raise ConfigError(
                f"a {self.length}×{self.taxels} window exceeds {MAX_WINDOW_VALUES} values "
                "(8 GiB of float32); no skin needs that"
            )
        if normalizer is not None:
            if not isinstance(normalizer, Normalizer):
                raise ConfigError(f"normalizer must be a Normalizer, got {type(normalizer)}")
            if normalizer.taxels != self.taxels:
                raise ConfigError(
                    f"normalizer has {normalizer.taxels} taxels, the windower {self.taxels}"
                )
        self.normalizer = normalizer
        self.frame_threshold = frame_threshold
        if tracker is not None and getattr(tracker, "taxels", None) != self.taxels:
            raise ConfigError(f"tracker must be a BaselineTracker of {self.taxels} taxels")
        # Frames go through the tracker before the ring (tactedge.preprocess.baseline_reference).
        self.tracker = tracker
        self._count = 0
        self._last_gap = 0
        self._hist: F32 = np.empty((0, self.taxels), dtype=np.float32)

    @property
    def frame_threshold(self) -> float | None:
        """Count, per window, the frames whose taxel mean exceeds this (None: do not)."""
        return self._frame_threshold

    @frame_threshold.setter
    def frame_threshold(self, value: float | None) -> None:
        self._frame_threshold = _frame_threshold(value)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(length={self.length}, stride={self.stride}, "
            f"taxels={self.taxels}, frames_pushed={self.frames_pushed})"
        )

    @property
    def frames_pushed(self) -> int:
        return self._count

    def windows_for(self, n: int) -> int:
        """How many windows pushing ``n`` more frames would complete."""
        return windows_in_push(self.frames_pushed, n, self.length, self.stride)

    def _frames(self, frames: object) -> NDArray[Any]:
        return as_frames(frames, self.taxels)

    def _empty(self, m: int) -> Windows:
        return Windows(
            np.empty((m, self.length, self.taxels), dtype=np.float32),
            np.empty(m, dtype=np.int64),
            np.empty(m, dtype=np.bool_),
        )

    def mark_gap(self) -> None:
        """The next pushed frame does not follow the last one (frames were lost)."""
        if self._count > 0:
            self._last_gap = self._count

    def reset(self) -> None:
        """Forget every frame: the next push starts a fresh stream at frame 0."""
        self._count = 0
        self._last_gap = 0
        self._hist = np.empty((0, self.taxels), dtype=np.float32)

    def push(self, frames: object) -> Windows:
        x = self._frames(frames)
        if self.tracker is not None:
            x = self.tracker.push(x)
        n, L = x.shape[0], self.length
        m = self.windows_for(n)
        res = self._empty(m)
        buf = np.concatenate([self._hist, x.astype(np.float32)])
        if m:
            base = self._count - self._hist.shape[0]  # stream index of buf[0]
            ends = _first_end(self._count, L, self.stride) + self.stride * np.arange(
                m, dtype=np.int64
            )
            starts = ends - L - base
            view = np.lib.stride_tricks.sliding_window_view(buf, L, axis=0)  # [.., T, L]
            sel = view[starts[0] : starts[-1] + 1 : self.stride].transpose(0, 2, 1)
            np.copyto(res.data, sel)
            res.end[:] = ends
            res.spans_gap[:] = self._last_gap > ends - L
            if self.normalizer is not None:
                self.normalizer(res.data, out=res.data)
        if self._frame_threshold is not None:
            res = Windows(res.data, res.end, res.spans_gap,
                          frames_above(res.data, self._frame_threshold))
        keep = min(L - 1, buf.shape[0])
        self._hist = buf[buf.shape[0] - keep :].copy()
        self._count += n
        return res


def _first_end(count: int, length: int, stride: int) -> int:
    """The end of the first window that frame ``count`` (0-based) can complete."""
    first = count + 1
    return length if first <= length else length + -(-(first - length) // stride) * stride


# ------------------------------------------------------------- softmax


def softmax_argmax(logits: object, *, inplace: bool = False) -> tuple[F32, list[int]]:
    """Row-wise softmax of float32 ``logits [m, K]`` and each row's argmax (the first
    maximum of its probabilities). ``inplace``: write them into ``logits`` when it is
    a writeable C-contiguous float32 array (else a new array either way)."""
    z = np.asarray(logits)
    if not (inplace and z.dtype == np.float32 and z.ndim == 2 and z.flags.c_contiguous
            and z.flags.writeable):
        z = np.array(logits, dtype=np.float32, ndmin=2)
    if z.shape[0] == 0:
        return z, []
    with np.errstate(invalid="ignore"):
        z -= z.max(axis=-1, keepdims=True)
        np.exp(z, out=z)
        z /= z.sum(axis=-1, keepdims=True)
    best: list[int] = z.argmax(axis=-1).tolist()
    return z, best


# ------------------------------------------------------------- running stats


class RunningStats:
    """Per-taxel running mean and variance (Welford, float64), for tare and drift.

    ``update(frames [n, T])`` accepts uint8/uint16/float32/float64; non-finite
    values are skipped and counted in ``nonfinite``. ``merge`` and ``merge_blocks``
    combine summaries (Chan et al.'s parallel formula). ``mean``/``var`` are NaN
    for a taxel that has seen no finite value; ``var`` is the population variance.
    """

    def __init__(self, taxels: int) -> None:
        self.taxels = _positive_int("taxels", taxels)
        self._n: I64 = np.zeros(self.taxels, dtype=np.int64)
        # Values are accumulated relative to the first finite value per taxel, so
        # a large offset (1e7 + 1e-2 noise) costs no digits.
        self._shift: F64 = np.zeros(self.taxels, dtype=np.float64)
        self._mean: F64 = np.zeros(self.taxels, dtype=np.float64)
        self._m2: F64 = np.zeros(self.taxels, dtype=np.float64)
        self.frames = 0
        self.nonfinite = 0

    def reset(self) -> None:
        self._n[:] = 0
        self._shift[:] = 0.0
        self._mean[:] = 0.0
        self._m2[:] = 0.0
        self.frames = 0
        self.nonfinite = 0

    @property
    def count(self) -> int:
        """Frames seen (including ones with non-finite values)."""
        return self.frames

    @property
    def counts(self) -> I64:
        """Finite values accumulated, per taxel."""
        return self._n.copy()

    @property
    def mean(self) -> F64:
        return np.where(self._n > 0, self._shift + self._mean, np.nan)

    @property
    def var(self) -> F64:
        return np.where(self._n > 0, self._m2 / np.maximum(self._n, 1), np.nan)

    @property
    def std(self) -> F64:
        return np.sqrt(self.var)

    def summary(self) -> tuple[I64, F64, F64]:
        """(counts, mean, m2) per taxel: what ``merge_blocks`` takes, one block."""
        return self._n.copy(), self._shift + self._mean, self._m2.copy()

    def _frames64(self, frames: object) -> NDArray[Any]:
        arr = _native(np.asarray(frames))
        if arr.dtype not in (*INPUT_DTYPES, np.dtype(np.float64)):
            raise PreprocessError(
                f"frames must be uint8, uint16, float32 or float64, got {arr.dtype}"
            )
        if arr.ndim == 1:
            arr = arr.reshape(1, -1)
        if arr.ndim != 2 or arr.shape[1] != self.taxels:
            raise PreprocessError(f"frames must be [n, {self.taxels}], got {arr.shape}")
        return np.ascontiguousarray(arr)

    def update(self, frames: object) -> None:
        x = self._frames64(frames)
        if x.shape[0] == 0:
            return
        x64 = x.astype(np.float64)
        fin = np.isfinite(x64)
        nb = fin.sum(axis=0).astype(np.int64)
        first = np.take_along_axis(x64, fin.argmax(axis=0)[None, :], axis=0)[0]
        fresh = (self._n == 0) & (nb > 0)
        self._shift = np.where(fresh, first, self._shift)
        self._mean = np.where(fresh, 0.0, self._mean)
        with np.errstate(invalid="ignore"):
            u = np.where(fin, x64 - self._shift, 0.0)
            mb = u.sum(axis=0) / np.maximum(nb, 1)
            m2b = np.where(fin, (u - mb) ** 2, 0.0).sum(axis=0)
        self._n, self._mean, self._m2 = _chan(self._n, self._mean, self._m2, nb, mb, m2b)
        self.frames += int(x.shape[0])
        self.nonfinite += int(x64.size - np.count_nonzero(fin))

    def merge(self, other: RunningStats) -> None:
        """Fold another accumulator's statistics into this one."""
        if not isinstance(other, RunningStats) or other.taxels != self.taxels:
            raise PreprocessError("merge needs a RunningStats with the same taxels")
        n, mean, m2 = other.summary()
        frames, nonfinite = other.frames, other.nonfinite
        self.merge_blocks(n[None, :], mean[None, :], m2[None, :])
        self.frames += frames
        self.nonfinite += nonfinite

    def _blocks(self, counts: object, means: object, m2s: object) -> tuple[I64, F64, F64]:
        n = np.asarray(counts)
        mean = np.ascontiguousarray(means, dtype=np.float64)
        m2 = np.ascontiguousarray(m2s, dtype=np.float64)
        if n.ndim == 1:
            n = np.repeat(n[:, None], self.taxels, axis=1)
        n = np.ascontiguousarray(n, dtype=np.int64)
        shape = (n.shape[0], self.taxels)
        if n.shape != shape or mean.shape != shape or m2.shape != shape:
            raise PreprocessError(f"block summaries must be [k, {self.taxels}] (counts may be [k])")
        if np.any(n < 0) or not (np.all(np.isfinite(mean)) and np.all(np.isfinite(m2))):
            raise PreprocessError("block summaries need counts >= 0 and finite means and m2")
        if np.any(m2 < 0):
            raise PreprocessError("block m2 (sum of squared deviations) must be >= 0")
        return n, mean, m2

    def merge_blocks(self, counts: object, means: object, m2s: object) -> None:
        """Fold k block summaries (counts [k] or [k, T], means [k, T], m2 [k, T]) in.

        m2 is the block's sum of squared deviations from its mean. Frame counters are
        left alone: blocks are summaries, not frames.
        """
        n, mean, m2 = self._blocks(counts, means, m2s)
        # Pairwise tree, vectorized: log2(k) numpy steps instead of k Python ones.
        while n.shape[0] > 1:
            if n.shape[0] % 2:
                pad = ((0, 1), (0, 0))
                n, mean, m2 = np.pad(n, pad), np.pad(mean, pad), np.pad(m2, pad)
            n, mean, m2 = _chan(n[0::2], mean[0::2], m2[0::2], n[1::2], mean[1::2], m2[1::2])
        if n.shape[0]:
            self._combine(n[0], mean[0], m2[0])

    def _combine(self, nb: I64, mb: F64, m2b: F64) -> None:
        """Fold one summary with absolute means ``mb`` into the shifted state."""
        fresh = (self._n == 0) & (nb > 0)
        self._shift = np.where(fresh, mb, self._shift)
        self._mean = np.where(fresh, 0.0, self._mean)
        rel = np.where(nb > 0, mb - self._shift, 0.0)
        self._n, self._mean, self._m2 = _chan(self._n, self._mean, self._m2, nb, rel, m2b)


def _chan(
    na: I64, ma: F64, m2a: F64, nb: I64, mb: F64, m2b: F64
) -> tuple[I64, F64, F64]:
    """Chan, Golub & LeVeque's pairwise combine; exact copies where one side is empty."""
    n = na + nb
    nt = na.astype(np.float64) + nb.astype(np.float64)
    safe = np.where(nt > 0, nt, 1.0)
    d = mb - ma
    mean = ma + d * (nb / safe)
    m2 = m2a + m2b + d * d * (na.astype(np.float64) * nb.astype(np.float64) / safe)
    mean = np.where(na == 0, mb, np.where(nb == 0, ma, mean))
    m2 = np.where(na == 0, m2b, np.where(nb == 0, m2a, m2))
    return n, mean, m2
