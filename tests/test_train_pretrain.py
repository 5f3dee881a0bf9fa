"""Pretraining end to end: smoke pretrain -> train --init -> int8 export -> Classifier;
bit-for-bit determinism; every refusal before training starts."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from tactedge.cli import main  # noqa: E402
from tactedge.data import save_dataset  # noqa: E402
from tactedge.data.synth import synthesize  # noqa: E402
from tactedge.errors import ConfigError, DatasetError, GeometryMismatchError  # noqa: E402
from tactedge.geometry import SensorGeometry  # noqa: E402
from tactedge.train.masks import MaskSettings  # noqa: E402
from tactedge.train.pretrain import CollapseWarning, PretrainRequest, pretrain  # noqa: E402
from tactedge.train.profiles import get_pretrain_profile, get_profile  # noqa: E402
from tactedge.train.supervised import TrainRequest, train_supervised  # noqa: E402

SMALL = {"channels": [4, 8, 16], "hidden": 32}
SMOKE = get_pretrain_profile("smoke")
FT = get_profile("smoke").with_(epochs=2, batch_size=8)


def _data(path: Path, rows: int = 3, length: int = 150, corpus: str = "labelled",
          bits: int = 8) -> Path:
    ds = synthesize(materials=3, per_class=16, seed=0, length=length, corpus=corpus,  # type: ignore[arg-type]
                    geometry=SensorGeometry(rows=rows, cols=3, adc_bits=bits))
    save_dataset(ds, path)
    return path


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _data(tmp_path_factory.mktemp("pt") / "d.tds")


def _req(data: Path, out: Path, method: str, **kw: object) -> PretrainRequest:
    base: dict[str, object] = {"split": "50/50", "seed": 1, "model": dict(SMALL),
                               "progress": False, "threads": 1, "device": "cpu"}
    return PretrainRequest(data, out, method, SMOKE, **{**base, **kw})  # type: ignore[arg-type]


@pytest.fixture(autouse=True)
def _no_training(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> None:
    """Refusal tests prove the refusal came before the first training step."""
    if "refuse" in request.node.name:
        import tactedge.train.loop as loop

        def boom(*a: object, **k: object) -> None:
            raise AssertionError("training started before the refusal")

        monkeypatch.setattr(loop, "train_loop", boom)
        import tactedge.train.pretrain as pt
        import tactedge.train.supervised as sup

        monkeypatch.setattr(pt, "train_loop", boom)
        monkeypatch.setattr(sup, "train_loop", boom)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["ae", "mae", "jepa"])
def test_pretraining_is_bit_for_bit_deterministic(data: Path, tmp_path: Path,
                                                   method: str) -> None:
    a = pretrain(_req(data, tmp_path / "a", method))
    b = pretrain(_req(data, tmp_path / "b", method))
    c = pretrain(_req(data, tmp_path / "c", method, seed=2))
    sa, sb, sc = (torch.load(tmp_path / d / "encoder.pt", weights_only=True) for d in "abc")
    assert set(sa) == set(sb) and all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)
    assert [h["train_loss"] for h in a["history"]] == [h["train_loss"] for h in b["history"]]
    assert a["format"] == "tactedge-encoder/1" and a["model"]["classes"] == 0
    assert a["split"]["name"] == "50/50" and a["data"]["used"] == a["split"]["sizes"]["pretrain"]
    assert c["seed"] == 2


@pytest.mark.slow
def test_pretrain_finetune_export_and_the_robot_loads_it(data: Path, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]
                                                         ) -> None:
    from tactedge.export.pipeline import ExportOptions, export_run
    from tactedge.runtime.classifier import Classifier

    enc = tmp_path / "enc"
    rc = main(["pretrain", "--method", "mae", "--data", str(data), "--out", str(enc),
               "--split", "50/50", "--seed", "1", "--profile", "smoke", "--mask-ratio", "0.7",
               "--threads", "1", "--quiet", "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["method"] == "mae" and summary["latent"] == "prepool"
    enc_cfg = json.loads((enc / "config.json").read_text())
    assert enc_cfg["pretrain"]["masks"]["mae_ratio"] == 0.7
    run = tmp_path / "run"
    config = train_supervised(TrainRequest(data, run, FT, split="50/50", seed=1, init=enc,
                                           progress=False, threads=1, device="cpu"))
    assert config["method"] == "mae" and config["init"]["encoder"] == str(enc.resolve())
    assert config["init"]["encoder_lr_scale"] == 0.5  # Table I: 5e-5 against 1e-4
    assert config["model"]["dropout"] == 0.5 and config["model"] == {
        **enc_cfg["model"], "classes": 3, "dropout": 0.5}
    assert config["normalization"] == enc_cfg["normalization"]  # fitted once, carried on
    bundle = tmp_path / "m.onnx"
    export_run(run, bundle, ExportOptions(precision="int8", min_agreement=0.0,
                                          max_accuracy_drop_pp=100.0, timing_repeats=2))
    clf = Classifier.load(bundle)
    meta_norm = clf.metadata.normalization
    assert meta_norm["offset"] == pytest.approx(enc_cfg["normalization"]["offset"])
    assert meta_norm["scale"] == pytest.approx(enc_cfg["normalization"]["scale"])
    window = np.asarray(synthesize(materials=1, per_class=1, seed=5, length=150,
                                   geometry=SensorGeometry(3, 3)).windows()[0])
    logits, embedding = clf.predict(window)
    assert logits.shape == (1, 3) and embedding.shape == (1, 128 * 9)
    assert clf.classify(window)[0].label in config["class_names"]


def test_fine_tuning_starts_from_the_encoder(data: Path, tmp_path: Path) -> None:
    """One fine-tuning epoch at lr ~0 keeps the pretrained encoder weights (up to BN stats)."""
    pretrain(_req(data, tmp_path / "enc", "jepa"))
    enc_state = torch.load(tmp_path / "enc" / "encoder.pt", weights_only=True)
    train_supervised(TrainRequest(data, tmp_path / "run", FT.with_(epochs=1, lr=1e-12),
                                  split="50/50", seed=1, init=tmp_path / "enc", progress=False,
                                  threads=1, device="cpu"))
    run_state = torch.load(tmp_path / "run" / "model.pt", weights_only=True)
    for k, v in enc_state.items():
        if k.endswith(".weight") and "conv" in k:
            assert torch.allclose(run_state[f"encoder.{k}"], v, atol=1e-6), k


def test_collapse_is_warned(data: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from tactedge.train.methods.jepa import JEPA

    real = JEPA.forward

    def collapsed(self: JEPA, batch: object) -> tuple[object, dict[str, float]]:
        loss, _ = real(self, batch)  # type: ignore[arg-type]
        return loss, {"target_std": 0.0}

    monkeypatch.setattr(JEPA, "forward", collapsed)
    with pytest.warns(CollapseWarning, match="collapsing"):
        pretrain(_req(data, tmp_path / "enc", "jepa"))


# -- refusals before any training starts (issue item 8) --------------------------------


@pytest.mark.parametrize("ratio", [0.0, 1.0, 1.2])
def test_refuse_mask_ratio_outside_0_1(data: Path, tmp_path: Path, ratio: float,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["pretrain", "--method", "mae", "--data", str(data), "--out", str(tmp_path / "e"),
               "--split", "50/50", "--profile", "smoke", "--mask-ratio", str(ratio), "--quiet"])
    err = capsys.readouterr().err
    if ratio > 1:  # outside [0, 1]: refused as bad usage by the flag's type (status 2)
        assert rc == 2 and "argument --mask-ratio: must be <= 1, got 1.2" in err
    else:
        assert rc == 1 and f"MAE mask ratio {ratio} must lie strictly between 0 and 1" in err
    assert not (tmp_path / "e").exists()
    with pytest.raises(ConfigError, match=f"context mask ratio {ratio}"):
        pretrain(_req(data, tmp_path / "e", "jepa", masks=MaskSettings(context_ratio=ratio)))


def test_refuse_targets_that_do_not_fit(data: Path, tmp_path: Path) -> None:
    # 150-step windows: the prepool latent has 5 positions; 5 targets of 1 cannot leave a context.
    with pytest.raises(ConfigError, match="5 target blocks of up to 1 positions"):
        pretrain(_req(data, tmp_path / "e", "jepa", masks=MaskSettings(targets=5)))
    with pytest.raises(ConfigError, match=r"up to 3 positions \(60% of 5\)"):
        pretrain(_req(data, tmp_path / "e", "jepa",
                      masks=MaskSettings(target_scale=(0.5, 0.6), targets=2)))


def test_refuse_latent_the_window_cannot_supply(tmp_path: Path) -> None:
    from tactedge.data import Dataset, load_dataset

    full = load_dataset(_data(tmp_path / "eight.tds", length=8))
    short = tmp_path / "short.tds"
    save_dataset(Dataset(np.ascontiguousarray(full.samples[:, :4]), full.labels,
                         full.class_names, full.geometry), short)
    with pytest.raises(ConfigError, match="latent 'prepool' has 1 time position at window "
                                          "length 4"):
        pretrain(_req(short, tmp_path / "e", "jepa"))
    with pytest.raises(ConfigError, match="cannot fold 16 channels into 5 time positions"):
        pretrain(_req(short, tmp_path / "e", "ae", latent="reshape", reshape_positions=5))


@pytest.fixture(scope="module")
def encoder(data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("enc") / "enc"
    pretrain(_req(data, out, "ae"))
    return out


def test_refuse_encoder_that_does_not_match_the_data(encoder: Path, tmp_path: Path) -> None:
    cases = [
        (_data(tmp_path / "g.tds", rows=4), GeometryMismatchError, "3×3 taxels, the data is 4×3"),
        (_data(tmp_path / "w.tds", length=200), GeometryMismatchError,
         "150-step windows, the data has 200"),
        (_data(tmp_path / "n.tds", bits=12), GeometryMismatchError,
         "normalization expects ADC values up to 255.*4095"),
    ]
    for path, err, msg in cases:
        with pytest.raises(err, match=msg):
            train_supervised(TrainRequest(path, tmp_path / "r", FT, split="50/50", init=encoder,
                                          progress=False))
    assert not (tmp_path / "r").exists()


def test_refuse_init_with_linear_and_a_leaking_test_set(data: Path, encoder: Path,
                                                        tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]
                                                        ) -> None:
    rc = main(["train", "--data", str(data), "--out", str(tmp_path / "r"), "--init", str(encoder),
               "--model", "linear", "--profile", "smoke", "--quiet"])
    assert rc != 0 and "--model linear has no encoder" in capsys.readouterr().err
    with pytest.raises(DatasetError, match="pretrained on .* samples of this run's test set"):
        train_supervised(TrainRequest(data, tmp_path / "r", FT, split="50/50", seed=7,
                                      init=encoder, progress=False))
    with pytest.raises(ConfigError, match="contradicts the encoder"):
        train_supervised(TrainRequest(data, tmp_path / "r", FT, split="50/50", seed=1,
                                      init=encoder, model={"channels": [8, 16, 32]},
                                      progress=False))
    with pytest.raises(DatasetError, match="not an encoder checkpoint"):
        train_supervised(TrainRequest(data, tmp_path / "r", FT, split="50/50", seed=1,
                                      init=tmp_path, progress=False))
    assert not (tmp_path / "r").exists()


def test_refuse_split_without_pretraining_part(data: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="split 'full' leaves no pretraining samples"):
        pretrain(_req(data, tmp_path / "e", "ae", split="full"))
    with pytest.raises(ConfigError, match="exactly one of"):
        pretrain(_req(data, tmp_path / "e", "ae", split=None))


@pytest.mark.slow
def test_unlabelled_corpus(tmp_path: Path) -> None:
    corpus = _data(tmp_path / "u.tds", corpus="unlabelled")
    with warnings.catch_warnings():
        warnings.simplefilter("error", CollapseWarning)
        config = pretrain(_req(corpus, tmp_path / "e", "jepa", split=None, unlabelled=True,
                               latent="reshape", reshape_positions=8,
                               masks=MaskSettings(targets=2)))
    assert config["split"] is None and config["data"]["used"] == config["data"]["samples"]
    assert config["pretrain"]["latent_shape"] == [2, 8, 9]


def test_train_patience_flag(data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
                             ) -> None:
    base = ["train", "--data", str(data), "--split", "50/50", "--seed", "1", "--profile", "smoke",
            "--epochs", "2", "--threads", "1", "--quiet", "--device", "cpu"]
    assert main([*base, "--out", str(tmp_path / "a"), "--patience", "none"]) == 0
    assert json.loads((tmp_path / "a" / "config.json").read_text())["profile"]["patience"] is None
    assert main([*base, "--out", str(tmp_path / "b"), "--patience", "3"]) == 0
    assert json.loads((tmp_path / "b" / "config.json").read_text())["profile"]["patience"] == 3
    capsys.readouterr()
    assert main([*base, "--out", str(tmp_path / "c"), "--patience", "0"]) == 2
    assert "patience must be >= 1 or 'none', got 0" in capsys.readouterr().err
