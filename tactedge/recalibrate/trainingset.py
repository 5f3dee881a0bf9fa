"""The training set of a new head: the label set of the mode, the shots' features,
and draws from the class memory standing in for the training windows of the
classes it holds; classes the features cannot tell apart are refused here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from tactedge.errors import RecalibrationError
from tactedge.recalibrate.options import Mode, Options
from tactedge.recalibrate.shots import Shots
from tactedge.runtime.head import ClassMemory

__all__ = ["SAME_CLASS_RMS", "TrainingSet", "training_set"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
# Two classes whose mean features differ by less than this (RMS over standardised
# dimensions) cannot be told apart: the recalibration is refused.
SAME_CLASS_RMS = 1e-3


@dataclass(frozen=True, eq=False)
class TrainingSet:
    """``feat [M, D]`` and ``y [M]``: the shots first (``is_shot``), then their jittered
    copies, then the memory's draws; ``group``: the shot each sample is of (-1: a
    memory draw); ``names``: the new head's classes, ``from_memory`` those with no
    shots."""

    names: tuple[str, ...]
    from_memory: list[str]
    shot_names: list[str]
    y_shot: I64
    feat: F64
    y: I64
    is_shot: npt.NDArray[np.bool_]
    group: I64
    warnings: list[str]

    @property
    def k(self) -> int:
        return len(self.names)

    def weights(self, options: Options) -> F64 | None:
        """Per-sample weights (sum 1). Balanced: every class the same total, whatever its
        shots; within a class with shots and memory draws, the draws carry
        ``memory_share``."""
        return _weights(self.y, self.group >= 0, self.k, options)


def training_set(parent_names: tuple[str, ...], shots: Shots, feat: F64,
                 memory: ClassMemory | None, options: Options,
                 copies: tuple[F64, I64] | None = None) -> TrainingSet:
    """The shots' features ``feat`` (of ``shots``) with their copies' (``(features,
    shot index)``) and memory draws, labelled in the new head's classes; raises where
    the mode cannot be honoured."""
    shot_names = list(dict.fromkeys(shots.labels))
    names, from_memory = _label_set(options.mode, parent_names, shot_names, memory)
    if len(names) < 2:
        raise RecalibrationError(
            f"a head needs at least two classes; the shots name only {shot_names}"
        )
    y_shot = np.array([names.index(s) for s in shots.labels], np.int64)
    feats, ys, groups = [feat], [y_shot], [np.arange(len(y_shot), dtype=np.int64)]
    if copies is not None and len(copies[1]):
        feats.append(copies[0])
        ys.append(y_shot[copies[1]])
        groups.append(copies[1].astype(np.int64))
    if memory is not None:
        for f, y in _draws(memory, names, from_memory, options):
            feats.append(f)
            ys.append(y)
            groups.append(np.full(len(y), -1, np.int64))
    all_feat = np.concatenate(feats)
    y = np.concatenate(ys)
    is_shot = np.zeros(len(y), bool)
    is_shot[: len(y_shot)] = True
    new = set(names) - (set(parent_names) - set(shot_names)) if options.mode != "fresh" \
        else set(names)
    exact = {}
    if memory is not None:
        exact = {names.index(c): memory.mean[memory.class_names.index(c)].astype(np.float64)
                 for c in from_memory}
    group = np.concatenate(groups)
    real = is_shot | (group < 0)  # the copies would part two identical shots by their jitter
    warnings = _refuse_indistinct(all_feat[real], y[real], names, new, exact)
    return TrainingSet(names, from_memory, shot_names, y_shot, all_feat, y, is_shot, group,
                       warnings)


def _draws(memory: ClassMemory, names: tuple[str, ...], from_memory: list[str],
           options: Options) -> list[tuple[F64, I64]]:
    """The memory stands in for the training windows of every known class it holds —
    those with shots too: a class's few shots of one day then refine what training knew
    of it instead of replacing it."""
    rng = np.random.default_rng(options.seed)
    drawn = [c for c in names if c in memory.class_names
             and (c in from_memory or options.memory_share > 0)]
    out = []
    for c in drawn:
        j = memory.class_names.index(c)
        m = (options.memory_per_class if c in from_memory
             else options.memory_per_shot_class)
        draw = memory.mean[j] + (options.memory_spread * memory.std
                                 * rng.standard_normal((m, memory.dim)))
        out.append((draw.astype(np.float64), np.full(m, names.index(c), np.int64)))
    return out


def _label_set(mode: Mode, parent: tuple[str, ...], shot_names: list[str],
               memory: ClassMemory | None) -> tuple[tuple[str, ...], list[str]]:
    """``(class names, names that come from the memory)``."""
    new = [s for s in shot_names if s not in parent]
    if mode == "fresh":
        return tuple(shot_names), []
    if mode == "replace" and new:
        raise RecalibrationError(
            f"--replace only refits known classes; {new} are not in the bundle (use --add)"
        )
    names = parent + tuple(new)
    from_memory = [c for c in parent if c not in shot_names]
    if from_memory:
        known = set(memory.class_names) if memory is not None else set()
        lacking = [c for c in from_memory if c not in known]
        if lacking:
            raise RecalibrationError(
                f"{len(lacking)} known classes have no shots and the bundle carries no class "
                f"memory for them (e.g. {lacking[:3]}); record them too, use a fresh label "
                "set, or give --memory-from a labelled dataset of them"
            )
    return names, from_memory


def _refuse_indistinct(feat: F64, y: I64, names: tuple[str, ...], new: set[str],
                       means: dict[int, F64]) -> list[str]:
    """Refuse a new class the features cannot tell from another; warn when it lies
    closer to one than the classes' own spread. ``means``: exact class means (memory)."""
    mu = np.stack([means[c] if c in means else feat[y == c].mean(axis=0)
                   for c in range(len(names))])
    spread = feat.std(axis=0)
    spread[spread == 0] = 1.0
    u = mu / spread
    resid = (feat - mu[y]) / spread
    within = float(np.sqrt(np.mean(resid**2)))
    warnings = []
    for a in range(len(names)):
        for b in range(a + 1, len(names)):
            if names[a] not in new and names[b] not in new:
                continue
            rms = float(np.sqrt(np.mean((u[a] - u[b]) ** 2)))
            if rms < within:
                warnings.append(
                    f"classes {names[a]!r} and {names[b]!r} lie closer together ({rms:.2f}) "
                    f"than a class's own spread ({within:.2f}); expect confusions"
                )
            if rms < SAME_CLASS_RMS:
                raise RecalibrationError(
                    f"classes {names[a]!r} and {names[b]!r} cannot be told apart "
                    f"(their shots give the same features, RMS difference {rms:.1e}); "
                    "record the new material again or drop one label"
                )
    return warnings


def _weights(y: I64, of_shot: npt.NDArray[np.bool_], k: int, options: Options) -> F64 | None:
    """``of_shot``: the shots and their copies (which share their shots' weight)."""
    if not options.balance:
        return None
    w = np.zeros(len(y))
    for c in range(k):
        shot, mem = (y == c) & of_shot, (y == c) & ~of_shot
        share = options.memory_share if shot.any() and mem.any() else (0.0 if shot.any()
                                                                       else 1.0)
        if shot.any():
            w[shot] = (1 - share) / shot.sum()
        if mem.any():
            w[mem] = share / mem.sum()
    out: F64 = w / w.sum()
    return out
