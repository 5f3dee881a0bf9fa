"""Drift: refit the bundle's normalizer (and its contact gate) to a new skin or day.

A replaced skin or a new day changes each taxel's offset and gain. The model
only ever sees normalized values ``(raw − offset_t) / scale_t``, so the cure is
to find the offset and scale under which the technician's recording of known
materials looks, taxel by taxel, as those materials looked in training. The
class memory carries each class's mean normalized value per taxel
(``ClassMemory.level [K, T]``); for every taxel the recording's raw class means
``r[k, t]`` are fitted as ``r = offset_t + scale_t · level[k, t]``:

* one recorded class (or classes at nearly the same level): the offset only,
  the scale kept;
* at least :data:`MIN_CLASSES_FOR_SCALE` classes: offset and scale, by least
  squares over the classes (a scale that comes out non-positive or implausible
  is refused for that taxel and its offset refitted alone).

The contact gate is then refitted on the recording under the new normalizer,
by the same rule the export uses (:meth:`ContactGate.fit_windows`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.errors import RecalibrationError, ShotError
from tactedge.recalibrate.options import Options
from tactedge.recalibrate.parent import Parent
from tactedge.recalibrate.shots import WHOLE_WINDOW, Shots
from tactedge.runtime.contact import ContactGate
from tactedge.runtime.head import ClassMemory
from tactedge.runtime.metadata import plain_json

__all__ = ["MIN_CLASSES_FOR_SCALE", "Refit", "refit", "refit_normalization"]

MIN_CLASSES_FOR_SCALE = 3
# A refitted scale outside [1/4, 4] × the old one is not a skin's gain change: keep the old.
_SCALE_RANGE = 4.0
# More than this share of the shots out of contact (as the parent sees them): a drift
# refit would match idle frames to touches, and is refused.
IDLE_SHARE_MAX = 0.5
# A sliding touch's texture: a shot whose temporal spread is under this share of its
# class's in the memory is no touch (idle frames are the sensor's noise only).
TEXTURE_SHARE_MIN = 0.25


def refit_normalization(
    normalization: dict[str, Any],
    raw: npt.NDArray[Any],
    labels: tuple[str, ...],
    memory: ClassMemory,
    scales: bool = True,
    carry_over: bool = True,
    tracked_reference: npt.NDArray[np.float64] | None = None,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(new Normalizer.to_dict(), report)`` from recorded windows ``raw [N, L, T]``.

    ``carry_over``: keep of the offsets' change only what exceeds a recording day's own
    (the memory's ``day_spread``), so that the refit holds on other days too; False
    fits the recording's day exactly (for use that day only).

    ``tracked_reference`` (a tracked bundle's reference, raw units): the runtime hands the
    normalizer every frame as at that reference, so a day's fitted offset would be taken
    off twice. Only the scales are fitted; each offset follows them about the reference,
    ``ref + (new scale / old scale) · (offset − ref)``, and holds on every day."""
    if normalization.get("mode") != "fixed":
        raise RecalibrationError("a drift refit needs fixed-mode normalization")
    if memory.level is None:
        raise RecalibrationError(
            "the bundle's class memory has no taxel levels; give --memory-from a labelled "
            "dataset of the original skin"
        )
    known = [c for c in dict.fromkeys(labels) if c in memory.class_names]
    if not known:
        raise RecalibrationError("none of the recorded classes is in the class memory")
    lab = np.array(labels)
    off = np.asarray(normalization["offset"], np.float64)
    sc = np.asarray(normalization["scale"], np.float64)
    lv = np.stack([memory.level[memory.class_names.index(c)] for c in known]).astype(np.float64)
    r = np.stack([raw[lab == c].astype(np.float64).mean(axis=(0, 1)) for c in known])
    new_sc, fitted_scale = sc.copy(), np.zeros(off.shape[0], bool)
    if scales and memory.spread is not None:
        new_sc, fitted_scale = _refit_scales(raw, lab, known, memory.spread,
                                             memory.class_names, sc)
    shrink = None
    if tracked_reference is not None:
        ref = np.asarray(tracked_reference, np.float64)
        new_off = ref + (new_sc / sc) * (off - ref)
    else:
        new_off = np.mean(r - new_sc * lv, axis=0)
        if carry_over and memory.day_spread is not None:
            new_off, shrink = _carried_over(off, new_off, new_sc, memory.day_spread)
    out = dict(normalization)
    out["offset"] = [float(v) for v in new_off]
    out["scale"] = [float(v) for v in new_sc]
    report = {
        "classes": known,
        "windows": int(np.isin(lab, known).sum()),
        "scales_fitted": int(fitted_scale.sum()),
        "offset_change_mean_abs": float(np.abs(new_off - off).mean()),
        "scale_change_mean_rel": float(np.abs(new_sc / sc - 1).mean()),
        "offset_kept_share": None if shrink is None else round(float(np.mean(shrink)), 4),
        "estimated_for": _estimated_for(shrink is not None, tracked_reference is not None),
    }
    return out, report


