"""The study's splits: a fixed test set, then pretrain / downstream, then train / validation.

Per class, seeded and stratified:

1. ``test``: a fixed ``test_per_class`` (10) samples of every class. It depends on
   the seed only, not on the split name, so every split of one seed is scored on
   the same test set.
2. The rest splits into pretraining / downstream at 50/50, 80/20 or 95/5
   (``"full"``: no pretraining part, everything is downstream).
3. Downstream splits 85 % ``train`` / 15 % ``val``.

Counts are rounded per class (half away from zero) with at least one training
sample per class; on TactMat (90 left per class) 95/5 gives 5 downstream
samples per class, 4 of them for training. Unlabelled samples (label -1)
cannot be tested or fine-tuned on: they all go to ``pretrain``.

Those splits mix recording days between train and test: their test accuracy is a
*same-day* figure. :func:`make_group_splits` holds out whole groups instead — the
values of one provenance key (the synthetic skin's ``day``, TactMat's ``session``, a
user's own recording key) — so its test accuracy is what a robot sees on a day (or
session) the model never saw. A key shared by several classes (a day holds every
material) is held out for all classes at once; a key private to one class (a TactMat
session holds one material) is held out class by class. About ``GROUP_TEST`` of the
groups are tested, ``GROUP_VAL`` validate (both at least one where there are three
groups or more; with two, there is no validation set and the split says so), the rest
train.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.errors import ConfigError, DatasetError

__all__ = ["GROUP_PREFIX", "SPLITS", "Splits", "make_group_splits", "make_splits", "split_kind",
           "test_indices_from_provenance"]

# split name -> fraction of the non-test samples that is downstream (labelled)
SPLITS: dict[str, float] = {"50/50": 0.5, "80/20": 0.2, "95/5": 0.05, "full": 1.0}
VAL_FRACTION = 0.15
TEST_PER_CLASS = 10
FORMAT = "tactedge-split/1"
GROUP_PREFIX = "held-out:"  # a group split's name: "held-out:day"
GROUP_TEST = 0.2
GROUP_VAL = 0.15


def _round(x: float) -> int:
    return int(math.floor(x + 0.5))


@dataclass(frozen=True, eq=False)
class Splits:
    """Index arrays into one dataset (int64, sorted); ``name`` and ``seed`` say how they came."""

    test: npt.NDArray[np.int64]
    pretrain: npt.NDArray[np.int64]
    train: npt.NDArray[np.int64]
    val: npt.NDArray[np.int64]
    name: str
    seed: int

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Splits):
            return NotImplemented
        return self.to_dict() == other.to_dict()

    def parts(self) -> dict[str, npt.NDArray[np.int64]]:
        return {"test": self.test, "pretrain": self.pretrain, "train": self.train,
                "val": self.val}

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serializable document (``split.json`` in a run directory)."""
        d: dict[str, Any] = {"format": FORMAT, "name": self.name, "seed": self.seed}
        for k, v in self.parts().items():
            d[k] = [int(i) for i in v]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Splits:
        if d.get("format") != FORMAT:
            raise DatasetError(f"not a tactedge split (format {d.get('format')!r})")
        try:
            parts = {k: np.asarray(d[k], dtype=np.int64).reshape(-1)
                     for k in ("test", "pretrain", "train", "val")}
            out = cls(name=str(d["name"]), seed=int(d["seed"]), **parts)
        except (KeyError, TypeError, ValueError) as exc:
            raise DatasetError(f"broken split document: {exc}") from exc
        allidx = np.concatenate(list(parts.values()))
        if allidx.size and (allidx.min() < 0 or np.unique(allidx).size != allidx.size):
            raise DatasetError("split parts overlap or hold negative indices")
        return out

    def check_fits(self, n: int) -> None:
        """Raise :class:`DatasetError` if an index is outside a dataset of ``n`` samples."""
        for k, v in self.parts().items():
            if v.size and v.max() >= n:
                raise DatasetError(f"split part {k!r} indexes sample {v.max()} of only {n}")


