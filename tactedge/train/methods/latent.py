"""Which latent map the self-supervised losses see, and where its time axis comes from.

TacNet-II collapses time to 1 (``[B, 128, 1, T]``), so a time mask has nothing to
land on there. Two answers, chosen by ``--latent``:

* ``prepool`` (default): the map before the last pool,
  ``encoder.forward_features(x, upto="prepool")`` — ``[B, 128, 10, T]`` on
  1000-step windows; a real time axis (the study's own future-work proposal).
* ``reshape``: the study's "downsampling trick" — the encoder output's channels
  folded into time, ``[B, 128, 1, T] -> [B, 128 / r, r, T]`` (``r = 16`` by
  default); a hypothesis: nothing makes channel groups temporal.

Both pretrain every parameter of the encoder (the last pool has none), so
fine-tuning starts from the same encoder either way.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
from torch import Tensor

from tactedge.errors import ConfigError
from tactedge.train.masks import latent_cells
from tactedge.train.model import ModelConfig, TacNetEncoder

__all__ = ["LatentKind", "LatentSpec", "encode", "latent_spec"]

LatentKind = Literal["prepool", "reshape"]
MIN_POSITIONS = 2  # a time axis of one position cannot be masked


@dataclass(frozen=True)
class LatentSpec:
    kind: LatentKind
    channels: int  # C' of [B, C', t, T]
    positions: int  # t
    taxels: int
    length: int  # input steps L
    pools: tuple[int, ...] = ()  # time pools in front of a prepool latent

    def cells(self) -> npt.NDArray[np.int64]:
        """``int64 [L]``: the latent position of every input step (for the masker)."""
        if self.kind == "prepool":
            return latent_cells(self.length, pools=self.pools)
        return latent_cells(self.length, positions=self.positions)


def latent_spec(cfg: ModelConfig, kind: str, reshape_positions: int = 16) -> LatentSpec:
    """The latent ``kind`` of an encoder config, refused where this window cannot supply it."""
    c = cfg.channels[-1]
    if kind == "prepool":
        t = cfg.length
        for p in cfg.pools[:-1]:
            t = -(-t // p)
        if t < MIN_POSITIONS:
            raise ConfigError(
                f"latent 'prepool' has {t} time position at window length {cfg.length} "
                f"(pools {list(cfg.pools)}): nothing for a time mask to land on; use a longer "
                "window or --latent reshape"
            )
        return LatentSpec("prepool", c, t, cfg.taxels, cfg.length, tuple(cfg.pools[:-1]))
    if kind == "reshape":
        r = reshape_positions
        if r < MIN_POSITIONS or c % r or r > cfg.length:
            raise ConfigError(
                f"latent 'reshape' cannot fold {c} channels into {r} time positions at window "
                f"length {cfg.length}: r must divide {c}, be >= {MIN_POSITIONS} and <= the window"
            )
        return LatentSpec("reshape", c // r, r, cfg.taxels, cfg.length)
    raise ConfigError(f"unknown latent {kind!r} (prepool | reshape)")


def encode(encoder: TacNetEncoder, x: Tensor, spec: LatentSpec) -> Tensor:
    """``x: [B, 1, L, T]`` -> the latent ``[B, C', t, T]`` of ``spec``."""
    if spec.kind == "prepool":
        return encoder.forward_features(x, upto="prepool")
    return fold(encoder(x), spec)


def fold(z: Tensor, spec: LatentSpec) -> Tensor:
    """The reshape trick on an encoder output ``[B, C, 1, T]`` -> ``[B, C / r, r, T]``."""
    b = z.shape[0]
    return z.reshape(b, spec.channels, spec.positions, spec.taxels)
