"""New-day accuracy: held-out-groups splits, sensor augmentation, eval across files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tactedge.data.prepare import class_difference
from tactedge.data.splits import make_group_splits, make_splits, split_kind
from tactedge.errors import DatasetError


def _days(n_classes: int = 4, per_day: int = 5, days: int = 4) -> tuple[np.ndarray, np.ndarray]:
    labels = np.repeat(np.arange(n_classes), per_day * days)
    day = np.tile(np.repeat(np.arange(days), per_day), n_classes)
    return labels, day


def test_a_shared_key_holds_out_whole_days_for_every_class() -> None:
    labels, day = _days()
    s = make_group_splits(labels, day, "day", seed=0)
    test_days, val_days, train_days = (set(day[p].tolist()) for p in (s.test, s.val, s.train))
    assert len(test_days) == 1 and len(val_days) == 1 and len(train_days) == 2
    assert not (test_days & train_days) and not (val_days & train_days | val_days & test_days)
    assert s.name == "held-out:day" and split_kind(s.name) == "new-day"
    assert split_kind(make_splits(labels, "full", 0).name) == "same-day"
    assert sorted(np.concatenate([s.test, s.val, s.train]).tolist()) == list(range(labels.size))
    # seeded: the same seed draws the same days, the seeds between them other days
    assert make_group_splits(labels, day, "day", seed=0) == s
    assert len({int(day[make_group_splits(labels, day, "day", seed=k).test[0]])
                for k in range(8)}) > 1


def test_a_per_class_key_holds_out_sessions_class_by_class() -> None:
    labels = np.repeat(np.arange(3), 40)
    session = labels * 4 + np.tile(np.repeat(np.arange(4), 10), 3)  # TactMat: a class's own
    s = make_group_splits(labels, session, "session", seed=3)
    for c in range(3):
        parts = [set(session[p][labels[p] == c].tolist()) for p in (s.test, s.val, s.train)]
        assert [len(p) for p in parts] == [1, 1, 2]
        assert not (parts[0] & parts[2]) and not (parts[1] & parts[2])


def test_two_groups_leave_no_validation_set_and_one_group_is_refused() -> None:
    labels, day = _days(days=2)
    s = make_group_splits(labels, day, "day")
    assert s.val.size == 0 and s.test.size and s.train.size
    with pytest.raises(DatasetError, match="at least 2"):
        make_group_splits(labels, np.zeros_like(day), "day")
    with pytest.raises(DatasetError, match="values"):
        make_group_splits(labels, day[:-1], "day")


def test_class_difference_names_what_differs() -> None:
    a = ("cotton", "linen", "denim", "felt", "oak")
    msg = class_difference(a, ("cotton", "linen", "denim", "felt", "steel", "glass"))
    assert "only in the dataset: oak" in msg and "only in the model: steel, glass" in msg
    msg = class_difference(a, ("cotton", "linen", "denim", "oak", "felt"))
    assert "another order: index 3 is 'felt' in the dataset, 'oak' in the model" in msg


# ---- augmentation (torch) ---------------------------------------------------------------


def _augmenter(aug: object, taxels: int = 3) -> object:
    from tactedge.train.augment import SensorAugment

    return SensorAugment(aug, offset=np.full(taxels, 40.0), inv_scale=np.full(taxels, 0.1),  # type: ignore[arg-type]
                         base=np.full(taxels, -2.0), clip=8.0, adc_max=255)


def test_augmentation_is_seeded_per_step_and_off_when_empty() -> None:
    torch = pytest.importorskip("torch")
    from tactedge.train.augment import DAY_SCALE, Augmentation, augment_rng

    x = torch.randn(6, 1, 50, 3)
    aug = _augmenter(DAY_SCALE)
    a = aug(x, augment_rng(1, 2, 3))  # type: ignore[operator]
    assert torch.equal(a, aug(x, augment_rng(1, 2, 3)))  # type: ignore[operator]
    assert not torch.equal(a, aug(x, augment_rng(1, 2, 4)))  # type: ignore[operator]
    assert a.shape == x.shape and not torch.equal(a, x)
    assert _augmenter(Augmentation())(x, augment_rng(1, 2, 3)) is x  # type: ignore[operator]


def test_offset_alone_moves_each_taxel_by_one_constant_in_digits() -> None:
    torch = pytest.importorskip("torch")
    from tactedge.train.augment import Augmentation, augment_rng

    x = torch.zeros(200, 1, 40, 3)  # mid-range, far from any clip
    out = _augmenter(Augmentation(offset=2.5))(x, augment_rng(0, 1, 1))  # type: ignore[operator]
    d = out - x
    assert torch.allclose(d, d[:, :, :1, :].expand_as(d))  # constant over time
    digits = d[:, 0, 0, :] / 0.1  # inv_scale 0.1: normalized units back to digits
    assert float(digits.std()) == pytest.approx(2.5, rel=0.15)
    assert float(digits[:, 0].sub(digits[:, 1]).abs().mean()) > 0.5  # per taxel, not global


def test_turning_one_ingredient_off_keeps_the_others_draws() -> None:
    torch = pytest.importorskip("torch")
    from tactedge.train.augment import Augmentation, augment_rng

    x = torch.zeros(8, 1, 30, 3)
    both = _augmenter(Augmentation(offset=3.0, gain=0.2))(x, augment_rng(0, 1, 1))  # type: ignore[operator]
    off_only = _augmenter(Augmentation(offset=3.0))(x, augment_rng(0, 1, 1))  # type: ignore[operator]
    # x sits 2 units above the no-touch level: the gain moves it, the offset is the same draw
    assert not torch.allclose(both, off_only)
    gain = _augmenter(Augmentation(gain=0.2))(x, augment_rng(0, 1, 1))  # type: ignore[operator]
    assert torch.allclose(both, gain + (off_only - x), atol=1e-5)


def test_speed_and_dropout_and_clip() -> None:
    torch = pytest.importorskip("torch")
    from tactedge.train.augment import Augmentation, augment_rng

    t = torch.linspace(-1, 1, 101).view(1, 1, 101, 1).expand(4, 1, 101, 3).contiguous()
    sped = _augmenter(Augmentation(speed=0.2))(t, augment_rng(0, 1, 1))  # type: ignore[operator]
    centre = sped[:, 0, 50, 0]
    assert torch.allclose(centre, torch.zeros(4), atol=1e-6)  # stretched about the centre
    slopes = (sped[:, 0, 60, 0] - sped[:, 0, 40, 0]) / (t[0, 0, 60, 0] - t[0, 0, 40, 0])
    assert float(slopes.std()) > 0.01  # each sample its own stretch
    dead = _augmenter(Augmentation(dropout=0.5))(torch.ones(50, 1, 10, 3), augment_rng(0, 1, 1))  # type: ignore[operator]
    frac = float((dead == -2.0).all(dim=2).float().mean())  # a dead taxel reads no-touch
    assert 0.3 < frac < 0.7
    big = _augmenter(Augmentation(gain=0.9))(torch.full((20, 1, 5, 3), 7.9), augment_rng(0, 1, 1))  # type: ignore[operator]
    assert float(big.max()) <= 8.0 + 1e-6 and float(big.min()) >= -4.0 - 1e-6  # ADC 0 = -4


def test_augmentation_spec_parses_and_refuses() -> None:
    pytest.importorskip("torch")
    from tactedge.errors import ConfigError
    from tactedge.train.augment import DAY_SCALE, Augmentation

    assert Augmentation.parse("day") == DAY_SCALE
    assert Augmentation.parse("day,-speed") == DAY_SCALE.without("speed")
    assert Augmentation.parse("offset=2,gain=0.1") == Augmentation(offset=2, gain=0.1)
    assert not Augmentation.parse("none").active
    for bad in ("offset=x", "warp=1", "sideways", "dropout=1"):
        with pytest.raises(ConfigError):
            Augmentation.parse(bad)
    assert Augmentation.from_dict(DAY_SCALE.to_dict()) == DAY_SCALE


# ---- end to end (training) ----------------------------------------------------------------


@pytest.mark.slow
def test_held_out_days_train_eval_and_another_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("torch")
    from tactedge.cli import main
    from tactedge.data import save_dataset
    from tactedge.data.synth import synthesize
    from tactedge.geometry import SensorGeometry

    g = SensorGeometry(2, 3)
    data, other = tmp_path / "d.tds", tmp_path / "other.tds"
    save_dataset(synthesize(materials=3, per_class=30, geometry=g, length=60), data)  # 3 days
    save_dataset(synthesize(materials=3, per_class=4, geometry=g, length=60, seed=9), other)
    run = tmp_path / "run"
    assert main(["train", "--data", str(data), "--out", str(run), "--profile", "smoke",
                 "--hold-out", "day", "--augment", "day", "--quiet", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["test_kind"] == "new-day" and summary["split"] == "held-out:day"
    assert summary["augment"]["offset"] > 0 and summary["split_sizes"]["val"] == 30
    assert main(["eval", str(run), "--data", str(data), "--json"]) == 0
    same = json.loads(capsys.readouterr().out)
    assert same["test_kind"] == "new-day" and same["n"] == 30 and same["same_file"] is True
    assert main(["eval", str(run), "--data", str(other), "--json"]) == 0
    cross = json.loads(capsys.readouterr().out)
    assert cross["test_kind"] == "cross-recording" and cross["n"] == 12  # the whole file
    capsys.readouterr()
    assert main(["eval", str(run), "--data", str(other), "--scope", "test"]) != 0
    assert "is another file than the training file 'd.tds'" in capsys.readouterr().err


@pytest.mark.slow
def test_a_split_without_validation_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("torch")
    from tactedge.cli import main
    from tactedge.data import save_dataset
    from tactedge.data.synth import synthesize
    from tactedge.geometry import SensorGeometry

    data = tmp_path / "d.tds"
    save_dataset(synthesize(materials=3, per_class=20, geometry=SensorGeometry(2, 3),
                            length=60), data)  # 2 days: no day left to validate on
    out = tmp_path / "run"
    assert main(["train", "--data", str(data), "--out", str(out), "--profile", "smoke",
                 "--hold-out", "day", "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "no validation set" in text and "val accuracy 0.0" not in text
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["metrics"]["val_accuracy"] is None and cfg["split"]["sizes"]["val"] == 0
