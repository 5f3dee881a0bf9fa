"""Baseline tracking as a bundle asks for it: the ``"baseline"`` key of the metadata.

A skin's no-contact level moves from day to day and within a day (temperature,
creep of the cover, a re-seated connector); a model trained on one day's levels
reads the difference as texture. A bundle that expects its frames tracked says
so under ``"baseline"``::

    "baseline": {"mode": "track",
                 "reference": [T numbers],   # raw units: the no-contact level of training
                 "rate_digits_per_s": 0.5,   # the most the baseline may move in a second
                 "tau_s": 4.0,               # time constant of the slow average
                 "hold_s": 0.5,              # frozen this long after the last contact
                 "band_digits": 12.0,        # a taxel this far above its baseline stays
                 "update_hz": 25.0,          # baseline updates per second (block means)
                 "acquire_s": 0.25,          # optional: the start-up calibration (0: none)
                 "fit": {...}}               # free JSON: how the reference was measured

The runtime (:class:`~tactedge.preprocess.BaselineTracker`, C core and numpy twin)
hands the windower each frame minus its taxels' drift, ``baseline - reference``:
the frame as it would read on the day the model was trained. The tracker starts
at the reference (drift 0: a fresh tracker changes nothing) and is reset to it
when the skin resets. With ``acquire_s``, the first untouched blocks after a start
or a reset calibrate it at once (their running mean), as a skin's no-touch
calibration at start does; the slow, rate-bounded tracking follows. A bundle without
the key has no start-up calibration (0). It only moves while the bundle's contact gate says no
contact, so a bundle with tracking must have a gate. An absent key is a bundle
served untracked, exactly as before the key existed.

:func:`track_frames` applies the very same tracker to a recording offline, so that
training and evaluation can see what the runtime hands the model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from tactedge.errors import ConfigError
from tactedge.preprocess import BaselineTracker, Normalizer
from tactedge.runtime.contact import check_fit

if TYPE_CHECKING:
    from tactedge.preprocess.baseline_reference import BaselineTracker

__all__ = ["ACQUIRE_S", "DEFAULTS", "MODES", "BaselineTracking", "make_tracker",
           "track_frames"]

MODES = ("track",)
#: Defaults chosen for the 8-bit skin at 750 Hz (docs/runtime.md, "Baseline tracking"):
#: a 5-digit step is absorbed in ~12 s of no contact; a contact never moves it.
DEFAULTS: dict[str, float] = {
    "rate_digits_per_s": 0.5,
    "tau_s": 4.0,
    "hold_s": 0.5,
    "band_digits": 12.0,
    "update_hz": 25.0,
}
#: The start-up calibration new bundles get (``scripts/build_default_model.py``): a bundle
#: without the key has none, as before the key existed.
ACQUIRE_S = 0.25
_KEYS = frozenset({"mode", "reference", *DEFAULTS, "acquire_s", "fit"})


def _number(name: str, value: object, *, minimum: float = 0.0, strict: bool = True) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"baseline {name} must be a finite number, got {value!r}")
    if value < minimum or (strict and value == minimum):
        op = ">" if strict else ">="
        raise ConfigError(f"baseline {name} must be {op} {minimum:g}, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class BaselineTracking:
    """The tracker's parameters as a bundle stores them (see the module docstring).

    ``reference`` is in raw sensor units, one value per taxel (row-major)."""

    reference: tuple[float, ...]
    rate_digits_per_s: float = DEFAULTS["rate_digits_per_s"]
    tau_s: float = DEFAULTS["tau_s"]
    hold_s: float = DEFAULTS["hold_s"]
    band_digits: float = DEFAULTS["band_digits"]
    update_hz: float = DEFAULTS["update_hz"]
    mode: str = "track"
    fit: dict[str, Any] = field(default_factory=dict)
    acquire_s: float = 0.0  # the start-up calibration's seconds of no contact; 0: none

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"baseline mode must be one of {list(MODES)}, got {self.mode!r}")
        ref = self.reference
        if not isinstance(ref, tuple) or not ref:
            raise ConfigError("baseline reference must be a non-empty list (one value per taxel)")
        for v in ref:
            _number("reference values", v, minimum=-math.inf)
        _number("rate_digits_per_s", self.rate_digits_per_s)
        _number("tau_s", self.tau_s)
        _number("hold_s", self.hold_s, strict=False)
        _number("band_digits", self.band_digits)
        _number("update_hz", self.update_hz)
        _number("acquire_s", self.acquire_s, strict=False)
        check_fit("baseline", self.fit)

    @property
    def taxels(self) -> int:
        return len(self.reference)

    def check(self, taxels: int, rate_hz: float, adc_max: int) -> None:
        """:class:`ConfigError` unless this tracking fits a skin of ``taxels`` taxels at
        ``rate_hz`` with values ``0..adc_max``."""
        if self.taxels != taxels:
            raise ConfigError(
                f"baseline reference has {self.taxels} values, the skin {taxels} taxels"
            )
        if not all(0.0 <= v <= adc_max for v in self.reference):
            raise ConfigError(f"baseline reference values must lie within 0..{adc_max} (raw units)")
        if self.update_hz > rate_hz:
            raise ConfigError(
                f"baseline update_hz {self.update_hz:g} exceeds the frame rate {rate_hz:g} Hz"
            )

    def block_frames(self, rate_hz: float) -> int:
        """Frames per baseline update at ``rate_hz``."""
        return max(1, round(rate_hz / self.update_hz))

    # -- JSON ------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        return {
            "mode": self.mode,
            "reference": [float(v) for v in self.reference],
            "rate_digits_per_s": self.rate_digits_per_s,
            "tau_s": self.tau_s,
            "hold_s": self.hold_s,
            "band_digits": self.band_digits,
            "update_hz": self.update_hz,
            **({"acquire_s": self.acquire_s} if self.acquire_s else {}),
            "fit": self.fit,
        }

    @classmethod
    def from_dict(cls, d: Any) -> BaselineTracking:
        """Strict: :class:`ConfigError` naming a missing, unknown or bad field. Parameters
        other than ``mode`` and ``reference`` may be left out (:data:`DEFAULTS`)."""
        if not isinstance(d, dict):
            raise ConfigError(f"baseline must be an object, got {d!r}")
        missing = sorted({"mode", "reference"} - d.keys())
        if missing:
            raise ConfigError(f"baseline lacks {missing}")
        unknown = sorted(d.keys() - _KEYS)
        if unknown:
            raise ConfigError(f"baseline has unknown fields {unknown}")
        ref = d["reference"]
        if not isinstance(ref, list):
            raise ConfigError("baseline reference must be a list of numbers (one per taxel)")
        p = {k: d.get(k, v) for k, v in DEFAULTS.items()}
        return cls(reference=tuple(ref), mode=d["mode"], fit=d.get("fit", {}),
                   rate_digits_per_s=p["rate_digits_per_s"], tau_s=p["tau_s"],
                   hold_s=p["hold_s"], band_digits=p["band_digits"], update_hz=p["update_hz"],
                   acquire_s=d.get("acquire_s", 0.0))

    @classmethod
    def from_levels(cls, levels: npt.ArrayLike, fit: dict[str, Any] | None = None,
                    **params: float) -> BaselineTracking:
        """Tracking with ``reference`` = ``levels`` (per-taxel no-contact levels) rounded
        to 1/1000 of a digit, other parameters from ``params`` or :data:`DEFAULTS`."""
        ref = np.asarray(levels, dtype=np.float64).ravel()
        unknown = sorted(set(params) - set(DEFAULTS) - {"acquire_s"})
        if unknown:
            raise ConfigError(f"unknown baseline parameters {unknown}")
        p = {**DEFAULTS, **params}
        return cls(reference=tuple(round(float(v), 3) for v in ref), fit=fit or {},
                   rate_digits_per_s=p["rate_digits_per_s"], tau_s=p["tau_s"],
                   hold_s=p["hold_s"], band_digits=p["band_digits"], update_hz=p["update_hz"],
                   acquire_s=params.get("acquire_s", 0.0))


def track_frames(
    frames: npt.ArrayLike,
    tracking: BaselineTracking,
    normalization: dict[str, Any],
    frame_threshold: float,
    rate_hz: float,
    *,
    resets: npt.ArrayLike | None = None,
    tracker: BaselineTracker | None = None,
) -> npt.NDArray[np.float32]:
    """Run the runtime's baseline tracker over a continuous recording offline.

    ``frames: [n, T]`` raw units in time order (a recording, a rendered stream of
    sweeps with their idle gaps) → ``[n, T] float32``: each frame minus its taxels'
    drift at that frame, what :meth:`Classifier.stream` windows, bit for bit
    (``frames - result`` is the drift frame by frame). ``normalization`` and
    ``frame_threshold``: the bundle's (``BundleMetadata.normalization``, its contact
    gate's threshold); ``resets``: frame indices at which the skin reset (the tracker
    restarts at the reference there, as the stream does on a device reset).
    ``tracker``: continue that tracker (e.g. across the files of one day) instead of a
    fresh one; it is left in the state the recording ends in.

    A dataset of windows cut from the middle of contact (``tactedge data synth``)
    holds no no-contact frames: the tracker stays frozen on it and changes nothing,
    as it would on a robot whose skin is never left untouched.
    """
    x = np.asarray(frames)
    if x.ndim != 2:
        raise ConfigError(f"frames must be [n, T], got shape {list(x.shape)}")
    tr = tracker if tracker is not None else make_tracker(
        tracking, normalization, frame_threshold, rate_hz)
    cuts = np.unique(np.asarray(resets if resets is not None else [], np.int64))
    if cuts.size and (cuts[0] < 0 or cuts[-1] > x.shape[0]):
        raise ConfigError(f"resets must be frame indices within 0..{x.shape[0]}")
    out = np.empty(x.shape, np.float32)
    bounds = [0, *cuts.tolist(), x.shape[0]]
    for k, (a, b) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
        if k > 0:
            tr.reset()
        if b > a:
            out[a:b] = tr.push(x[a:b])
    return out


def make_tracker(
    tracking: BaselineTracking, normalization: dict[str, Any], frame_threshold: float,
    rate_hz: float,
) -> BaselineTracker:
    """The runtime's tracker (C core when built) for a bundle's ``tracking``, its
    ``normalization`` (fixed mode: offset and scale) and its gate's ``frame_threshold``,
    at ``rate_hz`` frames per second."""

    norm = Normalizer.from_dict(normalization)
    if norm.mode != "fixed":
        raise ConfigError("baseline tracking needs fixed-mode normalization (the gate's level)")
    tracking.check(norm.taxels, rate_hz, 2**31)
    return BaselineTracker(
        tracking.reference,
        offset=norm.offset,
        inv_scale=norm.inv_scale,
        frame_threshold=frame_threshold,
        rate_hz=rate_hz,
        rate_digits_per_s=tracking.rate_digits_per_s,
        tau_s=tracking.tau_s,
        hold_s=tracking.hold_s,
        band_digits=tracking.band_digits,
        update_hz=tracking.update_hz,
        acquire_s=tracking.acquire_s,
    )
