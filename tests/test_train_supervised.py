"""Supervised training end to end on tiny synthetic data: train, load, eval, bad input."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from tactedge.cli import main  # noqa: E402
from tactedge.data import Dataset, load_dataset, save_dataset  # noqa: E402
from tactedge.data.prepare import supervised_labels  # noqa: E402
from tactedge.errors import ConfigError, DatasetError, GeometryMismatchError  # noqa: E402
from tactedge.geometry import SensorGeometry  # noqa: E402
from tactedge.train.profiles import PROFILES, get_profile  # noqa: E402
from tactedge.train.run import load_run  # noqa: E402
from tactedge.train.supervised import TrainRequest, train_supervised  # noqa: E402

SMALL = get_profile("smoke").with_(epochs=2, batch_size=8)


def _synth(path: Path, rows: int = 4, cols: int = 4, length: int = 100, per_class: int = 14,
           materials: int = 3, seed: int = 0) -> Path:
    from tactedge.data.synth import synthesize

    ds = synthesize(materials=materials, per_class=per_class, seed=seed,
                    geometry=SensorGeometry(rows=rows, cols=cols), length=length)
    save_dataset(ds, path)
    return path


@pytest.fixture(scope="module")
def small_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _synth(tmp_path_factory.mktemp("data") / "small.tds")


@pytest.mark.slow
def test_non_default_geometry_end_to_end(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """3×3 taxels, 200-step windows, smoke profile: the same commands, no code change."""
    data = _synth(tmp_path / "g33.tds", rows=3, cols=3, length=200)
    run_dir = tmp_path / "run"
    rc = main(["train", "--data", str(data), "--out", str(run_dir), "--profile", "smoke",
               "--json", "--quiet", "--seed", "3"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["split"] == "full" and summary["seed"] == 3 and summary["profile"] == "smoke"
    model, config, splits = load_run(run_dir)
    assert config["format"] == "tactedge-run/1"
    assert config["model"]["taxels"] == 9 and config["model"]["length"] == 200
    assert config["normalization"]["mode"] == "fixed"
    assert len(config["history"]) == config["metrics"]["epochs_run"]
    assert set(torch.load(run_dir / "model.pt", weights_only=True)) == set(model.state_dict())
    logits, emb = model(torch.zeros(2, 1, 200, 9))
    assert logits.shape == (2, 3) and emb.shape == (2, 128 * 9)
    assert splits.test.size == 30  # 10 per class, the study's fixed test set

    png = tmp_path / "cm.png"
    rc = main(["eval", str(run_dir), "--data", str(data), "--json", "--plot", str(png)])
    assert rc == 0
    result = json.loads(capsys.readouterr().out)
    assert result["n"] == 30
    confusion = np.asarray(result["confusion"])
    assert confusion.shape == (3, 3) and confusion.sum() == 30
    assert (confusion.sum(axis=1) == 10).all()  # 10 test windows per class
    # train's summary, the run's config and eval's confusion matrix tell one story
    assert result["accuracy"] == pytest.approx(np.trace(confusion) / 30)
    assert summary["test_accuracy"] == pytest.approx(result["accuracy"])
    assert result["accuracy"] == pytest.approx(config["metrics"]["test_accuracy"])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # A dataset of another geometry is refused with a clear message and a failing exit code.
    other = _synth(tmp_path / "g44.tds", rows=4, cols=4, length=200)
    assert main(["eval", str(run_dir), "--data", str(other)]) == 1
    assert "taxels" in capsys.readouterr().err


def test_linear_baseline_and_seeded_repeatability(small_data: Path, tmp_path: Path) -> None:
    a = train_supervised(TrainRequest(small_data, tmp_path / "a", SMALL, arch="linear", seed=1,
                                      progress=False))
    b = train_supervised(TrainRequest(small_data, tmp_path / "b", SMALL, arch="linear", seed=1,
                                      progress=False))
    assert a["method"] == "linear" and a["model"]["arch"] == "linear"
    assert a["metrics"]["test"]["confusion"] == b["metrics"]["test"]["confusion"]
    sa = torch.load(tmp_path / "a" / "model.pt", weights_only=True)
    sb = torch.load(tmp_path / "b" / "model.pt", weights_only=True)
    assert all(torch.equal(sa[k], sb[k]) for k in sa)


def test_tacnet_split_recorded_and_existing_run_kept(small_data: Path, tmp_path: Path) -> None:
    req = TrainRequest(small_data, tmp_path / "r", SMALL, split="50/50", seed=2, progress=False)
    config = train_supervised(req)
    assert config["split"]["name"] == "50/50" and config["split"]["seed"] == 2
    split = json.loads((tmp_path / "r" / "split.json").read_text())
    assert len(split["pretrain"]) > 0 and split["name"] == "50/50"
    before = (tmp_path / "r" / "model.pt").read_bytes()
    with pytest.raises(ConfigError, match="already holds a run"):
        train_supervised(req)
    assert (tmp_path / "r" / "model.pt").read_bytes() == before


def test_nonfinite_samples_are_dropped_and_counted(tmp_path: Path) -> None:
    ds = load_dataset(_synth(tmp_path / "f.tds", length=60, per_class=20))
    samples = np.asarray(ds.samples, dtype=np.float32).copy()
    samples[5, 3, 1, 2] = np.nan
    bad = Dataset(samples, ds.labels, ds.class_names, ds.geometry)
    labels, n_bad = supervised_labels(bad)
    assert n_bad == 1 and labels[5] == -1 and (labels[:5] == ds.labels[:5]).all()
    path = tmp_path / "nan.tds"
    save_dataset(bad, path)
    config = train_supervised(TrainRequest(path, tmp_path / "r", SMALL.with_(epochs=1),
                                           progress=False))
    assert config["data"]["nonfinite_samples"] == 1
    split = json.loads((tmp_path / "r" / "split.json").read_text())
    assert 5 not in split["train"] + split["val"] + split["test"]
    # Many broken samples: refused, not cleaned.
    samples[:10, 0, 0, 0] = np.inf
    with pytest.raises(DatasetError, match="NaN/Inf"):
        supervised_labels(Dataset(samples, ds.labels, ds.class_names, ds.geometry))


def test_bad_labels_and_empty_classes_are_refused() -> None:
    samples = np.zeros((6, 20, 2, 2), dtype=np.uint8)
    fake = SimpleNamespace(samples=samples, labels=np.array([0, 1, 2, 0, 1, 7]),
                           class_names=("a", "b", "c"), geometry=SensorGeometry(2, 2))
    with pytest.raises(DatasetError, match="out of range"):
        supervised_labels(fake)  # type: ignore[arg-type]
    empty = Dataset(samples, np.array([0, 1, 0, 1, 0, -1], dtype=np.int64), ("a", "b", "c"),
                    SensorGeometry(2, 2))
    with pytest.raises(DatasetError, match="without any usable"):
        supervised_labels(empty)
    unlabelled = Dataset(samples, np.full(6, -1, dtype=np.int64), ("a", "b"),
                         SensorGeometry(2, 2))
    with pytest.raises(DatasetError, match="no labelled"):
        supervised_labels(unlabelled)


def test_train_refuses_bad_arguments(small_data: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigError):
        get_profile("fast")
    with pytest.raises(ConfigError):
        train_supervised(TrainRequest(small_data, tmp_path / "x", SMALL, split="70/30"))
    with pytest.raises(DatasetError):
        train_supervised(TrainRequest(tmp_path / "missing.tds", tmp_path / "x", SMALL))
    with pytest.raises(GeometryMismatchError):
        from tactedge.data.prepare import check_matches

        ds = load_dataset(small_data)
        check_matches(ds, {"geometry": SensorGeometry(3, 3).to_dict(),
                           "window": {"length": 100}, "class_names": list(ds.class_names)})


def test_profiles_are_the_documented_protocols() -> None:
    from tactedge.train.profiles import lr_at

    paper = PROFILES["paper"]
    assert (paper.epochs, paper.batch_size, paper.lr, paper.weight_decay) == (400, 36, 1e-4, 1e-3)
    assert lr_at(paper, 169) == pytest.approx(1e-4) and lr_at(paper, 170) == pytest.approx(1e-5)
    cpu = PROFILES["cpu"]
    lrs = [lr_at(cpu, e) for e in range(cpu.epochs)]
    assert max(lrs) == pytest.approx(cpu.lr) and lrs[0] < cpu.lr and lrs[-1] < 0.1 * cpu.lr
    with pytest.raises(ValueError):
        lr_at(cpu, cpu.epochs)
    with pytest.raises(ConfigError):
        cpu.with_(epochs=0)


def test_ctrl_c_keeps_the_best_epoch_so_far(
    small_data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import tactedge.train.supervised as sup

    real = sup.lr_at

    def interrupt_in_second_epoch(profile: object, epoch: int) -> float:
        if epoch == 1:
            raise KeyboardInterrupt
        return real(profile, epoch)  # type: ignore[arg-type]

    monkeypatch.setattr(sup, "lr_at", interrupt_in_second_epoch)
    config = train_supervised(TrainRequest(small_data, tmp_path / "r", SMALL.with_(epochs=5),
                                           progress=False))
    assert config["metrics"]["stopped"] == "interrupted"
    assert config["metrics"]["epochs_run"] == 1 and config["metrics"]["best_epoch"] == 1
    assert load_run(tmp_path / "r")[1]["metrics"]["stopped"] == "interrupted"


def _easy_materials(tmp_path: Path, shuffle: bool = False) -> Path:
    """Four synthetic materials far apart (a fabric, a wood, a metal, a foam), 40 each."""
    from tactedge.data.synth import synthesize

    full = synthesize(materials=25, per_class=40, seed=5, geometry=SensorGeometry(2, 2),
                      length=150)
    names = ("cotton", "pine", "aluminium", "foam")
    pick = [full.class_names.index(n) for n in names]
    sub = full.subset(np.flatnonzero(np.isin(full.labels, pick)))
    labels = np.searchsorted(pick, sub.labels).astype(np.int64)
    if shuffle:
        labels = np.random.default_rng(0).permutation(labels)
    path = tmp_path / ("shuffled.tds" if shuffle else "easy.tds")
    save_dataset(Dataset(sub.samples, labels, names, sub.geometry), path)
    return path


def test_training_learns_well_separated_materials(tmp_path: Path) -> None:
    """A short run on an easy set beats chance (25 %) by far; with the labels shuffled the
    same run does not: the accuracy comes from the labels, not from the pipeline."""
    profile = get_profile("smoke").with_(epochs=8, batch_size=8)
    small = {"channels": [8, 16, 32], "hidden": 64}
    scores = {}
    for shuffle in (False, True):
        config = train_supervised(TrainRequest(
            _easy_materials(tmp_path, shuffle), tmp_path / f"run{int(shuffle)}", profile,
            seed=0, progress=False, threads=1, model=dict(small)))
        assert config["split"]["sizes"]["test"] == 40
        scores[shuffle] = config["metrics"]["test_accuracy"]
    assert scores[False] >= 0.75, scores  # 3x chance; measured 0.975-1.0 over seeds 5, 1, 2
    assert scores[True] <= 0.5, scores
