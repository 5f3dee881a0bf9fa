"""Jittered copies of a new class's shots: what the same touch would give on a skin
whose gains sit a little elsewhere.

A class the parent never knew has nothing but its few shots: no anchor row, no class
memory, so a head fitted on five windows of one day draws its boundary tight around
them, and windows of that material on other days (every taxel's gain a few percent
off, the hand pressing a little harder) fall outside it. Each shot of a new class is
therefore given ``copies`` siblings through a random sensor, as the training loop's
sensor augmentation draws them (:mod:`tactedge.train.augment`, here in numpy: the
robot-side install has no torch): every taxel's signal above its no-touch level times
``exp(N(0, jitter))``, and all of them once more times ``exp(N(0, jitter))`` (the
force). Offsets are left alone: the normalizer (or the baseline tracker) takes them
out before the graph sees a window.

A copy is never evidence of its own shot: the held-out estimates leave a shot out
together with its copies (``group``), or the report would score a shot with a head
that had seen it three times over.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

__all__ = ["BASE_QUANTILE", "jittered"]

F32 = npt.NDArray[np.float32]
I64 = npt.NDArray[np.int64]
# The no-touch level of each taxel: a low quantile of the shots' frames (the taxels
# away from the contact patch read little more than their offset), as training does.
BASE_QUANTILE = 0.01


def jittered(x: F32, which: I64, copies: int, jitter: float, seed: int,
             clip: float | None = None) -> tuple[F32, I64]:
    """``copies`` jittered siblings of each normalized window ``x[i]`` for ``i`` in
    ``which``: ``(windows [len(which) * copies, L, T], the shot index of each)``.

    The draws are a pure function of ``seed``: a recalibration run twice writes the
    same bundle. ``clip``: the normalizer's bound, which a copy respects as a real
    window would."""
    which = np.asarray(which, np.int64)
    if copies <= 0 or which.size == 0 or jitter <= 0:
        return np.zeros((0,) + x.shape[1:], np.float32), np.zeros(0, np.int64)
    src = np.repeat(which, copies)
    taxels = x.shape[2]
    rng = np.random.default_rng([seed, 29])
    gain = np.exp(rng.standard_normal((src.size, taxels)) * jitter)
    force = np.exp(rng.standard_normal((src.size, 1)) * jitter)
    frames = x[which].reshape(-1, taxels)
    base = np.quantile(frames, BASE_QUANTILE, axis=0).astype(np.float32)
    scale = (gain * force).astype(np.float32)[:, None, :]
    out = base + (x[src] - base) * scale
    if clip is not None:
        out = np.clip(out, -clip, clip)
    return out.astype(np.float32), src
