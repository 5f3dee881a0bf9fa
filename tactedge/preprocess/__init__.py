"""Windowing and normalization of tactile frames: the C core, wrapped.

This facade picks the backend; :mod:`tactedge.preprocess.cbackend` is the one
module that talks to ``tactedge._core`` (cffi). Semantics are those of the numpy
twin, :mod:`tactedge.preprocess.reference`, which the tests hold the C path to.

``BACKEND`` says which path is live: ``"c"`` (the default) or ``"numpy"``, the
fallback taken with a :class:`RuntimeWarning` when the core is not built or is
stale, or when ``TACTEDGE_BACKEND=numpy`` asks for it. Instances are not
thread-safe: give each thread its own Windower/Normalizer.

    >>> import numpy as np
    >>> from tactedge.preprocess import Normalizer, Windower
    >>> norm = Normalizer(offset=[128.0] * 16, scale=[32.0] * 16)
    >>> w = Windower(1000, 250, 16, normalizer=norm)
    >>> out = w.push(np.zeros((1000, 16), np.uint8))
    >>> out.data.shape, out.end.tolist()
    ((1, 1000, 16), [1000])
"""

from __future__ import annotations

import os
import warnings
from typing import Any

from tactedge.preprocess import baseline_reference as _baseline_ref
from tactedge.preprocess import reference as _ref
from tactedge.preprocess.gate import frame_means, frames_above
from tactedge.preprocess.windowing import Windows

__all__ = [
    "BACKEND",
    "BaselineTracker",
    "CORE_VERSION",
    "Normalizer",
    "RunningStats",
    "Windower",
    "Windows",
    "frame_means",
    "frames_above",
    "softmax_argmax",
]

#: The C core version this wrapper was written against (TE_VERSION in the header).
CORE_VERSION = 10200


def _load_core() -> tuple[Any, str]:
    if os.environ.get("TACTEDGE_BACKEND", "").strip().lower() == "numpy":
        return None, ""
    try:
        # why: the core is optional (a platform without a compiler), and
        # TACTEDGE_BACKEND=numpy must not load it at all
        from tactedge import _core
    except ImportError as exc:
        return None, f"the C core tactedge._core is not built ({exc})"
    found = int(_core.lib.te_version())
    if found != CORE_VERSION:
        return None, f"the C core is stale (version {found}, expected {CORE_VERSION})"
    return _core, ""


_CORE, _WHY = _load_core()
BACKEND: str = "c" if _CORE is not None else "numpy"
if _CORE is None and _WHY:
    warnings.warn(
        f"{_WHY}; using the numpy reference (slower). Rebuild with "
        "`pip install -e . --no-build-isolation`, or set TACTEDGE_BACKEND=numpy to silence.",
        RuntimeWarning,
        stacklevel=2,
    )

if _CORE is None:
    BaselineTracker = _baseline_ref.BaselineTracker
    Normalizer = _ref.Normalizer
    Windower = _ref.Windower
    RunningStats = _ref.RunningStats
    softmax_argmax = _ref.softmax_argmax
else:
    ffi, lib = _CORE.ffi, _CORE.lib  # the compiled module's two names, as it exports them
    from tactedge.preprocess.cbackend import (
        BaselineTracker,
        Normalizer,
        RunningStats,
        Windower,
        softmax_argmax,
    )
