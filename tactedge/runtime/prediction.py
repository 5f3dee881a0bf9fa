"""What the classifier says about one window, and what a stream counts as it runs."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["NO_PROBS", "Prediction", "StreamStats", "make_prediction", "softmax"]

F32 = npt.NDArray[np.float32]
# The probabilities of a window not in contact: none (shared, read-only).
NO_PROBS: F32 = np.zeros(0, np.float32)
NO_PROBS.flags.writeable = False


def softmax(logits: npt.ArrayLike) -> F32:
    """Row-wise softmax, stable for any finite logits (the max is subtracted first)."""
    z = np.asarray(logits, dtype=np.float32)
    z = z - z.max(axis=-1, keepdims=True)
    np.exp(z, out=z)
    z /= z.sum(axis=-1, keepdims=True)
    out: F32 = z
    return out


@dataclass(frozen=True, slots=True)
class Prediction:
    """One classified window (or, with ``emit_no_contact``, one window not in contact).

    A window the contact gate turned away has ``label None``, ``index -1``,
    ``confidence 0.0``, empty ``probabilities`` and ``inference_ms 0.0``.

    ``t_end``: device time (µs) of the window's last frame. ``latency_ms``: host time
    from that frame's arrival (``FrameBatch.t_host``) to this prediction being ready;
    ``inference_ms``: the part of it spent in the onnxruntime call. ``seq_end``: the
    device sequence number of the last frame. ``model``: the :attr:`Bundle.digest` of
    the model that made it (across a hot reload, which model said what).
    """

    label: str | None
    index: int
    confidence: float
    probabilities: F32
    t_end: int
    latency_ms: float
    inference_ms: float = 0.0
    seq_end: int = -1
    model: str = ""


@dataclass
class StreamStats:
    """Counters of one :meth:`Classifier.stream` (mutable: it grows as the stream runs)."""

    frames: int = 0
    batches: int = 0
    nonfinite: int = 0  # values the normalizer replaced (NaN / ±Inf from the source)
    saturated: int = 0  # values at the ADC maximum (a hard press), counted per window
    gaps: int = 0
    lost_frames: int = 0
    windows: int = 0
    dropped_gap: int = 0
    no_contact: int = 0  # windows the contact gate kept from the model (not in predictions)
    predictions: int = 0
    reloads_seen: int = 0
    reloads_refused: int = 0  # reloaded models this stream's source cannot feed (kept the old)
    extra: dict[str, Any] = field(default_factory=dict)


def make_prediction(
    names: tuple[str, ...],
    probs: F32,
    t_end: int,
    seq_end: int,
    latency: float,
    infer: float,
    model: str,
) -> Prediction:
    k = int(np.argmax(probs))
    return Prediction(
        label=names[k],
        index=k,
        confidence=float(probs[k]),
        probabilities=probs,
        t_end=t_end,
        latency_ms=latency,
        inference_ms=infer,
        seq_end=seq_end,
        model=model,
    )
