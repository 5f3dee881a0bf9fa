"""The technician's labelled touches ("shots") and the checks each one must pass.

A shot is one raw window ``[L, T]`` in sensor units with a label. Before any
fitting, every shot is checked: finite values (a NaN is refused, the sample
named), in contact for the whole window (the bundle's contact gate, every
frame), not saturated, and not a near-duplicate of the previous shot (the same
touch recorded twice teaches nothing and hides a stuck source).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.errors import ShotError
from tactedge.runtime.contact import ContactGate

__all__ = ["DUPLICATE_CORR", "SATURATED_FRACTION", "Shots", "problems"]

# More than this fraction of a window's values at the ADC maximum: a hard press, refused.
SATURATED_FRACTION = 0.01
# Correlation (after removing each taxel's mean) above which two windows are one touch.
DUPLICATE_CORR = 0.999
# "In contact for the whole window": this fraction of its frames above the gate threshold.
WHOLE_WINDOW = 0.99


@dataclass(frozen=True, eq=False)
class Shots:
    """``raw: [N, L, T]`` sensor units; ``labels[i]`` names sample ``i``."""

    raw: npt.NDArray[Any]
    labels: tuple[str, ...]
    source: str = ""

    def __post_init__(self) -> None:
        if self.raw.ndim != 3 or self.raw.shape[0] != len(self.labels) or not self.labels:
            raise ShotError(
                f"need raw windows [N, L, T] and N labels, got {list(self.raw.shape)} "
                f"and {len(self.labels)} labels"
            )
        if not all(isinstance(s, str) and s for s in self.labels):
            raise ShotError("every shot needs a non-empty label")

    @classmethod
    def from_dataset(cls, ds: Any, source: str = "") -> Shots:
        """A labelled :class:`tactedge.data.Dataset` (e.g. from ``tactedge record``)."""
        labels = np.asarray(ds.labels)
        if (labels < 0).any():
            i = int(np.flatnonzero(labels < 0)[0])
            raise ShotError(f"sample {i} of {source or 'the dataset'} is unlabelled")
        names = tuple(ds.class_names)
        raw = np.asarray(ds.samples)
        raw = raw.reshape(raw.shape[0], raw.shape[1], -1)
        return cls(raw=raw, labels=tuple(names[int(k)] for k in labels), source=source)

    def __len__(self) -> int:
        return len(self.labels)

    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for s in self.labels:
            out[s] = out.get(s, 0) + 1
        return out

    def digest(self) -> str:
        """SHA-256 over the windows' bytes, shape, dtype and labels (lineage names them so)."""
        h = hashlib.sha256()
        a = np.ascontiguousarray(self.raw)
        h.update(json.dumps([list(a.shape), a.dtype.str, list(self.labels)]).encode())
        h.update(a.tobytes())
        return h.hexdigest()

    def describe(self, i: int) -> str:
        return f"sample {i} ({self.labels[i]!r})"

    def refuse_nonfinite(self) -> None:
        """:class:`ShotError` naming the first sample holding NaN or ±Inf."""
        a = self.raw
        if a.dtype.kind != "f":
            return
        bad = ~np.isfinite(a).all(axis=(1, 2))
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            step, taxel = (int(v[0]) for v in np.nonzero(~np.isfinite(a[i])))
            raise ShotError(
                f"{self.describe(i)} holds a non-finite value (step {step}, taxel {taxel}); "
                "record it again"
            )


def problems(
    raw: npt.NDArray[Any],
    normalized: npt.NDArray[np.float32],
    gate: ContactGate | None,
    adc_max: int | None,
    previous: npt.NDArray[Any] | None = None,
) -> list[str]:
    """What is wrong with one shot ``raw: [L, T]`` (empty: nothing). ``normalized`` is
    the bundle's normalization of it; ``previous`` the last accepted shot."""
    out: list[str] = []
    if raw.dtype.kind == "f" and not np.isfinite(raw).all():
        return ["holds non-finite values (NaN or Inf)"]
    if adc_max is not None:
        frac = float((raw >= adc_max).mean())
        if frac > SATURATED_FRACTION:
            out.append(f"saturated ({frac:.1%} of values at the ADC maximum {adc_max})")
    if gate is not None:
        above = float((gate.frame_statistic(normalized[None])[0] > gate.frame_threshold).mean())
        if above < WHOLE_WINDOW:
            out.append(f"not in contact for the whole window ({above:.0%} of frames)")
    if previous is not None and previous.shape == raw.shape:
        a = raw.astype(np.float64) - raw.mean(axis=0)
        b = previous.astype(np.float64) - previous.mean(axis=0)
        den = float(np.sqrt((a * a).sum() * (b * b).sum()))
        same = bool(np.array_equal(raw, previous))
        if same or (den > 0 and float((a * b).sum()) / den > DUPLICATE_CORR):
            out.append("a near-duplicate of the previous touch")
    return out
