"""The numpy twin of the C preprocessing core: identical semantics, vectorized numpy.

This module *defines* the semantics that ``csrc/tactedge_core.c`` implements;
the tests hold the two to agreement, and ``tactedge.preprocess`` falls back to
these classes (with a warning) where the C core is not built. Everything
shared by both backends (validation, window arithmetic, serialisation) lives
in the modules this one gathers, so the two cannot drift apart:

* :mod:`~tactedge.preprocess.inputs` — dtypes, shapes and byte order of raw input;
* :mod:`~tactedge.preprocess.gate` — the contact gate's per-frame statistic;
* :mod:`~tactedge.preprocess.normalization` — :class:`Normalizer`;
* :mod:`~tactedge.preprocess.windowing` — :class:`Windower`, :class:`Windows`;
* :mod:`~tactedge.preprocess.stats` — :class:`RunningStats`;
* :mod:`~tactedge.preprocess.softmax` — :func:`softmax_argmax`.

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

from tactedge.preprocess.gate import frame_means, frames_above
from tactedge.preprocess.normalization import Normalizer
from tactedge.preprocess.softmax import softmax_argmax
from tactedge.preprocess.stats import RunningStats
from tactedge.preprocess.windowing import Windower, Windows, windows_in_push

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
