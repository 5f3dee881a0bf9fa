"""The sparse ("masked") context encoder of CNN-JEPA (Kalapos & Gyires-Tóth 2024).

It runs the very modules of a :class:`TacNetEncoder` (shared parameters, no
copy) with a time mask: the input is multiplied by the mask, every conv and
pool output by the mask resampled to that resolution (max-pooled: a position
is visible if any step under it is), and BatchNorm normalizes with statistics
of the **visible positions only** — zeros of hidden positions would otherwise
drag the batch mean and variance towards 0 and the encoder would learn
statistics it never sees in fine-tuning. Running statistics are updated from
the same visible-only moments, with the module's own momentum and PyTorch's
unbiased running variance.

CNN-JEPA builds its sparse encoder on SparK's (Tian et al. 2023), whose
sparse BatchNorm also normalizes over active positions only, by gathering them
and keeping the active mask in a module-level global set before each forward.
Here the mask is an argument (no global state, re-entrant) and the moments are
mask-weighted sums (static shapes, no gather). A public TactMat
re-implementation bypassed the sparse encoder altogether; this one is the
whole encoder, masked.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from tactedge.train.distributed import global_moments
from tactedge.train.methods.latent import LatentSpec, fold
from tactedge.train.model import ConvBlock, TacNetEncoder

__all__ = ["SparseEncoder", "masked_batch_norm"]


def masked_batch_norm(x: Tensor, m: Tensor, bn: nn.BatchNorm2d) -> Tensor:
    """BatchNorm of ``x: [B, C, t, T]``, moments over positions where ``m: [B, 1, t, 1]`` is 1."""
    if not bn.training:  # eval: the running statistics, as plain BatchNorm
        out: Tensor = bn(x)
        return out
    weight = m.expand(x.shape[0], 1, x.shape[2], x.shape[3])
    # over every rank's visible positions when pretraining data-parallel (one process: local)
    mean, var, n = global_moments(x, weight)
    if n < 2:  # nothing (or one value) visible: plain BN keeps the step finite
        plain: Tensor = bn(x)
        return plain
    if bn.running_mean is not None and bn.running_var is not None:
        with torch.no_grad():
            mom = bn.momentum if bn.momentum is not None else 0.1
            bn.running_mean.mul_(1 - mom).add_(mom * mean.detach())
            bn.running_var.mul_(1 - mom).add_(mom * var.detach() * n / (n - 1))
            if bn.num_batches_tracked is not None:
                bn.num_batches_tracked.add_(1)
    y = (x - mean[None, :, None, None]) / torch.sqrt(var[None, :, None, None] + bn.eps)
    if bn.affine:
        y = y * bn.weight[None, :, None, None] + bn.bias[None, :, None, None]
    return y


class SparseEncoder(nn.Module):
    """``forward(x [B, 1, L, T], visible bool [B, L]) -> (latent [B, C', t, T], seen [B, t])``."""

    def __init__(self, encoder: TacNetEncoder, spec: LatentSpec) -> None:
        super().__init__()
        self.encoder = encoder
        self.spec = spec

    def forward(self, x: Tensor, visible: Tensor) -> tuple[Tensor, Tensor]:
        m = visible.to(x.dtype)[:, None, :, None]  # [B, 1, L, 1]: all taxels of a time step
        x = x * m
        blocks: list[ConvBlock] = list(self.encoder.blocks)  # type: ignore[arg-type]
        last = len(blocks) - 1
        for i, block in enumerate(blocks):
            x = block.conv(x) * m
            x = block.act(masked_batch_norm(x, m, block.bn)) * m
            if i < last or self.spec.kind == "reshape":
                x = block.pool(x)
                pool = block.pool
                m = F.max_pool2d(m, pool.kernel_size, pool.stride, ceil_mode=True)
                x = x * m
        if self.spec.kind == "reshape":
            # One time step is left: visible if anything was; the folded positions share it.
            return fold(x, self.spec), m[:, 0, :, 0].expand(-1, self.spec.positions) > 0
        return x, m[:, 0, :, 0] > 0