def make_splits(labels: npt.ArrayLike, split: str = "full", seed: int = 0, *,
                test_per_class: int = TEST_PER_CLASS, n_classes: int | None = None) -> Splits:
    """Stratified, seeded splits of ``labels: [N]`` (see the module docstring).

    ``n_classes`` (default: ``max(label) + 1``) lets an empty class be detected:
    every class must hold more than ``test_per_class`` samples.
    """
    if split not in SPLITS:
        raise ConfigError(f"unknown split {split!r}; choose one of {sorted(SPLITS)}")
    if test_per_class < 0:
        raise ConfigError(f"test_per_class must be >= 0, got {test_per_class}")
    lab = np.asarray(labels)
    if lab.ndim != 1 or lab.dtype.kind not in "iu":
        raise DatasetError(f"labels must be a 1-D integer array, got {lab.dtype} {lab.shape}")
    lab = lab.astype(np.int64)
    if lab.size and lab.min() < -1:
        raise DatasetError(f"label {int(lab.min())} is out of range (-1 means unlabelled)")
    k = int(lab.max()) + 1 if n_classes is None and lab.size else int(n_classes or 0)
    if lab.size and lab.max() >= k:
        raise DatasetError(f"label {int(lab.max())} is out of range for {k} classes")
    if k == 0:
        raise DatasetError("no labelled samples: nothing to split (pretraining corpus?)")
    down_frac = SPLITS[split]
    # One generator for the test draw (independent of the split name), one for the rest.
    rng_test = np.random.default_rng([seed, 0])
    rng_rest = np.random.default_rng([seed, 1, int(down_frac * 1000)])
    parts: dict[str, list[npt.NDArray[np.int64]]] = {p: [] for p in ("test", "pretrain",
                                                                       "train", "val")}
    for c in range(k):
        idx = np.flatnonzero(lab == c)
        if idx.size <= test_per_class:
            raise DatasetError(
                f"class {c} has {idx.size} samples; the fixed test set takes {test_per_class} "
                "per class and at least one more is needed for training"
                + (" (empty class)" if idx.size == 0 else "")
            )
        idx = rng_test.permutation(idx)
        parts["test"].append(idx[:test_per_class])
        rest = rng_rest.permutation(idx[test_per_class:])
        n_down = max(1, min(rest.size, _round(rest.size * down_frac)))
        down, pre = rest[:n_down], rest[n_down:]
        n_val = min(n_down - 1, _round(n_down * VAL_FRACTION))
        parts["val"].append(down[:n_val])
        parts["train"].append(down[n_val:])
        parts["pretrain"].append(pre)
    parts["pretrain"].append(np.flatnonzero(lab == -1))
    out = {p: np.sort(np.concatenate(v)).astype(np.int64) for p, v in parts.items()}
    return Splits(name=split, seed=int(seed), **out)


def split_kind(name: str) -> str:
    """What a split's test accuracy measures: ``"new-day"`` for a held-out-groups split
    (``held-out:KEY``), ``"same-day"`` for the study's splits (days mixed)."""
    return "new-day" if name.startswith(GROUP_PREFIX) else "same-day"


def _group_counts(n: int) -> tuple[int, int]:
    """(test, val) groups out of ``n``: at least one train and one test group."""
    if n < 2:
        return 0, 0
    n_test = max(1, _round(n * GROUP_TEST))
    n_val = max(1 if n >= 3 else 0, _round(n * GROUP_VAL))
    n_val = min(n_val, n - n_test - 1)
    return n_test, n_val


