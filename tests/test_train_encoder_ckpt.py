"""The encoder checkpoint (ENC_DIR): a headless run that fine-tuning starts from."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from tactedge.errors import ConfigError, DatasetError, GeometryMismatchError  # noqa: E402
from tactedge.geometry import SensorGeometry  # noqa: E402
from tactedge.preprocess import Normalizer  # noqa: E402
from tactedge.train.encoder_ckpt import (  # noqa: E402
    ENCODER_FORMAT,
    check_encoder_fits,
    load_encoder,
    read_encoder_config,
    read_indices,
    save_encoder,
)
from tactedge.train.model import ModelConfig, TacNet, build_encoder, build_model  # noqa: E402

GEOM = SensorGeometry(3, 3)


def _config(cfg: ModelConfig) -> dict[str, object]:
    norm = Normalizer.fit(np.random.default_rng(0).uniform(0, 255, (4, 60, 9)).astype(np.float32))
    return {"format": ENCODER_FORMAT, "model": cfg.to_dict(), "geometry": GEOM.to_dict(),
            "window": {"length": 60, "stride": 15}, "normalization": norm.to_dict(),
            "method": "ae"}


def test_headless_config_builds_an_encoder_only() -> None:
    cfg = ModelConfig(length=60, taxels=9, classes=0, channels=(4, 8, 16))
    assert cfg.headless and not ModelConfig(length=60, taxels=9, classes=2).headless
    with pytest.raises(ConfigError, match="build_encoder"):
        build_model(cfg)
    with pytest.raises(ConfigError, match="0 = a headless"):
        ModelConfig(classes=1)
    with pytest.raises(ConfigError, match="linear"):
        ModelConfig(classes=0, arch="linear")
    enc = build_encoder(cfg)
    assert enc(torch.zeros(2, 1, 60, 9)).shape == (2, 16, 1, 9)
    # The keys are those of a classifier's encoder: fine-tuning loads it as is.
    clf = build_model(cfg.with_(classes=3))
    assert isinstance(clf, TacNet)
    clf.encoder.load_state_dict(enc.state_dict(), strict=True)


def test_save_load_round_trip_and_refusals(tmp_path: Path) -> None:
    cfg = ModelConfig(length=60, taxels=9, classes=0, channels=(4, 8, 16))
    torch.manual_seed(0)
    enc = build_encoder(cfg)
    config = _config(cfg)
    save_encoder(tmp_path / "enc", enc, config, np.array([3, 1, 2]))
    loaded, got = load_encoder(tmp_path / "enc")
    assert got == json.loads(json.dumps(config)) and not loaded.training
    assert all(torch.equal(v, enc.state_dict()[k]) for k, v in loaded.state_dict().items())
    assert read_indices(tmp_path / "enc").tolist() == [3, 1, 2]
    with pytest.raises(DatasetError, match="not an encoder checkpoint"):
        read_encoder_config(tmp_path / "missing")
    run_like = tmp_path / "run"
    run_like.mkdir()
    (run_like / "config.json").write_text(json.dumps({"format": "tactedge-run/1"}))
    with pytest.raises(DatasetError, match="fine-tuned run"):
        read_encoder_config(run_like)
    with pytest.raises(DatasetError, match="lacks"):
        save_encoder(tmp_path / "bad", enc, {"format": ENCODER_FORMAT}, [])
    assert not (tmp_path / "bad" / "config.json").exists()


def test_check_encoder_fits_names_what_differs() -> None:
    config = _config(ModelConfig(length=60, taxels=9, classes=0))
    check_encoder_fits(config, GEOM.to_dict(), 60)
    with pytest.raises(GeometryMismatchError, match="3×3 taxels, the data is 4×4"):
        check_encoder_fits(config, SensorGeometry(4, 4).to_dict(), 60)
    with pytest.raises(GeometryMismatchError, match="60-step windows, the data has 80"):
        check_encoder_fits(config, GEOM.to_dict(), 80)
    with pytest.raises(GeometryMismatchError, match="ADC values up to 255.*4095"):
        check_encoder_fits(config, SensorGeometry(3, 3, adc_bits=12).to_dict(), 60)
    with pytest.raises(GeometryMismatchError, match="mode 'zscore'"):
        check_encoder_fits(config, GEOM.to_dict(), 60, {"mode": "zscore"})
