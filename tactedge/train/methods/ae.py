"""AE: encoder + decoder, L2 reconstruction of the whole window (the study's baseline method)."""

from __future__ import annotations

from typing import ClassVar

from torch import Tensor, nn

from tactedge.train.methods.batch import MaskKind, MethodBatch
from tactedge.train.methods.decoder import Decoder
from tactedge.train.methods.latent import LatentSpec, encode
from tactedge.train.model import ModelConfig, TacNetEncoder

__all__ = ["AE"]


class AE(nn.Module):
    name = "ae"
    masks: ClassVar[MaskKind | None] = None  # no mask: the whole window is seen and reconstructed

    def __init__(self, encoder: TacNetEncoder, spec: LatentSpec, cfg: ModelConfig) -> None:
        super().__init__()
        self.encoder = encoder
        self.spec = spec
        self.decoder = Decoder(spec, cfg)

    def forward(self, batch: MethodBatch) -> tuple[Tensor, dict[str, float]]:
        """``batch.x: [B, 1, L, T]`` -> (mean squared error over every value, metrics)."""
        x = batch.x
        x_hat = self.decoder(encode(self.encoder, x, self.spec))
        loss = ((x_hat.float() - x) ** 2).mean()
        return loss, {}

    def kept_encoder(self) -> TacNetEncoder:
        return self.encoder