def make_group_splits(labels: npt.ArrayLike, groups: npt.ArrayLike, key: str, seed: int = 0, *,
                      n_classes: int | None = None) -> Splits:
    """Whole groups (``groups[i]``: sample ``i``'s value of provenance key ``key``) held
    out for test and validation (see the module docstring); seeded, deterministic."""
    lab = np.asarray(labels)
    if lab.ndim != 1 or lab.dtype.kind not in "iu":
        raise DatasetError(f"labels must be a 1-D integer array, got {lab.dtype} {lab.shape}")
    lab = lab.astype(np.int64)
    grp = np.asarray(groups)
    if grp.shape != lab.shape:
        raise DatasetError(f"provenance {key!r} has {grp.shape[0] if grp.ndim else 0} values "
                           f"for {lab.size} samples")
    k = int(lab.max()) + 1 if n_classes is None and lab.size else int(n_classes or 0)
    if k == 0 or not (lab >= 0).any():
        raise DatasetError("no labelled samples: nothing to split (pretraining corpus?)")
    _, gid = np.unique(grp.astype(str), return_inverse=True)
    gid = gid.astype(np.int64).reshape(-1)
    labelled = lab >= 0
    shared = any(np.unique(lab[labelled & (gid == g)]).size > 1 for g in np.unique(gid[labelled]))
    rng = np.random.default_rng([seed, 2])
    role = np.full(lab.size, -1, np.int64)  # 0 test, 1 val, 2 train
    units = [np.flatnonzero(labelled)] if shared else [
        np.flatnonzero(lab == c) for c in range(k)]
    for idx in units:
        g = np.unique(gid[idx])
        n_test, n_val = _group_counts(g.size)
        if n_test == 0:
            what = "the dataset" if shared else f"class {int(lab[idx[0]]) if idx.size else '?'}"
            raise DatasetError(f"{what} has {g.size} value(s) of provenance {key!r}: holding "
                               f"out whole {key}s needs at least 2")
        order = rng.permutation(g)
        r = np.full(int(gid.max()) + 1, 2, np.int64)
        r[order[:n_test]], r[order[n_test:n_test + n_val]] = 0, 1
        role[idx] = r[gid[idx]]
    parts = {"test": np.flatnonzero(role == 0), "val": np.flatnonzero(role == 1),
             "train": np.flatnonzero(role == 2), "pretrain": np.flatnonzero(lab == -1)}
    for part in ("test", "train"):
        missing = sorted(set(range(k)) - set(lab[parts[part]].tolist()))
        if missing:
            raise DatasetError(f"holding out whole {key}s leaves {len(missing)} class(es) with "
                               f"no {part} sample (e.g. class {missing[0]}): another key?")
    return Splits(name=GROUP_PREFIX + key, seed=int(seed),
                  **{p: v.astype(np.int64) for p, v in parts.items()})


def test_indices_from_provenance(prov: dict[str, Any], labels: npt.NDArray[np.int64],
                                 k: int, groups: dict[str, npt.NDArray[Any]]
                                 ) -> tuple[npt.NDArray[np.int64], str, int]:
    """The test indices of the split a bundle's provenance records, rebuilt on ``labels``
    (and ``groups``, the dataset's provenance arrays, for a held-out-group split):
    ``(test, split name, seed)``; :class:`DatasetError` when it names no usable split."""

    split = prov.get("split")
    # The split's own seed when the bundle records it, else the training seed (the same
    # number for runs written by ``tactedge train``).
    seed = prov.get("split_seed")
    if seed is None:
        seed = prov.get("seed", 0)
    if isinstance(split, dict):
        if "test" in split:
            return np.asarray(split["test"], dtype=np.int64), str(split.get("name", "?")), int(
                split.get("seed", seed)
            )
        name, seed = split.get("name"), split.get("seed", seed)
    else:
        name = split
    if not isinstance(name, str) or not isinstance(seed, int):
        raise DatasetError(f"the bundle's provenance names no usable split: {split!r}")
    if name.startswith(GROUP_PREFIX):
        key = name[len(GROUP_PREFIX):]
        if key not in groups:
            raise DatasetError(f"the bundle's split holds out {key!r}, which the dataset lacks")
        return make_group_splits(labels, groups[key], key, seed, n_classes=k).test, name, seed
    splits = make_splits(labels, name, seed, n_classes=k)
    return splits.test, name, seed
