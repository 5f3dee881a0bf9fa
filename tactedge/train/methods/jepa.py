"""CNN-JEPA (Kalapos & Gyires-Tóth 2024) on time blocks, as the study applies it.

* context encoder: the encoder run sparsely on the context mask
  (:class:`~tactedge.train.methods.sparse.SparseEncoder`: every conv/pool output
  masked, BatchNorm over visible positions only);
* target encoder: an EMA copy of the encoder fed the full window, momentum
  0.996 → 1.0 on a cosine schedule over all steps (:func:`update_momentum`);
* predictor: a learnable mask token at hidden positions, then 3 × [depthwise conv,
  pointwise conv, BN, ReLU];
* loss: at target positions only, between per-position L2-normalised prediction
  and target — ``l2`` (the study) or ``smooth_l1`` (CNN-JEPA's code).

The encoder kept is the target (EMA) encoder, as I-JEPA evaluates (``keep="context"``
keeps the context encoder). The per-dimension std of the normalised target embeddings
is logged (``train_target_std``): collapse drives it to 0, healthy spread is about
``1/sqrt(C)``; :data:`COLLAPSE_FRACTION` of that raises a warning in the runner.
"""

from __future__ import annotations

import copy
from typing import ClassVar, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from tactedge.train.loop import StepContext
from tactedge.train.methods.batch import MaskKind, MethodBatch
from tactedge.train.methods.ema import update_momentum
from tactedge.train.methods.latent import LatentSpec, encode
from tactedge.train.methods.predictor import Predictor
from tactedge.train.methods.sparse import SparseEncoder
from tactedge.train.model import ModelConfig, TacNetEncoder
from tactedge.train.schedules import cosine_schedule

__all__ = ["COLLAPSE_FRACTION", "JEPA"]

COLLAPSE_FRACTION = 0.1  # warn when the target spread falls below 10 % of 1/sqrt(C)
Loss = Literal["l2", "smooth_l1"]


class JEPA(nn.Module):
    name = "jepa"
    masks: ClassVar[MaskKind | None] = "jepa"

    def __init__(self, encoder: TacNetEncoder, spec: LatentSpec, cfg: ModelConfig,
                 loss: Loss = "l2", momentum: tuple[float, float] = (0.996, 1.0),
                 keep: Literal["target", "context"] = "target") -> None:
        super().__init__()
        self.encoder = encoder
        self.spec = spec
        self.context = SparseEncoder(encoder, spec)
        self.target = copy.deepcopy(encoder)
        self.target.requires_grad_(False)
        kx = min(3, spec.taxels if spec.taxels % 2 else spec.taxels - 1)
        self.predictor = Predictor(spec.channels, blocks=3, kernel=(3, max(1, kx)))
        self.loss_kind, self.momentum, self.keep = loss, momentum, keep

    def forward(self, batch: MethodBatch) -> tuple[Tensor, dict[str, float]]:
        assert batch.visible is not None and batch.targets is not None
        z_ctx, seen = self.context(batch.x, batch.visible)
        pred = F.normalize(self.predictor(z_ctx, seen).float(), dim=1)
        with torch.no_grad():
            target = F.normalize(encode(self.target, batch.x, self.spec).float(), dim=1)
        where = batch.targets.any(dim=1).to(pred.dtype)[:, None, :, None]  # [B, 1, t, 1]
        if self.loss_kind == "l2":
            err = ((pred - target) ** 2).sum(dim=1, keepdim=True)
        else:
            err = F.smooth_l1_loss(pred, target, reduction="none").sum(dim=1, keepdim=True)
        weight = where.expand_as(err)
        loss = (err * weight).sum() / weight.sum().clamp_min(1)
        spread = target.detach().transpose(0, 1).reshape(target.shape[1], -1).std(dim=1)
        # loss_weight: the loss's denominator, so data-parallel ranks weigh their losses right
        return loss, {"target_std": float(spread.mean()), "loss_weight": float(weight.sum())}

    def after_step(self, ctx: StepContext) -> None:
        m = cosine_schedule(ctx.global_step, ctx.max_steps, *self.momentum)
        update_momentum(self.encoder, self.target, m)

    def kept_encoder(self) -> TacNetEncoder:
        return self.target if self.keep == "target" else self.encoder

    def collapse_threshold(self) -> float:
        return float(COLLAPSE_FRACTION / self.spec.channels**0.5)
