"""The parts the methods compose: sparse encoder, latent, EMA, and each loss's support."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from torch import Tensor  # noqa: E402

from tactedge.errors import ConfigError  # noqa: E402
from tactedge.train.loop import StepContext  # noqa: E402
from tactedge.train.masks import MaskSettings, TimeBlockMasker  # noqa: E402
from tactedge.train.methods import JEPA, MAE, build_method  # noqa: E402
from tactedge.train.methods.batch import MethodBatch  # noqa: E402
from tactedge.train.methods.ema import update_momentum  # noqa: E402
from tactedge.train.methods.latent import encode, latent_spec  # noqa: E402
from tactedge.train.methods.sparse import SparseEncoder, masked_batch_norm  # noqa: E402
from tactedge.train.model import ModelConfig, build_encoder  # noqa: E402

CFG = ModelConfig(length=150, taxels=9, classes=0, channels=(4, 8, 16))


def _x(seed: int = 0, b: int = 6) -> Tensor:
    return torch.randn(b, 1, 150, 9, generator=torch.Generator().manual_seed(seed))


def test_sparse_encoder_all_visible_is_the_dense_encoder() -> None:
    torch.manual_seed(0)
    enc = build_encoder(CFG).train()
    spec = latent_spec(CFG, "prepool")
    x = _x()
    dense = encode(enc, x, spec)
    sparse, seen = SparseEncoder(enc, spec)(x, torch.ones(6, 150, dtype=torch.bool))
    assert torch.allclose(dense, sparse, atol=1e-5) and bool(seen.all())


def test_sparse_encoder_never_sees_hidden_steps_and_bn_counts_visible_only() -> None:
    torch.manual_seed(0)
    enc = build_encoder(CFG).train()
    spec = latent_spec(CFG, "prepool")
    masks = TimeBlockMasker(spec.cells(), MaskSettings()).jepa(6, 0, 1, 1)
    vis = torch.from_numpy(masks.visible)
    x = _x()
    noisy = x.clone()
    noisy[~vis[:, None, :, None].expand_as(x)] = 100.0  # rewrite every hidden step
    a, seen = SparseEncoder(enc, spec)(x, vis)
    b, _ = SparseEncoder(enc, spec)(noisy, vis)
    assert torch.equal(a, b)
    assert torch.equal(seen, torch.from_numpy(masks.visible_latent))
    # Hidden latent positions are zero across every channel and every taxel.
    assert float(a.detach().permute(0, 2, 1, 3)[~seen].abs().max()) == 0.0
    # Masked BN: the moments are those of the visible positions alone.
    bn = torch.nn.BatchNorm2d(3, affine=False)
    z = torch.randn(4, 3, 10, 5)
    m = (torch.arange(10) < 4).float()[None, None, :, None].expand(4, 1, 10, 1)
    y = masked_batch_norm(z, m, bn)
    vis_y = y[:, :, :4]
    assert torch.allclose(vis_y.mean(dim=(0, 2, 3)), torch.zeros(3), atol=1e-5)
    assert torch.allclose(vis_y.var(dim=(0, 2, 3), unbiased=False), torch.ones(3), atol=1e-3)
    assert torch.allclose(bn.running_mean, 0.1 * z[:, :, :4].mean(dim=(0, 2, 3)), atol=1e-6)


def test_latent_choices_and_refusal() -> None:
    enc = build_encoder(CFG)
    x = _x(b=2)
    assert encode(enc, x, latent_spec(CFG, "prepool")).shape == (2, 16, 5, 9)
    assert encode(enc, x, latent_spec(CFG, "reshape", 4)).shape == (2, 4, 4, 9)
    short = ModelConfig(length=4, taxels=9, classes=0)
    with pytest.raises(ConfigError, match="latent 'prepool' has 1 time position at window "
                                          "length 4"):
        latent_spec(short, "prepool")
    with pytest.raises(ConfigError, match="cannot fold 16 channels into 5"):
        latent_spec(CFG, "reshape", 5)
    with pytest.raises(ConfigError, match="unknown latent"):
        latent_spec(CFG, "flat")


def test_update_momentum() -> None:
    a, b = torch.nn.Linear(3, 2), torch.nn.Linear(3, 2)
    before = b.weight.detach().clone()
    update_momentum(a, b, 1.0)
    assert torch.equal(b.weight, before)
    update_momentum(a, b, 0.75)
    assert torch.allclose(b.weight, 0.75 * before + 0.25 * a.weight)
    update_momentum(a, b, 0.0)
    assert torch.equal(b.weight, a.weight)


def test_mae_loss_counts_hidden_steps_only(monkeypatch: pytest.MonkeyPatch) -> None:
    torch.manual_seed(0)
    spec = latent_spec(CFG, "prepool")
    mae = build_method("mae", build_encoder(CFG), spec, CFG)
    assert isinstance(mae, MAE)
    masks = TimeBlockMasker(spec.cells(), MaskSettings()).mae(6, 0, 1, 1)
    x = _x()
    batch = MethodBatch.of(x, masks)
    vis = batch.visible
    assert vis is not None
    # A decoder exact on hidden steps and wrong on visible ones costs nothing.
    wrong = x + 5.0 * vis[:, None, :, None]
    monkeypatch.setattr(mae.decoder, "forward", lambda z: wrong)
    loss, _ = mae(batch)
    assert float(loss) == 0.0
    monkeypatch.setattr(mae.decoder, "forward", lambda z: x + 1.0)
    assert float(mae(batch)[0]) == pytest.approx(1.0)


def test_jepa_loss_counts_target_positions_and_ema_follows_the_schedule() -> None:
    torch.manual_seed(0)
    spec = latent_spec(CFG, "prepool")
    jepa = build_method("jepa", build_encoder(CFG), spec, CFG)
    assert isinstance(jepa, JEPA)
    masker = TimeBlockMasker(spec.cells(), MaskSettings(targets=1, target_scale=(0.2, 0.2)))
    masks = masker.jepa(6, 0, 1, 1)
    x = _x()
    batch = MethodBatch.of(x, masks)
    with torch.no_grad():
        target = encode(jepa.target, x, spec)
    tgt = torch.from_numpy(masks.targets.any(axis=1))[:, None, :, None].float()
    # A predictor exact at target positions and arbitrary elsewhere costs nothing.
    jepa.predictor.forward = lambda z, seen: target * tgt + 3.0 * (1 - tgt)  # type: ignore[method-assign]
    loss, metrics = jepa(batch)
    assert float(loss) == pytest.approx(0.0, abs=1e-6) and metrics["target_std"] > 0
    # EMA: step 0 of 10 uses momentum 0.996.
    with torch.no_grad():
        for p in jepa.encoder.parameters():
            p.add_(1.0)
    before = [p.detach().clone() for p in jepa.target.parameters()]
    jepa.after_step(StepContext(1, 1, 0, 10, 10, 0))
    for p_t, p_b, p in zip(jepa.target.parameters(), before, jepa.encoder.parameters(),
                           strict=True):
        assert torch.allclose(p_t, 0.996 * p_b + 0.004 * p, atol=1e-6)
    assert all(not p.requires_grad for p in jepa.target.parameters())
    assert np.isclose(jepa.collapse_threshold(), 0.1 / 4.0)


def test_collator_draws_the_step_masks_over_whole_time_spans() -> None:
    from tactedge.train.methods.batch import MaskCollator

    spec = latent_spec(CFG, "prepool")
    masker = TimeBlockMasker(spec.cells(), MaskSettings())
    windows = torch.randn(10, 150, 9)
    collate = MaskCollator(windows, masker, "mae", seed=3)
    idx = np.array([4, 1, 7], dtype=np.int64)
    batch = collate(idx, StepContext(2, 5, 9, 4, 8, 3))
    assert torch.equal(batch.x, windows[idx][:, None])
    want = masker.mae(3, 3, 2, 5)
    assert batch.visible is not None and np.array_equal(batch.visible.numpy(), want.visible)
    # Applied as the methods apply it, a mask hides every taxel of a hidden step, none else.
    hidden = batch.x * batch.visible.float()[:, None, :, None] == 0
    per_step = hidden[:, 0].all(dim=2)
    assert torch.equal(per_step, ~batch.visible)
    plain = MaskCollator(windows, masker, None, 0)(idx, StepContext(1, 1, 0, 1, 1, 0))
    assert plain.visible is None
