"""The drift benchmark's splits and oracles: what its figures are read against."""

from __future__ import annotations

import numpy as np
import pytest

from tactedge.bench.recalibration import (
    DRIFT_CLASSES,
    drift_materials,
    drift_split,
    drift_tables,
    oracle_statistics,
    oracle_true_skin,
    same_day_split,
)
from tactedge.data.synth import DAY_CHANGES, skin_gain_offset, synthesize
from tactedge.errors import ConfigError
from tactedge.preprocess import Normalizer

NORM = {"mode": "fixed", "offset": list(np.linspace(30, 60, 16)),
        "scale": list(np.linspace(5, 20, 16)), "clip": 8.0, "adc_max": 255}


def _campaign(per_class: int) -> tuple[np.ndarray, np.ndarray]:
    """Labels and days laid out as synthesize lays them (sessions of 10, 4 days)."""
    labels = np.repeat(np.arange(36), per_class)
    session = np.tile(np.arange(per_class), 36) // 10
    n_sessions = -(-per_class // 10)
    return labels, session * 4 // n_sessions


def test_drift_split_records_day_zero_and_holds_out_later_days() -> None:
    labels, days = _campaign(30)
    shots, held = drift_split(labels, 5)
    assert len(shots) == 5 * DRIFT_CLASSES and not np.intersect1d(shots, held).size
    assert set(labels[shots]) == set(drift_materials().tolist())
    assert set(days[shots]) == {0} and set(days[held]) == {1, 2}
    assert np.array_equal(np.bincount(labels[held]), np.full(36, 14))
    with pytest.raises(ValueError):
        drift_split(labels, 17)  # would reach into the held-out sweeps


def test_same_day_split_keeps_the_recording_and_its_held_out_on_one_day() -> None:
    labels, days = _campaign(40)
    for day in range(4):
        shots, same, other = same_day_split(labels, days, day, 5)
        assert set(days[shots]) == {day} and set(days[same]) == {day}
        assert day not in set(days[other])
        assert not np.intersect1d(shots, np.concatenate([same, other])).size
        assert len(same) == 36 * 5 and len(other) == 3 * 36 * 5
    with pytest.raises(ValueError):
        same_day_split(labels, days, 0, 6)


def test_skin_gain_offset_is_the_skin_synthesize_draws() -> None:
    a = synthesize(2, 2, seed=3, length=64, skin=0).samples.reshape(4, 64, 16).astype(float)
    b = synthesize(2, 2, seed=3, length=64, skin=1).samples.reshape(4, 64, 16).astype(float)
    g0, o0 = skin_gain_offset(16, 0)

    def mapped(skin: int) -> np.ndarray:
        g1, o1 = skin_gain_offset(16, skin)
        return o0 + (b - o1) * (g0 / g1)

    before = np.abs(b - a).mean()
    assert np.abs(mapped(1) - a).mean() < 0.25 * before
    assert np.abs(mapped(2) - a).mean() > 0.5 * before  # another skin's numbers do not fit
    with pytest.raises(ConfigError):
        skin_gain_offset(16, -1)


def test_oracle_true_skin_normalizes_the_new_skin_like_the_old() -> None:
    g0, o0 = skin_gain_offset(16, 0)
    g1, o1 = skin_gain_offset(16, 1)
    old = np.random.default_rng(0).uniform(40, 150, (3, 50, 16))
    new = o1 + (old - o0) * (g1 / g0)  # the same pressure read by the second skin
    n_old = Normalizer.from_dict(NORM)(old.astype(np.float32))
    n_new = Normalizer.from_dict(oracle_true_skin(NORM, 16))(new.astype(np.float32))
    assert np.allclose(n_new, n_old, atol=1e-3)
    assert not np.allclose(Normalizer.from_dict(NORM)(new.astype(np.float32)), n_old, atol=0.1)


def test_oracle_statistics_undoes_a_per_taxel_affine_change() -> None:
    rng = np.random.default_rng(1)
    train = rng.uniform(20, 120, (6, 80, 16))
    gain, shift = rng.uniform(0.8, 1.25, 16), rng.normal(0, 6, 16)
    rec = train * gain + shift
    fitted = oracle_statistics(NORM, train, rec)
    n_old = Normalizer.from_dict(NORM)(train.astype(np.float32))
    n_new = Normalizer.from_dict(fitted)(rec.astype(np.float32))
    assert np.allclose(n_new, n_old, atol=1e-3)
    assert np.allclose(np.array(fitted["scale"]) / np.array(NORM["scale"]), gain)


def test_drift_tables_give_the_share_of_the_loss_against_both_references() -> None:
    result = {
        "base_old_accuracy": 0.8,
        "drift": {"references": {"parent": 0.6, "original_skin_same_touches": 0.7,
                                 "oracle_true_skin": 0.7},
                  "rows": [{"k": 0, "method": "none (parent)", "accuracy": 0.6},
                           {"k": 5, "windows": 45, "seconds_of_touch": 60.0,
                            "method": "offsets+scales", "accuracy": 0.65, "seconds": 1.0}]},
    }
    text = "\n".join(drift_tables(result))
    assert "| 5 | 60.0 | offsets+scales | 65.0 | 25% | 50% | 1.0 |" in text
    assert "| oracle: the true per-taxel gains and offsets | 70.0 | 50% | 100% |" in text


def test_synthesize_without_day_changes_renders_the_same_sweeps() -> None:
    full = synthesize(2, 12, seed=3, length=64).samples.astype(float)
    assert np.array_equal(synthesize(2, 12, seed=3, length=64, day_changes=DAY_CHANGES).samples,
                          full.astype(np.uint8))
    none = synthesize(2, 12, seed=3, length=64, day_changes=()).samples.astype(float)
    no_offsets = synthesize(2, 12, seed=3, length=64,
                            day_changes=("gain", "hardness", "force")).samples.astype(float)
    assert 0 < np.abs(no_offsets - none).mean() < np.abs(full - none).mean()
    # the same sweeps: the days move levels by a few digits, never reshuffle the touches
    assert np.abs(full - none).mean() < 6
    with pytest.raises(ConfigError, match="unknown day changes"):
        synthesize(2, 2, length=64, day_changes=("humidity",))
