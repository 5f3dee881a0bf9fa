"""One model version as a classifier serves it: the bundle, its normalizer, its gate.

A :class:`Serving` is built, checked and run once before it serves (:func:`serve`), and
swapped whole on reload, so a reader never mixes two versions.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from tactedge.errors import BundleCorruptError, ConfigError, PreprocessError
from tactedge.preprocess import Normalizer
from tactedge.runtime.bundle import MAX_BATCH, Bundle
from tactedge.runtime.contact import ContactGate

__all__ = ["CHUNK", "PreparedModel", "Serving", "gate_threshold", "infer", "serve"]

# Largest batch handed to onnxruntime at once: bounds memory on the robot (bundle.py).
CHUNK = MAX_BATCH

F32 = npt.NDArray[np.float32]


@dataclass(frozen=True, eq=False)
class Serving:
    """What one model version needs; swapped whole on reload, so a reader never mixes two."""

    bundle: Bundle
    normalizer: Normalizer  # predict()'s; guarded by ``lock`` (instances are not thread-safe)
    fixed_batch: int | None
    gate: ContactGate | None
    lock: threading.Lock = field(default_factory=threading.Lock)


PreparedModel = Serving
"""A bundle loaded, checked and run once, not yet served (:meth:`Classifier.prepare`)."""


def serve(bundle: Bundle) -> Serving:
    meta = bundle.metadata
    try:
        normalizer = Normalizer.from_dict(meta.normalization)
    except (ConfigError, PreprocessError) as exc:
        raise BundleCorruptError(f"the bundle's normalization is refused: {exc}") from exc
    dim0 = bundle.session.get_inputs()[0].shape[0]
    fixed = dim0 if isinstance(dim0, int) and dim0 > 0 else None
    serving = Serving(bundle, normalizer, fixed, meta.contact_gate)
    # Run once on a neutral window: a bundle that loads but cannot run is refused here,
    # before it replaces anything (and the first live window does not pay the warm-up).
    # Then once on the largest batch a call takes, so that the session's memory is at
    # its ceiling before it serves: a backlog of windows later (a read after a stall)
    # does not raise the process's RSS for good.
    zeros = np.zeros((fixed or CHUNK, meta.window.length, meta.geometry.taxels), np.float32)
    infer(serving, zeros[:1] if fixed is None else zeros)
    if fixed is None:
        infer(serving, zeros)
    return serving


def infer(serving: Serving, x: F32) -> tuple[F32, F32]:
    """``x: [m, L, T]`` normalized float32 → ``(logits [m, K], embedding [m, D])``."""
    m, length, taxels = x.shape
    x4 = x.reshape(m, 1, length, taxels)  # a view: no copy
    step = serving.fixed_batch or CHUNK
    if m <= step and (serving.fixed_batch is None or m == step):
        return serving.bundle.run(x4)
    outs = [serving.bundle.run(x4[i : i + step]) for i in range(0, m, step)]
    return (
        np.concatenate([o[0] for o in outs]),
        np.concatenate([o[1] for o in outs]),
    )


def gate_threshold(serving: Serving) -> float | None:
    return None if serving.gate is None else serving.gate.frame_threshold
