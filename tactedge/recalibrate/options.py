"""What a recalibration is asked to do: the mode, the head's method, the memory's
draws and the drift refit (``tactedge recalibrate --help`` names each)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from tactedge.errors import ConfigError
from tactedge.runtime.features import Features

__all__ = ["MODES", "Drift", "Method", "Mode", "Options"]

Mode = Literal["fresh", "add", "replace"]
Method = Literal["auto", "logreg", "prototype"]
Drift = Literal["none", "offsets", "auto"]
MODES: tuple[Mode, ...] = ("fresh", "add", "replace")


@dataclass(frozen=True)
class Options:
    mode: Mode = "fresh"
    method: Method = "auto"
    features: Features = "hidden"
    memory_per_class: int = 10  # pseudo-samples per known class drawn from the memory
    memory_per_shot_class: int = 3  # ... and per class that has shots (beside them)
    memory_spread: float = 1.0  # the draws' spread × the memory's std
    seed: int = 0
    drift: Drift = "none"  # refit the normalizer: offsets, or "auto" (scales too, given data)
    fit_head: bool = True  # False: only the normalizer and gate (drift) change
    drift_today: bool = False  # drift refit exact for the recording's day (not other days)
    balance: bool = True  # logistic regression weighs every class alike, whatever its shots
    toward_parent: bool = True  # L2-SP: known classes' rows pulled toward the parent's head
    memory_share: float = 0.5  # of a class with shots, the weight its memory draws carry
    accept_worse: bool = False  # write a candidate that scores below the parent (--force)
    # jittered copies of each shot of a new class (copies.py), and their gain and force
    # spread (log scale): the training augmentation's day scale; chosen on the --add
    # benchmark's selection recordings (docs/results/recalibration-days.md)
    shot_copies: int = 8
    shot_jitter: float = 0.08

    def check(self) -> None:
        """Refuse a mode or method this room does not know (before the parent is read)."""
        if self.mode not in MODES:
            raise ConfigError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.method not in ("auto", "logreg", "prototype"):
            raise ConfigError(f"method must be auto, logreg or prototype, got {self.method!r}")
        if self.shot_copies < 0 or not 0 <= self.shot_jitter <= 1:
            raise ConfigError(f"shot copies must be >= 0 and their jitter within 0..1, got "
                              f"{self.shot_copies} and {self.shot_jitter}")
