"""Jittered copies of a new class's shots (``recalibrate --shot-copies``): what they are,
and that no held-out figure counts a shot as evidence of itself through its copies."""

from __future__ import annotations

import numpy as np
import pytest
from recal_fixtures import class_windows
from runtime_bundles import make_metadata, model_bytes

from tactedge.errors import ConfigError
from tactedge.recalibrate import Options, recalibrate
from tactedge.recalibrate.copies import jittered
from tactedge.recalibrate.core import MAX_COPIES
from tactedge.recalibrate.heads import fit_linear_head
from tactedge.recalibrate.heldout import held_out


def _windows(n: int = 6, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = np.zeros((n, 20, 16), np.float32)
    x[:, 5:15, 4:8] = rng.uniform(1.0, 3.0, (n, 1, 4)).astype(np.float32)  # a contact patch
    return x


def test_copies_scale_the_signal_above_the_no_touch_level_and_repeat_exactly() -> None:
    x = _windows()
    out, src = jittered(x, np.array([1, 4]), copies=3, jitter=0.05, seed=7)
    assert out.shape == (6, 20, 16) and src.tolist() == [1, 1, 1, 4, 4, 4]
    # the taxels out of contact stay at their no-touch level: only gain and force move
    assert np.array_equal(out[:, :, 8:], np.zeros_like(out[:, :, 8:]))
    ratio = out[:, 10, 4:8] / x[src][:, 10, 4:8]
    assert np.all(np.abs(np.log(ratio)) < 0.5) and not np.allclose(ratio, 1.0)
    again, _ = jittered(x, np.array([1, 4]), copies=3, jitter=0.05, seed=7)
    other, _ = jittered(x, np.array([1, 4]), copies=3, jitter=0.05, seed=8)
    assert np.array_equal(out, again) and not np.array_equal(out, other)
    clipped, _ = jittered(x * 10, np.array([0]), copies=2, jitter=0.5, seed=1, clip=8.0)
    assert clipped.max() <= 8.0
    none, src0 = jittered(x, np.array([1]), copies=0, jitter=0.05, seed=7)
    assert none.shape == (0, 20, 16) and src0.size == 0


def test_a_shot_is_held_out_with_its_copies() -> None:
    # Labels that carry no information: each shot is its own random point. A held-out
    # shot that kept its near-identical copies in training would be "recognised"
    # almost always; held out together with them it is at chance.
    rng = np.random.default_rng(0)
    k, per, d, copies = 4, 6, 12, 4
    feat = rng.normal(0, 1, (k * per, d))
    y = np.repeat(np.arange(k), per)
    src = np.repeat(np.arange(k * per), copies)
    all_feat = np.concatenate([feat, feat[src] + rng.normal(0, 1e-3, (src.size, d))])
    all_y = np.concatenate([y, y[src]])
    is_shot = np.arange(all_y.size) < k * per
    group = np.concatenate([np.arange(k * per), src])

    def accuracy(g: np.ndarray | None) -> float:
        fit = fit_linear_head(all_feat, all_y, k, k, lam=0.001, holdable=is_shot, group=g)
        pred, how, _ = held_out(fit, all_feat, all_y, k, is_shot, None, g)
        assert how == "leave-one-out"
        return float((pred[is_shot] == y).mean())

    leaky, honest = accuracy(None), accuracy(group)
    assert leaky > 0.9  # what the copies would fake without their group
    assert honest < 0.6  # chance is 0.25


def test_add_copies_the_new_class_shots_only_and_can_be_turned_off() -> None:
    parent = model_bytes(make_metadata(dim=8, classes=3))  # material_0..2
    known = ["material_0", "material_1", "material_2"]
    shots = class_windows(known + ["oak", "felt"], 4)
    r = recalibrate(parent, shots, Options(mode="add"))
    rep = r.report["shot_copies"]
    # only the classes the parent never knew: the others have its head to stand on
    assert rep["classes"] == ["oak", "felt"] and rep["copies"] == 2 * 4 * Options.shot_copies
    assert rep["per_shot"] == Options.shot_copies > 0
    assert r.metadata.class_names == tuple(known) + ("oak", "felt")
    off = recalibrate(parent, shots, Options(mode="add", shot_copies=0))
    assert off.report["shot_copies"]["copies"] == 0 and off.metadata.head != r.metadata.head
    # the same shots, the same head: the copies' draws are seeded
    assert recalibrate(parent, shots, Options(mode="add")).metadata.head == r.metadata.head
    # many new shots share a bounded number of copies: each is paid for in every refit
    many = class_windows([f"new{i}" for i in range(40)], 2)
    big = recalibrate(parent, many, Options(mode="fresh")).report["shot_copies"]
    assert big["copies"] == MAX_COPIES // 80 * 80 and big["per_shot"] == MAX_COPIES // 80
    with pytest.raises(ConfigError, match="shot copies"):
        recalibrate(parent, shots, Options(mode="add", shot_copies=-1))
