"""The study's splits: fixed test set, pretrain/downstream ratios, 85/15, stratified, seeded."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tactedge.data.splits import SPLITS, Splits, make_splits
from tactedge.errors import ConfigError, DatasetError

TACTMAT = np.repeat(np.arange(36), 100)


@pytest.mark.parametrize(
    ("name", "per_class"),
    [("full", (0, 76, 14)), ("50/50", (45, 38, 7)), ("80/20", (72, 15, 3)),
     ("95/5", (85, 4, 1))],
)
def test_study_sizes_on_tactmat(name: str, per_class: tuple[int, int, int]) -> None:
    sp = make_splits(TACTMAT, name, seed=0)
    for part, want in zip(("pretrain", "train", "val"), per_class, strict=True):
        counts = np.bincount(TACTMAT[getattr(sp, part)], minlength=36)
        assert (counts == want).all(), (part, counts)
    assert (np.bincount(TACTMAT[sp.test], minlength=36) == 10).all()
    everything = np.concatenate(list(sp.parts().values()))
    assert np.array_equal(np.sort(everything), np.arange(TACTMAT.size))


def test_test_set_is_fixed_across_split_names_and_seeded() -> None:
    tests = {n: make_splits(TACTMAT, n, seed=4).test for n in SPLITS}
    first = tests["full"]
    assert all(np.array_equal(first, t) for t in tests.values())
    assert not np.array_equal(first, make_splits(TACTMAT, "full", seed=5).test)
    assert make_splits(TACTMAT, "95/5", 4) == make_splits(TACTMAT, "95/5", 4)


def test_json_round_trip() -> None:
    sp = make_splits(TACTMAT, "80/20", seed=2)
    doc = json.loads(json.dumps(sp.to_dict()))
    back = Splits.from_dict(doc)
    assert back == sp and back.name == "80/20" and back.seed == 2
    back.check_fits(TACTMAT.size)
    with pytest.raises(DatasetError, match="indexes sample"):
        back.check_fits(100)
    with pytest.raises(DatasetError, match="not a tactedge split"):
        Splits.from_dict({"name": "full"})
    doc["train"] = doc["train"] + doc["test"][:1]
    with pytest.raises(DatasetError, match="overlap"):
        Splits.from_dict(doc)


def test_unlabelled_samples_go_to_pretraining() -> None:
    labels = np.concatenate([np.repeat(np.arange(3), 12), np.full(7, -1)])
    sp = make_splits(labels, "full", 0)
    assert set(np.flatnonzero(labels == -1)) <= set(sp.pretrain)
    assert (labels[sp.train] >= 0).all() and (labels[sp.test] >= 0).all()


def test_bad_input() -> None:
    with pytest.raises(ConfigError, match="unknown split"):
        make_splits(TACTMAT, "70/30", 0)
    with pytest.raises(DatasetError, match="class 1 has 0 samples.*empty class"):
        make_splits(np.repeat([0, 2], 20), "full", 0)
    with pytest.raises(DatasetError, match="class 0 has 10 samples"):
        make_splits(np.zeros(10, np.int64), "full", 0)
    with pytest.raises(DatasetError, match="out of range"):
        make_splits(np.array([0, -3]), "full", 0)
    with pytest.raises(DatasetError, match="out of range"):
        make_splits(np.repeat([0, 1], 20), "full", 0, n_classes=1)
    with pytest.raises(DatasetError, match="no labelled samples"):
        make_splits(np.full(30, -1), "full", 0)
    with pytest.raises(DatasetError, match="integer"):
        make_splits(np.zeros(30), "full", 0)
    with pytest.raises(DatasetError, match="class 3 has 0"):
        make_splits(np.repeat(np.arange(3), 20), "full", 0, n_classes=4)


@given(
    counts=st.lists(st.integers(11, 40), min_size=1, max_size=6),
    name=st.sampled_from(sorted(SPLITS)),
    seed=st.integers(0, 2**31),
)
def test_partition_properties(counts: list[int], name: str, seed: int) -> None:
    labels = np.repeat(np.arange(len(counts)), counts)
    sp = make_splits(labels, name, seed)
    everything = np.concatenate(list(sp.parts().values()))
    assert np.array_equal(np.sort(everything), np.arange(labels.size))  # a partition
    for c, n in enumerate(counts):
        assert (labels[sp.test] == c).sum() == 10
        assert (labels[sp.train] == c).sum() >= 1  # every class can be trained on
        down = (labels[sp.train] == c).sum() + (labels[sp.val] == c).sum()
        assert abs(down - (n - 10) * SPLITS[name]) <= 1
