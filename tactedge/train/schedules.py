"""Schedules as pure functions: a step (or epoch) in, a number out, nothing remembered.

* :func:`cosine_schedule` — lightly's signature, used for the JEPA target
  encoder's momentum (0.996 → 1.0, Kalapos & Gyires-Tóth 2024, after I-JEPA)
  and the pretraining learning rate.
* :func:`lr_at` — the learning rate of one epoch under a training
  :class:`~tactedge.train.profiles.Profile` (constant, step or warm-up + cosine).

Both raise :class:`ValueError` on nonsense (a step outside the schedule, a
non-finite value) instead of extrapolating silently.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from tactedge.train.profiles import Profile

__all__ = ["cosine_schedule", "lr_at", "warmup_cosine"]


def cosine_schedule(step: int, max_steps: int, start: float, end: float) -> float:
    """``start`` at step 0 to ``end`` at step ``max_steps - 1`` along half a cosine.

    ``max_steps == 1`` gives ``end`` (a one-step schedule is already finished).
    """
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    if not 0 <= step < max_steps:
        raise ValueError(f"step {step} outside 0..{max_steps - 1}")
    if not (math.isfinite(start) and math.isfinite(end)):
        raise ValueError(f"start and end must be finite, got {start}, {end}")
    if max_steps == 1:
        return end
    t = step / (max_steps - 1)
    return end - (end - start) * 0.5 * (1.0 + math.cos(math.pi * t))


def warmup_cosine(step: int, max_steps: int, peak: float, warmup_steps: int,
                  floor: float = 0.02) -> float:
    """Linear warm-up to ``peak`` over ``warmup_steps``, then cosine down to ``floor × peak``."""
    if not (peak > 0 and math.isfinite(peak)) or not 0.0 <= floor <= 1.0:
        raise ValueError(f"need a finite peak > 0 and floor in [0, 1], got {peak}, {floor}")
    if not 0 <= warmup_steps < max_steps:
        raise ValueError(f"warmup_steps {warmup_steps} must lie in 0..{max_steps - 1}")
    if not 0 <= step < max_steps:
        raise ValueError(f"step {step} outside 0..{max_steps - 1}")
    if step < warmup_steps:
        return peak * (step + 1) / (warmup_steps + 1)
    return cosine_schedule(step - warmup_steps, max_steps - warmup_steps, peak, floor * peak)


def lr_at(profile: Profile, epoch: int) -> float:
    """The learning rate of ``epoch`` (0-based) under ``profile``."""
    if not 0 <= epoch < profile.epochs:
        raise ValueError(f"epoch {epoch} outside 0..{profile.epochs - 1}")
    if epoch < profile.warmup_epochs:
        return profile.lr * (epoch + 1) / (profile.warmup_epochs + 1)
    if profile.schedule == "step":
        return profile.lr * (profile.step_factor if epoch >= profile.step_epoch else 1.0)
    if profile.schedule == "cosine":
        span = max(1, profile.epochs - profile.warmup_epochs)
        t = (epoch - profile.warmup_epochs) / span
        return profile.lr * (0.02 + 0.98 * 0.5 * (1.0 + math.cos(math.pi * t)))
    return profile.lr
