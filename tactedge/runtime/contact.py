"""The contact gate: is the skin in steady contact during a window?

The model was trained on the middle of sweeps (steady sliding contact) only, so
it has no notion of "nothing touched": it labels an idle window as confidently
as a real one. The gate answers that question first, from the signal level.

Statistic ``"mean_normalized"``: per frame, the mean over taxels of the value
after the bundle's fixed-mode :class:`~tactedge.preprocess.Normalizer` (the
exact numbers the model sees). A window is in contact when at least
``min_fraction`` of its frames lie above ``frame_threshold``.

:meth:`ContactGate.fit` derives the threshold from the training split's
windows, never from test data and never from a constant: the 0.5th percentile
of the per-frame statistic, lowered by a quarter of the distance between that
percentile and the median. The margin is in units of the training data's own
spread, so it carries over to any normalization, and it leaves room for a new
day's drift of the skin while staying well above the idle level (see
``docs/runtime.md`` for the measured figures).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.errors import ConfigError
from tactedge.preprocess.gate import frame_means, frames_above

__all__ = ["MARGIN", "MIN_FRACTION", "PERCENTILE", "STATISTIC", "ContactGate", "check_fit"]

STATISTIC = "mean_normalized"
PERCENTILE = 0.5  # of the training frames' statistic: the lightest steady contact seen
MARGIN = 0.25  # × (median − that percentile): headroom, in the data's own spread
MIN_FRACTION = 0.95  # onset / release windows (partly idle) fall short of it
_KEYS = frozenset({"frame_threshold", "min_fraction", "statistic", "fit"})


def _is_number(x: object) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def check_fit(owner: str, fit: object) -> None:
    """:class:`ConfigError` unless ``fit`` (how ``owner``'s parameters were derived) is a
    plain JSON object."""
    if not isinstance(fit, dict):
        raise ConfigError(f"{owner} fit must be an object")
    try:
        json.dumps(fit, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{owner} fit is not plain JSON: {exc}") from exc


@dataclass(frozen=True)
class ContactGate:
    """Gate parameters as stored in the bundle metadata under ``"contact"``.

    ``fit`` is free JSON describing how the threshold was derived (figures only;
    the runtime does not read it).
    """

    frame_threshold: float
    min_fraction: float = MIN_FRACTION
    statistic: str = STATISTIC
    fit: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not _is_number(self.frame_threshold):
            raise ConfigError(
                f"contact frame_threshold must be a finite number, got {self.frame_threshold!r}"
            )
        if not (_is_number(self.min_fraction) and 0.0 < self.min_fraction <= 1.0):
            raise ConfigError(
                f"contact min_fraction must be within (0, 1], got {self.min_fraction!r}"
            )
        if self.statistic != STATISTIC:
            raise ConfigError(
                f"contact statistic must be {STATISTIC!r}, got {self.statistic!r}"
            )
        check_fit("contact", self.fit)

    # -- JSON ------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        return {
            "frame_threshold": float(self.frame_threshold),
            "min_fraction": float(self.min_fraction),
            "statistic": self.statistic,
            "fit": self.fit,
        }

    @classmethod
    def from_dict(cls, d: Any) -> ContactGate:
        """Strict: :class:`ConfigError` on a missing, unknown or bad field."""
        if not isinstance(d, dict):
            raise ConfigError(f"contact must be an object, got {d!r}")
        missing = sorted({"frame_threshold", "min_fraction", "statistic"} - d.keys())
        if missing:
            raise ConfigError(f"contact lacks {missing}")
        unknown = sorted(d.keys() - _KEYS)
        if unknown:
            raise ConfigError(f"contact has unknown fields {unknown}")
        return cls(
            frame_threshold=d["frame_threshold"],
            min_fraction=d["min_fraction"],
            statistic=d["statistic"],
            fit=d.get("fit", {}),
        )

    # -- the gate --------------------------------------------------------------------------

    def frame_statistic(self, x: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        """``x: [..., L, T]`` normalized → ``[..., L]`` per-frame statistic."""
        return frame_means(x)

    def in_contact(self, x: npt.NDArray[np.float32]) -> npt.NDArray[np.bool_]:
        """``x: [N, L, T]`` normalized windows → ``bool [N]``."""
        if x.ndim != 3:
            raise ConfigError(f"expected normalized windows [N, L, T], got shape {list(x.shape)}")
        return self.in_contact_counts(frames_above(x, self.frame_threshold), x.shape[1])

    def in_contact_counts(self, above: npt.ArrayLike, length: int) -> npt.NDArray[np.bool_]:
        """The verdict from each window's count of frames above ``frame_threshold``
        (``Windows.frames_above`` of a ``Windower(frame_threshold=...)``, which counts
        them in the same pass that normalizes the window) out of ``length`` frames:
        ``bool [N]``, equal to :meth:`in_contact` of those windows."""
        out: npt.NDArray[np.bool_] = np.asarray(above) / length >= self.min_fraction
        return out

    def in_contact_count(self, above: int, length: int) -> bool:
        """:meth:`in_contact_counts` of one window (plain Python: the same float64
        division and comparison)."""
        return above / length >= self.min_fraction

    @classmethod
    def fit_windows(
        cls,
        x: npt.NDArray[np.float32],
        *,
        percentile: float = PERCENTILE,
        margin: float = MARGIN,
        min_fraction: float = MIN_FRACTION,
        source: str = "",
    ) -> ContactGate:
        """Fit on normalized training windows ``x: [N, L, T]`` (steady contact only).

        ``frame_threshold = p − margin · (median − p)``, ``p`` the ``percentile``-th
        percentile of the per-frame statistic over all frames of ``x``.
        """
        if x.ndim != 3 or x.shape[0] == 0 or x.shape[1] == 0:
            raise ConfigError(f"need normalized windows [N>0, L, T], got shape {list(x.shape)}")
        if not (0.0 <= percentile < 50.0 and margin >= 0.0):
            raise ConfigError(f"bad percentile {percentile} / margin {margin}")
        stat = x.mean(axis=-1, dtype=np.float64).ravel()
        low = float(np.percentile(stat, percentile))
        mid = float(np.median(stat))
        threshold = low - margin * (mid - low)
        fit = {
            "windows": int(x.shape[0]),
            "frames": int(stat.size),
            "percentile": percentile,
            "margin": margin,
            "low": round(low, 6),
            "median": round(mid, 6),
            "source": source,
        }
        gate = cls(frame_threshold=round(threshold, 6), min_fraction=min_fraction)
        passed = float(gate.in_contact(x.astype(np.float32, copy=False)).mean())
        # Recorded so that a bundle shows how much steady contact its own gate lets through.
        fit["train_windows_in_contact"] = round(passed, 6)
        return replace(gate, fit=fit)
