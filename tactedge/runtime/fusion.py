"""Decision fusion: one decision from the last N windows of one contact episode.

TacNet-II (Tulbure & Bäuml 2018) fuses the outputs of three sweeps of the same
material and goes from 86.3 % to 95.0 % on TactMat. :class:`DecisionFusion`
does the on-line version of that: every classified window's decision becomes
the mean of the log-probabilities of the last ``n`` in-contact windows of the
current contact episode (a normalized geometric mean of their distributions,
the product rule of independent experts). Log-probabilities, not
probabilities: a window that rules a class out counts against it, and a single
over-confident window does not outvote the others as it would in an average of
probabilities.

An episode ends, and the history is forgotten, when

* contact ends: a window with ``label None`` (``stream(..., emit_no_contact=True)``);
* a gap is marked: consecutive windows of one stream end exactly ``stride``
  frames apart (``seq_end``), so any other step — lost frames, a dropped window
  that spanned a gap, a device reset that restarted the sequence — starts anew;
  a ``t_end`` that does not grow (a device reset, when the sequence numbers
  happen to line up) does too;
* the model changes (another ``Prediction.model`` digest or another class
  count): distributions of two models are not fused.

The measured effect on the synthetic skin is in ``docs/runtime.md``
(``tactedge bench fusion``): windows of one sweep overlap by ``1 − stride / L``
and so are far from independent experts; fusion within an episode does much
less than fusion over separate sweeps.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import replace

import numpy as np
import numpy.typing as npt

from tactedge.errors import ConfigError
from tactedge.runtime.classifier import Prediction, softmax

__all__ = ["DecisionFusion"]

F32 = npt.NDArray[np.float32]
# log of the smallest positive normal float32: a probability that underflowed to 0
# still counts as "very unlikely", not as -inf (which would veto the class forever).
_LOG_FLOOR = float(np.log(np.finfo(np.float32).tiny))


class DecisionFusion:
    """Fuse the last ``n`` in-contact windows of one contact episode.

    ``stride``: the stream's stride in frames (the expected ``seq_end`` step between
    consecutive windows). ``class_names``: the served model's classes (a fused
    decision may name a class none of the fused windows picked); give the new ones to
    :meth:`set_classes` when the model changes. ``n = 1`` returns every prediction
    unchanged.

    :meth:`update` takes each :class:`Prediction` of a stream in order and returns the
    one to publish: a window not in contact (``label None``) is returned unchanged
    and ends the episode; a classified window is returned with ``label``, ``index``,
    ``confidence`` and ``probabilities`` taken from the fused distribution and
    everything else (``t_end``, ``seq_end``, ``latency_ms``, ``inference_ms``, the
    model) from the newest window. :attr:`fused` says how many windows went into the
    prediction :meth:`update` returned last (1 to ``n``; 0 for a window not in
    contact): the first windows of an episode are fused over fewer than ``n``.
    Publishers that need the count carry it beside the prediction (the daemon's
    prediction event: ``"fused"``). A prediction whose label does not match
    ``class_names`` (a model change not yet told) is returned unchanged, starts a
    new episode and is counted in :attr:`mismatched`.
    """

    def __init__(self, n: int, stride: int, class_names: Sequence[str]) -> None:
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ConfigError(f"fusion needs n >= 1 windows, got {n!r}")
        if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
            raise ConfigError(f"fusion needs the stream's stride >= 1, got {stride!r}")
        self.n = n
        self.stride = stride
        self._logp: deque[F32] = deque(maxlen=n)
        self._last: Prediction | None = None
        self.class_names: tuple[str, ...] = ()
        self.set_classes(class_names)
        self.fused = 0
        self.episodes = 0  # contact episodes begun (for status reports)
        self.mismatched = 0

    def set_classes(self, class_names: Sequence[str]) -> None:
        """Serve another model's classes from now on (and forget the current episode)."""
        names = tuple(class_names)
        if not names or not all(isinstance(c, str) for c in names):
            raise ConfigError("fusion needs the model's class names (a non-empty list of str)")
        self.class_names = names
        self.reset()

    def reset(self) -> None:
        """Forget the current episode (the next classified window starts a new one)."""
        self._logp.clear()
        self._last = None

    def update(self, pred: Prediction) -> Prediction:
        """The decision to publish for ``pred`` (see the class docstring)."""
        if pred.label is None or pred.index < 0:
            self.reset()
            self.fused = 0
            return pred
        probs = np.asarray(pred.probabilities, np.float32)
        names = self.class_names
        if probs.shape != (len(names),) or names[pred.index] != pred.label:
            self.reset()
            self.mismatched += 1
            self.fused = 1
            return pred
        if self._last is not None and not self._continues(self._last, pred):
            self.reset()
        if not self._logp:
            self.episodes += 1
        self._last = pred
        with np.errstate(divide="ignore"):
            logp = np.log(np.maximum(probs, 0.0))
        self._logp.append(np.maximum(logp, np.float32(_LOG_FLOOR)))
        self.fused = len(self._logp)
        if self.fused == 1:
            return pred
        fused = softmax(np.mean(np.stack(self._logp), axis=0))
        k = int(np.argmax(fused))
        return replace(pred, label=names[k], index=k, confidence=float(fused[k]),
                       probabilities=fused)

    def _continues(self, last: Prediction, pred: Prediction) -> bool:
        """Is ``pred`` the window right after ``last`` in the same stream and model?"""
        if pred.seq_end - last.seq_end != self.stride or pred.t_end <= last.t_end:
            return False
        return pred.model == last.model
