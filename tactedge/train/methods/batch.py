"""What a pretraining step hands a method: windows and, for MAE/JEPA, their time masks."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from tactedge.train.masks import MaskSet

__all__ = ["MethodBatch"]


@dataclass(frozen=True)
class MethodBatch:
    """``x: [B, 1, L, T]``; ``visible: [B, L]``, ``visible_latent: [B, t]``,
    ``targets: [B, n, t]`` (bool; see :class:`tactedge.train.masks.MaskSet`)."""

    x: Tensor
    visible: Tensor | None = None
    visible_latent: Tensor | None = None
    targets: Tensor | None = None

    @classmethod
    def of(cls, x: Tensor, masks: MaskSet | None) -> MethodBatch:
        if masks is None:
            return cls(x)
        dev = x.device
        return cls(x, torch.from_numpy(masks.visible).to(dev),
                   torch.from_numpy(masks.visible_latent).to(dev),
                   torch.from_numpy(masks.targets).to(dev))
