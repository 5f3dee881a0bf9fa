"""TacNet-II shapes, geometry parametrisation and the checkpoint round trip."""

from __future__ import annotations

import json

import pytest

torch = pytest.importorskip("torch")

from tactedge.errors import ConfigError, DatasetError  # noqa: E402
from tactedge.train.model import (  # noqa: E402
    LinearBaseline,
    ModelConfig,
    TacNet,
    build_model,
    pool_schedule,
)
from tactedge.train.run import RUN_FORMAT, load_state, read_config, save_checkpoint  # noqa: E402


def test_default_is_the_study_architecture() -> None:
    cfg = ModelConfig()
    assert cfg.pools == (10, 10, 10)
    assert (cfg.time_kernel, cfg.taxel_kernel) == (15, 5)
    model = build_model(cfg.to_dict())
    assert isinstance(model, TacNet)
    model.eval()
    x = torch.zeros(2, 1, 1000, 16)
    logits, emb = model(x)
    assert logits.shape == (2, 36) and emb.shape == (2, 2048)
    assert model.encoder.forward_features(x).shape == (2, 128, 10, 16)
    assert model.encoder.forward_features(x, upto="output").shape == (2, 128, 1, 16)
    assert model.encoder.latent_shape() == (128, 10, 16)


@pytest.mark.parametrize(
    ("length", "taxels", "kernel"), [(200, 9, 5), (100, 64, 5), (37, 3, 3), (8, 2, 1), (1, 1, 1)]
)
def test_any_geometry_builds_without_code_changes(length: int, taxels: int, kernel: int) -> None:
    cfg = ModelConfig(length=length, taxels=taxels, classes=3)
    assert cfg.taxel_kernel == kernel
    model = build_model(cfg).eval()
    assert isinstance(model, TacNet)
    logits, emb = model(torch.zeros(2, 1, length, taxels))
    assert logits.shape == (2, 3) and emb.shape == (2, 128 * taxels)
    c, t, tx = model.encoder.latent_shape()
    assert model.encoder.forward_features(torch.zeros(1, 1, length, taxels)).shape == (1, c, t, tx)


def test_pool_schedule_always_ends_at_one_step() -> None:
    import math

    for length in range(1, 1200, 7):
        t = length
        for p in pool_schedule(length):
            t = math.ceil(t / p)
        assert t == 1
    assert pool_schedule(200) == (6, 6, 6)


def test_mlp3_head_and_linear_baseline() -> None:
    m = build_model(ModelConfig(length=50, taxels=4, classes=5, head="mlp3")).eval()
    assert m(torch.zeros(3, 1, 50, 4))[0].shape == (3, 5)
    lin = build_model({"length": 50, "taxels": 4, "classes": 5, "arch": "linear"})
    assert isinstance(lin, LinearBaseline)
    logits, emb = lin(torch.zeros(3, 1, 50, 4))
    assert logits.shape == (3, 5) and emb.shape == (3, 200)


def test_a_low_rank_head_is_small_on_a_large_skin_and_folds_like_the_full_one() -> None:
    from tactedge.export.onnx_export import fold_batchnorm

    def head_weights(m: TacNet) -> int:
        return sum(p.numel() for p in m.head.parameters())

    full = build_model(ModelConfig(length=75, taxels=60, classes=20))
    low = build_model(ModelConfig(length=75, taxels=60, classes=20, head_rank=64))
    assert isinstance(full, TacNet) and isinstance(low, TacNet)
    # 7680 x 512 against 7680 x 64 + 64 x 512 (BN and the logit layer alike)
    assert head_weights(full) - head_weights(low) == 7680 * 512 - (7680 * 64 + 64 * 512)
    low.eval()
    with torch.no_grad():
        for m in low.modules():  # a BN that is not the identity, so folding has work to do
            if isinstance(m, torch.nn.BatchNorm1d):
                m.running_mean.uniform_(-1, 1)
                m.running_var.uniform_(0.5, 2)
        x = torch.randn(3, 1, 75, 60)
        want = low(x)[0]
        folded = fold_batchnorm(low)
        got = folded(x)[0]
    assert not any(isinstance(m, torch.nn.BatchNorm1d) for m in folded.modules())
    assert torch.allclose(want, got, atol=1e-4)
    mlp = build_model(ModelConfig(length=50, taxels=4, classes=5, head="mlp3", head_rank=8))
    assert mlp.eval()(torch.zeros(2, 1, 50, 4))[0].shape == (2, 5)
    with pytest.raises(ConfigError, match="must be below hidden"):
        ModelConfig(head_rank=512)
    with pytest.raises(ConfigError, match="linear baseline"):
        ModelConfig(arch="linear", head_rank=8)
    with pytest.raises(ConfigError, match="integer >= 0"):
        ModelConfig(head_rank=-1)


def test_bad_configs_are_refused() -> None:
    with pytest.raises(ConfigError):
        ModelConfig(classes=1)
    with pytest.raises(ConfigError):
        ModelConfig(head="wide")  # type: ignore[arg-type]
    with pytest.raises(ConfigError):
        ModelConfig(length=100, pools=(2, 2, 2))
    with pytest.raises(ConfigError):
        ModelConfig.from_dict({"length": 100, "colour": "red"})


def test_config_round_trips_through_json() -> None:
    cfg = ModelConfig(length=200, taxels=9, classes=4, head="mlp3", dropout=0.5)
    assert ModelConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_checkpoint_is_a_plain_state_dict(tmp_path) -> None:
    cfg = ModelConfig(length=30, taxels=4, classes=3)
    model = build_model(cfg)
    save_checkpoint(tmp_path / "model.pt", model)
    state = torch.load(tmp_path / "model.pt", weights_only=True)
    assert set(state) == set(model.state_dict())
    other = build_model(cfg)
    load_state(tmp_path / "model.pt", other)
    for k, v in model.state_dict().items():
        assert torch.equal(v, other.state_dict()[k])
    with pytest.raises(DatasetError, match="does not fit"):
        load_state(tmp_path / "model.pt", build_model(cfg.with_(classes=4)))
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(DatasetError, match="unreadable"):
        load_state(tmp_path / "junk.pt", other)


def test_run_config_is_checked(tmp_path) -> None:
    with pytest.raises(DatasetError, match="not a run directory"):
        read_config(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({"format": "other/9"}))
    with pytest.raises(DatasetError, match="unknown run format"):
        read_config(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({"format": RUN_FORMAT}))
    with pytest.raises(DatasetError, match="lacks"):
        read_config(tmp_path)
