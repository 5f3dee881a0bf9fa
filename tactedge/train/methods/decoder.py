"""The decoder AE and MAE reconstruct the window with: the encoder in reverse.

``[B, C', t, T] -> [B, 1, L, T]``: per stage Conv (time × taxel, same padding)
→ BN → ReLU at the *low* resolution, then nearest upsampling in time, channels
mirroring the encoder (128 → 64 → 32 on TacNet-II); a last conv to one
channel at full resolution smooths the steps and gives an unbounded output
(normalized windows are signed); the extra steps of the last upsampling are
cropped. Convolving before upsampling keeps the decoder about as cheap as the
encoder (a full-resolution 64-channel conv would cost ~10× the encoder).
"""

from __future__ import annotations

import math

from torch import Tensor, nn

from tactedge.train.methods.latent import LatentSpec
from tactedge.train.model import ModelConfig

__all__ = ["Decoder", "upsampling"]


def upsampling(spec: LatentSpec, stages: int) -> tuple[int, ...]:
    """Time factors per stage whose product reaches ``L`` from ``t`` positions."""
    if spec.kind == "prepool" and len(spec.pools) == stages:
        return tuple(reversed(spec.pools))
    need = math.ceil(spec.length / spec.positions)
    f = max(1, math.ceil(need ** (1.0 / stages)))
    factors = [f] * stages
    while math.prod(factors[:-1]) * (factors[-1] - 1) >= need and factors[-1] > 1:
        factors[-1] -= 1
    return tuple(factors)


class Decoder(nn.Module):
    def __init__(self, spec: LatentSpec, cfg: ModelConfig) -> None:
        super().__init__()
        self.length = spec.length
        kernel = (cfg.time_kernel, cfg.taxel_kernel)
        pad = (kernel[0] // 2, kernel[1] // 2)
        widths = [spec.channels, *reversed(cfg.channels[:-1])]
        factors = upsampling(spec, len(widths) - 1)
        layers: list[nn.Module] = []
        for c_in, c_out, f in zip(widths[:-1], widths[1:], factors, strict=True):
            layers += [nn.Conv2d(c_in, c_out, kernel, padding=pad, bias=False),
                       nn.BatchNorm2d(c_out), nn.ReLU(inplace=True),
                       nn.Upsample(scale_factor=(f, 1), mode="nearest")]
        layers.append(nn.Conv2d(widths[-1], 1, kernel, padding=pad))
        self.layers = nn.Sequential(*layers)

    def forward(self, z: Tensor) -> Tensor:
        """``z: [B, C', t, T]`` -> reconstruction ``[B, 1, L, T]``."""
        out: Tensor = self.layers(z)
        return out[:, :, : self.length]
