"""CNN-JEPA's predictor: a learnable mask token at hidden positions, then depthwise-separable
conv blocks (Kalapos & Gyires-Tóth 2024): 3 × [depthwise conv, pointwise conv, BN, ReLU]."""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["Predictor"]


class Predictor(nn.Module):
    """``forward(z [B, C, t, T], seen bool [B, t]) -> [B, C, t, T]`` predicted at every position."""

    def __init__(self, channels: int, blocks: int = 3, kernel: tuple[int, int] = (3, 3)) -> None:
        super().__init__()
        self.mask_token = nn.Parameter(torch.zeros(channels))
        nn.init.normal_(self.mask_token, std=0.02)
        kt, kx = kernel
        layers: list[nn.Module] = []
        for _ in range(blocks):
            layers += [
                nn.Conv2d(channels, channels, kernel, padding=(kt // 2, kx // 2), groups=channels,
                          bias=False),
                nn.Conv2d(channels, channels, 1, bias=False),
                nn.BatchNorm2d(channels),
                nn.ReLU(inplace=True),
            ]
        self.layers = nn.Sequential(*layers)

    def forward(self, z: Tensor, seen: Tensor) -> Tensor:
        keep = seen.to(z.dtype)[:, None, :, None]
        z = z * keep + self.mask_token[None, :, None, None] * (1 - keep)
        out: Tensor = self.layers(z)
        return out
