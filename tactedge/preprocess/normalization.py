"""The numpy twin's :class:`Normalizer`: fixed (tare and scale) and per-window z-score.

The C facade subclasses it and replaces only ``_apply``; validation, serialisation
and fitting live here once.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from tactedge.errors import ConfigError, PreprocessError
from tactedge.preprocess.inputs import F32, F64, as_input
from tactedge.preprocess.stats import RunningStats

__all__ = ["MODES", "Normalizer"]

MODES = ("fixed", "zscore")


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