def _carried_over(off: npt.NDArray[np.float64], new_off: npt.NDArray[np.float64],
                  new_sc: npt.NDArray[np.float64], day_spread: npt.NDArray[np.float32]
                  ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """``(offsets, the share of the change kept)``. The recording's day moves every taxel
    by its own day offset, which the next day does not share. Empirical Bayes over the
    taxels: of the change seen, the share that exceeds a day's own (the memory's day
    spread) is a lasting one (a replaced or settled skin); the rest is that day's and is
    shrunk away."""
    change = new_off - off  # raw units
    day_var = (day_spread.astype(np.float64) * new_sc) ** 2
    lasting = max(0.0, float(np.mean(change**2 - day_var)))
    shrink = lasting / (lasting + day_var)
    return off + shrink * change, shrink


def _estimated_for(shrunk: bool, tracked: bool) -> str:
    if tracked:
        return ("every day: the bundle tracks its baseline, so the offsets follow the fitted "
                "scales about its reference")
    return "other days (day-to-day spread from the memory)" if shrunk else "the recording's day"


def _refit_scales(raw: npt.NDArray[Any], lab: npt.NDArray[Any], known: list[str],
                  spread: npt.NDArray[np.float32], names: tuple[str, ...],
                  sc: npt.NDArray[np.float64]
                  ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
    """``(scales, which taxels were refitted)``. A gain change scales each taxel's texture
    amplitude: the ratio of the recording's within-window spread to the memory's gives
    the new scale, whatever the offset."""
    sp = np.stack([spread[names.index(c)] for c in known]).astype(np.float64)
    rec = np.stack([raw[lab == c].astype(np.float64).std(axis=1).mean(axis=0)
                    for c in known])
    ratio = np.median(rec / np.maximum(sp * sc, 1e-12), axis=0)
    ok = (ratio > 1 / _SCALE_RANGE) & (ratio < _SCALE_RANGE) & (len(known) >= 1)
    return np.where(ok, sc * ratio, sc), ok


def refit_gate(old: ContactGate | None, x: npt.NDArray[np.float32]) -> ContactGate | None:
    """The gate refitted on the recording ``x [N, L, T]`` (normalized by the new normalizer)."""
    if old is None:
        return None
    return ContactGate.fit_windows(x, min_fraction=old.min_fraction, source="recalibration")


@dataclass(frozen=True, eq=False)
class Refit:
    """The drift step's outcome: the shots ``x [N, L, T]`` under ``normalization``, the
    bundle's ``contact`` gate, and the report (None: no refit was asked for)."""

    x: npt.NDArray[np.float32]
    normalization: dict[str, Any]
    contact: dict[str, Any] | None
    report: dict[str, Any] | None


def refit(parent: Parent, shots: Shots, x_parent: npt.NDArray[np.float32],
          memory: ClassMemory | None, options: Options) -> Refit:
    """The drift step: the parent's normalizer and gate, or (``options.drift``) both
    refitted on the shots; ``x_parent``: the shots as the parent normalizes them."""
    pmeta = parent.meta
    if options.drift == "none":
        return Refit(x_parent, pmeta.normalization, pmeta.contact, None)
    _refuse_idle(parent, shots, x_parent, memory)
    if memory is None:
        raise RecalibrationError("a drift refit needs class memory (--memory-from)")
    # A tracked parent's runtime removes each day's offset itself, today's included.
    tracking = pmeta.baseline_tracking
    normalization, report = refit_normalization(
        pmeta.normalization, shots.raw, shots.labels, memory, scales=options.drift == "auto",
        carry_over=not options.drift_today,
        tracked_reference=None if tracking is None
        else np.asarray(tracking.reference, np.float64))
    x = parent.normalized(shots, normalization)
    gate = refit_gate(pmeta.contact_gate, x)
    contact = None if gate is None else plain_json(gate.to_dict())
    report["gate_threshold"] = {
        "old": None if pmeta.contact_gate is None else pmeta.contact_gate.frame_threshold,
        "new": None if gate is None else gate.frame_threshold}
    return Refit(x, normalization, contact, report)


def _refuse_idle(parent: Parent, shots: Shots, x: npt.NDArray[np.float32],
                 memory: ClassMemory | None) -> None:
    """Refuse a drift refit on a recording mostly out of contact. The texture's spread
    is the test where the memory has it: unlike the gate's level it does not move with
    the offsets the refit is there to find (a replaced skin's touches pass)."""
    if memory is not None and memory.spread is not None:
        ref = np.array([float(np.median(memory.spread[memory.class_names.index(c)]))
                        if c in memory.class_names else np.nan for c in shots.labels])
        seen = np.median(x.std(axis=1), axis=1)
        in_contact = ~(seen < TEXTURE_SHARE_MIN * ref)  # a class the memory lacks passes
    else:
        gate = parent.meta.contact_gate
        if gate is None:
            return
        stat = gate.frame_statistic(x)  # [N, L]
        in_contact = (stat > gate.frame_threshold).mean(axis=1) >= WHOLE_WINDOW
    idle = 1.0 - float(in_contact.mean())
    if idle > IDLE_SHARE_MAX:
        raise ShotError(
            f"{idle:.0%} of the {len(shots)} shots are not in contact for the whole window "
            "(the bundle's contact gate): a drift refit needs touches, not idle frames — "
            "record with `tactedge record --touches` (docs/recording.md)")
