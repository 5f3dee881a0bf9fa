"""MAE: the encoder sees the window with time blocks hidden; in latent space a learnable
token replaces the hidden positions; the decoder reconstructs; L2 on the hidden steps only.

The study (after He et al. 2022, on a CNN): mask ratio 75–80 % in its text, 70 % in
Table I (``--mask-ratio``). The encoder is dense on ``x · m`` (hidden steps are 0, as the
normalized mean); a latent position is "hidden" when no step under it was seen.
"""

from __future__ import annotations

from typing import ClassVar

import torch
from torch import Tensor, nn

from tactedge.train.methods.batch import MaskKind, MethodBatch
from tactedge.train.methods.decoder import Decoder
from tactedge.train.methods.latent import LatentSpec, encode
from tactedge.train.model import ModelConfig, TacNetEncoder

__all__ = ["MAE"]


class MAE(nn.Module):
    name = "mae"
    masks: ClassVar[MaskKind | None] = "mae"

    def __init__(self, encoder: TacNetEncoder, spec: LatentSpec, cfg: ModelConfig) -> None:
        super().__init__()
        self.encoder = encoder
        self.spec = spec
        self.decoder = Decoder(spec, cfg)
        self.mask_token = nn.Parameter(torch.zeros(spec.channels))
        nn.init.normal_(self.mask_token, std=0.02)

    def forward(self, batch: MethodBatch) -> tuple[Tensor, dict[str, float]]:
        """(mean squared error over the hidden steps, all taxels; metrics)."""
        assert batch.visible is not None and batch.visible_latent is not None
        x = batch.x
        seen = batch.visible.to(x.dtype)[:, None, :, None]  # [B, 1, L, 1]
        z = encode(self.encoder, x * seen, self.spec)
        keep = batch.visible_latent.to(z.dtype)[:, None, :, None]  # [B, 1, t, 1]
        z = z * keep + self.mask_token.to(z.dtype)[None, :, None, None] * (1 - keep)
        x_hat = self.decoder(z).float()
        hidden = (1 - seen).expand_as(x)
        loss = (((x_hat - x) ** 2) * hidden).sum() / hidden.sum().clamp_min(1)
        # loss_weight: the loss's denominator, so data-parallel ranks weigh their losses right
        return loss, {"hidden": float(hidden.mean()), "loss_weight": float(hidden.sum())}

    def kept_encoder(self) -> TacNetEncoder:
        return self.encoder
