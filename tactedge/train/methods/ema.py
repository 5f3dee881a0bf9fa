"""The JEPA target encoder's exponential moving average (lightly's ``update_momentum``)."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["update_momentum"]


@torch.no_grad()
def update_momentum(model: nn.Module, model_ema: nn.Module, m: float) -> None:
    """``ema ← m · ema + (1 − m) · model`` for every parameter (buffers are left alone:
    the target encoder's BatchNorm tracks the full-input batches it is fed itself)."""
    for p_ema, p in zip(model_ema.parameters(), model.parameters(), strict=True):
        p_ema.mul_(m).add_(p.detach(), alpha=1.0 - m)
