"""What a pretraining step hands a method: windows and, for MAE/JEPA, their time masks.

:class:`MaskCollator` is the data pipeline of one step — ``(idx, ctx) -> MethodBatch``:
the windows ``x[idx]`` and the masks of (seed, epoch, step) drawn by a
:class:`~tactedge.train.masks.TimeBlockMasker`. A method never draws a mask.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor

from tactedge.train.loop import StepContext
from tactedge.train.masks import MaskSet, TimeBlockMasker

__all__ = ["MaskCollator", "MaskKind", "MethodBatch"]

MaskKind = Literal["mae", "jepa"]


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


class MaskCollator:
    """``windows: [N, L, T]`` (normalized, on the training device) -> batches with masks.

    Under torchrun a rank holds only its rows of each global batch (``windows`` is None
    and a reader supplies them): :meth:`collate` draws the global batch's masks, the same
    on every rank, and keeps this rank's rows of them."""

    def __init__(self, windows: Tensor | None, masker: TimeBlockMasker,
                 kind: MaskKind | None, seed: int) -> None:
        self.windows, self.masker, self.kind, self.seed = windows, masker, kind, seed

    def __call__(self, idx: npt.NDArray[np.int64], ctx: StepContext) -> MethodBatch:
        assert self.windows is not None, "a collator without windows collates a reader's rows"
        x = self.windows[torch.from_numpy(idx).to(self.windows.device), None]
        return self.collate(x, ctx)

    def collate(self, x: Tensor, ctx: StepContext, rows: slice | None = None,
                n_global: int | None = None) -> MethodBatch:
        """``x: [b, 1, L, T]``: the whole batch, or (``rows``) this rank's rows of a global
        batch of ``n_global`` windows."""
        if self.kind is None:
            return MethodBatch(x)
        draw = self.masker.mae if self.kind == "mae" else self.masker.jepa
        if rows is None:
            return MethodBatch.of(x, draw(int(x.shape[0]), self.seed, ctx.epoch, ctx.step))
        assert n_global is not None
        m = draw(n_global, self.seed, ctx.epoch, ctx.step)
        return MethodBatch.of(x, MaskSet(m.visible[rows], m.visible_latent[rows],
                                         m.targets[rows]))
