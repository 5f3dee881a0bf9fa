"""``bench/recalibration_days.py``: its recordings as a tracking bundle's runtime sees them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from tactedge.bench.recalibration_days import Setup, _dataset
from tactedge.data import synth
from tactedge.geometry import SensorGeometry


def test_a_tracked_recording_reads_at_the_reference(tmp_path: Path) -> None:
    g = SensorGeometry()
    kw: dict[str, Any] = {"materials": 3, "per_class": 12, "seed": 5, "length": 120}
    # the reference of a model trained without day offsets: the skin's own offsets
    ref = synth.no_contact_level(geometry=g, day_changes=(), **kw)
    tracked = _dataset(tmp_path, Setup(reference=ref), "s5", **kw)
    raw = _dataset(tmp_path, Setup(), "s5", **kw)
    assert (tmp_path / "s5-tracked.tds").is_file() and (tmp_path / "s5.tds").is_file()
    without = synth.synthesize(geometry=g, day_changes=("gain", "hardness", "force"), **kw)
    a = np.asarray(tracked.samples, np.float64)
    b = np.asarray(without.samples, np.float64)
    # the same touches with the day's offset taken off: one digit of rounding at most
    assert np.abs(a - b).max() <= 1.0 and np.abs(a - b).mean() < 0.5
    # while the raw recording reads the day's offsets, digits away
    assert np.abs(np.asarray(raw.samples, np.float64) - b).mean() > 1.0
    assert list(tracked.labels) == list(raw.labels)
