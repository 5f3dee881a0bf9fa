"""The contact gate's per-frame statistic, which both backends compute alike."""

from __future__ import annotations

import math

import numpy as np

from tactedge.errors import ConfigError
from tactedge.preprocess.inputs import F32, I64

__all__ = ["check_frame_threshold", "frame_means", "frames_above"]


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


def check_frame_threshold(value: object) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating) or not (
        math.isfinite(float(value))
    ):
        raise ConfigError(f"frame_threshold must be a finite number or None, got {value!r}")
    return float(value)
