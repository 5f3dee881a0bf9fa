"""Drift: the normalizer (and gate) refitted to a new skin from a recording of known classes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from recal_fixtures import class_windows
from runtime_bundles import make_metadata, model_bytes

from tactedge.errors import RecalibrationError
from tactedge.recalibrate import Options, Shots, recalibrate
from tactedge.runtime.bundle import Bundle

LABELS = ["oak", "felt", "steel", "foam"]


def _parent_with_memory() -> bytes:
    base = model_bytes(make_metadata(dim=8, classes=3))
    return recalibrate(base, class_windows(LABELS, 4, noise=8.0), Options(mode="fresh")).data


def _new_skin(shots: Shots, gain: np.ndarray, offset: np.ndarray) -> Shots:
    raw = np.clip(np.rint(shots.raw.astype(np.float64) * gain + offset), 0, 255)
    return replace(shots, raw=raw.astype(np.uint8))


def test_offsets_refit_tracks_a_per_taxel_shift() -> None:
    parent = _parent_with_memory()
    old = Bundle.from_bytes(parent).metadata.normalization
    shift = np.linspace(-12, 12, 16)
    rec = _new_skin(class_windows(LABELS[:2], 3, seed=7, noise=8.0), np.ones(16), shift)
    r = recalibrate(parent, rec, Options(mode="replace", drift="offsets", fit_head=False))
    new = r.metadata.normalization
    moved = np.array(new["offset"]) - np.array(old["offset"])
    assert np.allclose(moved, shift, atol=3.0)  # both means from 60-80 noisy frames
    assert new["scale"] == old["scale"]
    assert r.metadata.head == Bundle.from_bytes(parent).metadata.head  # head kept
    assert r.report["shots_accuracy_after"] >= r.report["shots_accuracy_before"]
    Bundle.from_bytes(r.data)


def test_auto_refit_recovers_a_gain_change_from_the_texture_spread() -> None:
    parent = _parent_with_memory()
    old = np.array(Bundle.from_bytes(parent).metadata.normalization["scale"])
    gain = np.linspace(0.8, 1.25, 16)
    rec = _new_skin(class_windows(LABELS, 4, seed=8, noise=8.0), gain, np.zeros(16))
    r = recalibrate(parent, rec, Options(mode="replace", drift="auto", fit_head=False))
    ratio = np.array(r.metadata.normalization["scale"]) / old
    assert np.allclose(ratio, gain, rtol=0.15)
    assert r.report["drift"]["scales_fitted"] == 16


def test_drift_needs_memory_with_levels() -> None:
    base = model_bytes(make_metadata(dim=8, classes=3))
    with pytest.raises(RecalibrationError, match="memory"):
        recalibrate(base, class_windows(["material_0", "material_1"], 2),
                    Options(mode="replace", drift="offsets", fit_head=False))


def test_a_drift_only_bundle_carries_the_memory_for_the_next_days_refit() -> None:
    base = model_bytes(make_metadata(dim=8, classes=3))  # no memory, no head (version 1)
    names = list(Bundle.from_bytes(base).metadata.class_names)
    train = class_windows(names, 4, seed=1, noise=8.0)
    gain = np.linspace(0.85, 1.2, 16)
    # accept_worse: the tiny graph's random head scores nothing on these shots either way;
    # what is checked is the normalizer each day's refit finds
    opts = Options(mode="replace", drift="auto", fit_head=False, accept_worse=True)
    day1 = _new_skin(class_windows(names[:2], 3, seed=2, noise=8.0), gain, np.linspace(-6, 6, 16))
    r1 = recalibrate(base, day1, opts, memory_from=train)
    assert r1.metadata.class_memory is not None
    day2 = _new_skin(class_windows(names[:2], 3, seed=3, noise=8.0), gain, np.linspace(5, -5, 16))
    r2 = recalibrate(r1.data, day2, opts)  # the next day: the recording alone
    ref = recalibrate(base, day2, opts, memory_from=train)
    for key in ("offset", "scale"):
        assert np.allclose(r2.metadata.normalization[key], ref.metadata.normalization[key],
                           rtol=1e-5, atol=1e-4)
    assert not np.allclose(r2.metadata.normalization["offset"],
                           r1.metadata.normalization["offset"], atol=1.0)  # the day moved
