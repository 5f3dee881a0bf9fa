"""What a bundle carries besides its graph, fitted on the run's training split: the
contact gate (:mod:`tactedge.runtime.contact`), baseline tracking
(:mod:`tactedge.runtime.baseline`) and the class memory (:mod:`tactedge.runtime.memory`).
"""

from __future__ import annotations

import logging
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.data import load_dataset
from tactedge.data.synth import campaign_of, no_contact_level
from tactedge.errors import ConfigError, ExportError
from tactedge.runtime.baseline import ACQUIRE_S, BaselineTracking
from tactedge.runtime.contact import ContactGate
from tactedge.runtime.features import FeatureGraph
from tactedge.runtime.memory import class_memory
from tactedge.runtime.metadata import plain_json

from .prepare import PreparedRun

__all__ = ["baseline_tracking", "class_memory_of", "contact_gate"]

log = logging.getLogger(__name__)


def contact_gate(run: PreparedRun) -> dict[str, Any] | None:
    """The runtime's contact gate (``tactedge.runtime.contact``) fitted on training windows.

    ``run.calib_x`` holds the run's training split (evenly spaced, normalized as on the
    robot) unless ``--calib`` named another dataset; then the gate is left out rather
    than fitted on data the model was not trained on. None too for z-score
    normalization, which removes the signal level the gate reads.
    """
    if run.calib_source != f"{Path(run.data_path).name}:train":
        log.warning("no contact gate: calibration data is not the run's training split")
        return None
    if run.normalizer.mode != "fixed":
        log.warning("no contact gate: it needs fixed-mode normalization")
        return None
    gate = ContactGate.fit_windows(run.calib_x[:, 0], source=run.calib_source)
    return plain_json(gate.to_dict())  # type: ignore[no-any-return]


def baseline_tracking(run: PreparedRun, asked: dict[str, Any] | None, no_baseline: bool,
                      gate: dict[str, Any] | None, geometry: Any) -> dict[str, Any] | None:
    """The bundle's ``"baseline"`` key (:class:`~tactedge.runtime.baseline.BaselineTracking`)
    from ``asked`` (``ExportOptions.baseline``) or the run's config, with its reference
    measured where the spec leaves it out; None when neither asks for tracking, or
    ``no_baseline``."""
    spec = asked if asked is not None else run.config.get("baseline")
    if no_baseline or spec is None:
        return None
    if not isinstance(spec, dict):
        raise ExportError(f"baseline must be an object of tracking parameters, got {spec!r}")
    if gate is None:
        raise ExportError("baseline tracking needs the contact gate (it moves only while the "
                          "gate says no contact), and this export has none")
    spec = {"mode": "track", "acquire_s": ACQUIRE_S, **spec}  # a new bundle calibrates at start
    source = spec.pop("reference_from", None)
    if "reference" not in spec:
        level, fit = _no_contact_level(run, geometry, gate, source)
        spec["reference"] = [round(float(v), 3) for v in level]
        spec["fit"] = {**fit, **spec.get("fit", {})}
    try:
        tracking = BaselineTracking.from_dict(spec)
        tracking.check(geometry.taxels, geometry.rate_hz, geometry.adc_max)
    except ConfigError as exc:
        raise ExportError(f"baseline: {exc}") from exc
    return plain_json(tracking.to_dict())  # type: ignore[no-any-return]


def _no_contact_level(run: PreparedRun, geometry: Any, gate: dict[str, Any], source: Any
                      ) -> tuple[npt.NDArray[np.float64], dict[str, Any]]:
    """Per-taxel no-contact level (raw units) and how it was measured: the median of the
    frames of ``source`` (a dataset) that the gate calls no contact, or, with no source,
    the synthetic skin's level over the training recording (its generator's draws)."""
    if source is not None:
        ds = load_dataset(source)
        frames = np.asarray(ds.samples).reshape(-1, geometry.taxels)
        x = np.asarray(run.normalizer(frames[:, None, :]))[:, 0]  # [n, T] normalized
        idle = frames[x.mean(axis=-1, dtype=np.float32) <= float(gate["frame_threshold"])]
        if idle.shape[0] < geometry.rate_hz:
            raise ExportError(
                f"baseline reference: {Path(str(source)).name} has {idle.shape[0]} frames "
                f"without contact; at least one second ({geometry.rate_hz:g}) is needed")
        level = np.median(idle.astype(np.float64), axis=0)
        return level, {"source": Path(str(source)).name, "frames": int(idle.shape[0]),
                       "statistic": "median of the frames the gate calls no contact"}
    meta = load_dataset(run.data_path).meta  # memory-mapped: the header is what is read
    if meta.get("generator") != "tactedge.data.synth":
        raise ExportError(
            "baseline tracking needs the skin's no-contact level the model was trained at: "
            "give a reference (baseline.reference) or a recording with frames out of "
            "contact (baseline.reference_from / --baseline-reference)")
    level = no_contact_level(geometry=geometry, **campaign_of(meta))
    return level, {"source": f"{Path(run.data_path).name}: the synthetic skin's no-contact "
                             "level over the recording's days"}


def class_memory_of(run: PreparedRun, graph: bytes, meta: Any, encoding: str = "f32"
                    ) -> tuple[dict[str, Any] | None, dict[str, Any]]:
    """The bundle's class memory (``docs/recalibration.md``): per class of the run, the
    mean of the trained head's hidden layer (the features ``tactedge recalibrate`` fits
    on by default) over the whole training split under the final graph, their pooled
    within-class spread, and each class's normalized level and texture spread per taxel.
    ``(memory, what the report says of it)``; no memory when a class has no training
    window (said in the report)."""
    names = tuple(run.config["class_names"])
    if run.train_x is None or run.train_y is None:
        return None, {"written": False, "why": "no labelled training windows"}
    counts = np.bincount(run.train_y, minlength=len(names))
    if (counts == 0).any():
        lacking = [names[c] for c in np.flatnonzero(counts == 0)]
        log.warning("no class memory: no training window of %s", lacking[:3])
        return None, {"written": False, "why": f"no training window of {lacking[:3]}"}
    features = FeatureGraph.of(graph, meta, "hidden")
    memory = replace(class_memory(features(run.train_x), run.train_y, names, run.train_x,
                                  features.tensor), encoding=encoding)
    return memory.to_dict(), {"written": True, "windows": int(run.train_y.size),
                              "features": features.features, "tensor": features.tensor,
                              "dim": features.dim, "encoding": encoding}
