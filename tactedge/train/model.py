"""TacNet-II (Tulbure & Bäuml 2018) as the study re-implements it, parametric in geometry.

The encoder is 3 × [Conv2d 15×5 (time × taxel), zero "same" padding → BatchNorm
→ ReLU → MaxPool (p, 1)] with 32 / 64 / 128 channels. On the TactMat default
(1000-step windows, 16 taxels) the pools are 10 / 10 / 10 and time goes
1000 → 100 → 10 → 1, so the encoder output is ``[B, 128, 1, 16]``, 2048 flat.

Other geometries need no code change: the pooling schedule is derived from the
window length (the smallest ``p`` with ``p³ ≥ L`` for the first two pools, the
last pool collapsing whatever time is left to exactly 1; ceil-mode pooling so
no step is dropped), and the taxel kernel width is capped at the taxel count
(largest odd width ≤ min(5, T), so "same" padding stays symmetric).

Choices this module fixes (config fields, so a run records them):

* ``head="tacnet"`` (default): dropout → FC 512 + BN + ReLU → dropout → FC K, the
  original TacNet-II head. The study only says "three fully connected layers
  with dropout" without sizes; the original head is fully specified, has fewer
  parameters to overfit the few-label splits, and folds BN into the FC on export.
  ``head="mlp3"`` gives the study's three FC layers (512 → 128 → K) for comparison.
* ``head_rank=r`` (0, off, by default) factors the head's first FC ``D × 512`` into
  ``D × r`` and ``r × 512``: ``D`` is 128 per taxel, so on large skins that layer is
  most of the model (a 6×10 skin: 3.9 M of 4.7 M weights); ``r = 64`` takes it to 0.5 M.
* The embedding ``D`` is the flattened encoder output (``128 × T``; 2048 on the
  default skin), not the head's penultimate features: it does not depend on the
  label set, so recalibration on the robot can fit a new head for new materials
  on it, and it is what the self-supervised methods pretrain.
* Dropout defaults to 0.3, Table I's value for the model without pretraining.

Everything is static given the config (no data-dependent control flow), so the
model exports to ONNX cleanly and each Conv→BN pair is foldable.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal

import torch
from torch import Tensor, nn

from tactedge.errors import ConfigError

__all__ = [
    "ConvBlock",
    "LinearBaseline",
    "ModelConfig",
    "TacNet",
    "TacNetEncoder",
    "TacNetHead",
    "TactileModel",
    "build_encoder",
    "build_model",
    "pool_schedule",
]

Arch = Literal["tacnet", "linear"]
HeadKind = Literal["tacnet", "mlp3"]
Upto = Literal["prepool", "output"]


def pool_schedule(length: int, blocks: int = 3) -> tuple[int, ...]:
    """Time pooling per block such that ``length`` steps end as exactly one.

    ``pool_schedule(1000) == (10, 10, 10)`` (the study's schedule);
    ``pool_schedule(200) == (6, 6, 6)`` (200 → 34 → 6 → 1 with ceil-mode pools).
    """
    if length < 1 or blocks < 1:
        raise ConfigError(f"pool_schedule needs length, blocks >= 1, got {length}, {blocks}")
    p = 1
    while p**blocks < length:
        p += 1
    pools = [p] * (blocks - 1)
    t = length
    for q in pools:
        t = math.ceil(t / q)
    pools.append(t)  # the last pool collapses the time left to 1
    return tuple(pools)


def _odd_cap(width: int, cap: int) -> int:
    w = max(1, min(width, cap))
    return w if w % 2 == 1 else w - 1


@dataclass(frozen=True)
class ModelConfig:
    """Everything :func:`build_model` needs; ``to_dict()`` is ``config.json["model"]``."""

    length: int = 1000
    taxels: int = 16
    classes: int = 36
    arch: Arch = "tacnet"
    channels: tuple[int, ...] = (32, 64, 128)
    kernel: tuple[int, int] = (15, 5)  # (time, taxel), before capping to the geometry
    pools: tuple[int, ...] = field(default=())  # empty: derived from ``length``
    head: HeadKind = "tacnet"
    hidden: int = 512
    dropout: float = 0.3
    head_rank: int = 0  # > 0: the head's first FC factored through this many features

    def __post_init__(self) -> None:
        if self.length < 1 or self.taxels < 1:
            raise ConfigError(f"model needs length, taxels >= 1, got {self.length}, {self.taxels}")
        if self.arch not in ("tacnet", "linear"):
            raise ConfigError(f"unknown model arch {self.arch!r} (tacnet | linear)")
        if self.classes == 0 and self.arch == "linear":
            raise ConfigError("the linear baseline has no encoder: it needs classes >= 2")
        if self.classes != 0 and self.classes < 2:
            raise ConfigError(
                f"a classifier needs at least 2 classes, got {self.classes} "
                "(0 = a headless encoder)"
            )
        if self.head not in ("tacnet", "mlp3"):
            raise ConfigError(f"unknown head {self.head!r} (tacnet | mlp3)")
        if not self.channels or any(c < 1 for c in self.channels):
            raise ConfigError(f"channels must be positive, got {self.channels}")
        if isinstance(self.head_rank, bool) or not isinstance(self.head_rank, int) \
                or self.head_rank < 0:
            raise ConfigError(f"head_rank must be an integer >= 0, got {self.head_rank!r}")
        if self.head_rank and self.arch != "tacnet":
            raise ConfigError("head_rank applies to the TacNet head; the linear baseline has none")
        if self.head_rank and self.head_rank >= self.hidden:
            raise ConfigError(f"head_rank {self.head_rank} must be below hidden {self.hidden} "
                              "(a rank that large saves nothing)")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"dropout must be within [0, 1), got {self.dropout}")
        if len(self.kernel) != 2 or min(self.kernel) < 1:
            raise ConfigError(f"kernel must be (time, taxel) >= 1, got {self.kernel}")
        if not self.pools:
            object.__setattr__(self, "pools", pool_schedule(self.length, len(self.channels)))
        if len(self.pools) != len(self.channels) or min(self.pools) < 1:
            raise ConfigError(f"pools {self.pools} must give one pool >= 1 per block")
        t = self.length
        for p in self.pools:
            t = math.ceil(t / p)
        if t != 1:
            raise ConfigError(f"pools {self.pools} leave {t} time steps of {self.length}, not 1")

    @property
    def headless(self) -> bool:
        """``classes == 0``: an encoder only (what pretraining produces), no head."""
        return self.classes == 0

    @property
    def taxel_kernel(self) -> int:
        return _odd_cap(self.kernel[1], self.taxels)

    @property
    def time_kernel(self) -> int:
        return _odd_cap(self.kernel[0], self.kernel[0])

    @property
    def embedding_dim(self) -> int:
        """``D``: flattened encoder output for TacNet, the flattened window for linear."""
        if self.arch == "linear":
            return self.length * self.taxels
        return self.channels[-1] * self.taxels

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["channels"] = list(self.channels)
        d["kernel"] = list(self.kernel)
        d["pools"] = list(self.pools)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"unknown model config keys: {sorted(unknown)}")
        kw = dict(d)
        for key in ("channels", "kernel", "pools"):
            if key in kw:
                kw[key] = tuple(int(v) for v in kw[key])
        try:
            return cls(**kw)
        except TypeError as exc:
            raise ConfigError(f"not a model config: {d!r}") from exc

    def with_(self, **changes: Any) -> ModelConfig:
        return replace(self, **changes)


class ConvBlock(nn.Module):
    """Conv2d (time × taxel, zero same padding) → BatchNorm → ReLU → MaxPool (p, 1).

    Kept as named parts so a masked (sparse) encoder can re-run them with a mask.
    """

    def __init__(self, c_in: int, c_out: int, kernel: tuple[int, int], pool: int) -> None:
        super().__init__()
        kt, kx = kernel
        self.conv = nn.Conv2d(c_in, c_out, kernel, padding=(kt // 2, kx // 2), bias=False)
        self.bn = nn.BatchNorm2d(c_out)
        self.act = nn.ReLU(inplace=True)
        # ceil_mode: no trailing step is dropped; inputs are >= 0 after ReLU so the
        # implicit -inf padding never wins.
        self.pool = nn.MaxPool2d((pool, 1), stride=(pool, 1), ceil_mode=True)

    def forward(self, x: Tensor, pool: bool = True) -> Tensor:
        y: Tensor = self.act(self.bn(self.conv(x)))
        if pool:
            y = self.pool(y)
        return y


class TacNetEncoder(nn.Module):
    """``x: [B, 1, L, T]`` → ``[B, C, 1, T]`` (``C = channels[-1]``)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        kernel = (cfg.time_kernel, cfg.taxel_kernel)
        c_in = [1, *cfg.channels[:-1]]
        specs = zip(c_in, cfg.channels, cfg.pools, strict=True)
        self.blocks = nn.ModuleList(ConvBlock(a, b, kernel, p) for a, b, p in specs)

    def forward_features(self, x: Tensor, upto: Upto = "prepool") -> Tensor:
        """The latent map: ``upto="prepool"`` is the last block before its pool,
        ``[B, C, t, T]`` (``[B, 128, 10, 16]`` on the default skin; the time axis the
        self-supervised masks land on); ``upto="output"`` is the encoder output."""
        last = len(self.blocks) - 1
        for i, block in enumerate(self.blocks):
            x = block(x, pool=(i < last or upto == "output"))
        return x

    def forward(self, x: Tensor) -> Tensor:
        return self.forward_features(x, upto="output")

    def latent_shape(self, upto: Upto = "prepool") -> tuple[int, int, int]:
        """``(C, t, T)`` of :meth:`forward_features`, known without running it."""
        t = self.cfg.length
        pools = self.cfg.pools if upto == "output" else self.cfg.pools[:-1]
        for p in pools:
            t = math.ceil(t / p)
        return (self.cfg.channels[-1], t, self.cfg.taxels)


class TacNetHead(nn.Module):
    """``z: [B, D]`` → logits ``[B, K]``; see the module docstring for the two kinds."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d, h, p, r = cfg.embedding_dim, cfg.hidden, cfg.dropout, cfg.head_rank
        # The first FC is D x H, and D grows with the skin (128 per taxel); a rank r
        # factors it as D x r then r x H, kept adjacent so that BN still folds into it.
        first: list[nn.Module] = [nn.Linear(d, h, bias=cfg.head != "tacnet")] if not r else \
            [nn.Linear(d, r, bias=False), nn.Linear(r, h, bias=cfg.head != "tacnet")]
        layers: list[nn.Module]
        if cfg.head == "tacnet":
            layers = [
                nn.Dropout(p),
                *first,
                nn.BatchNorm1d(h),
                nn.ReLU(inplace=True),
                nn.Dropout(p),
                nn.Linear(h, cfg.classes),
            ]
        else:
            h2 = max(cfg.classes, h // 4)
            layers = [
                nn.Dropout(p),
                *first,
                nn.ReLU(inplace=True),
                nn.Dropout(p),
                nn.Linear(h, h2),
                nn.ReLU(inplace=True),
                nn.Dropout(p),
                nn.Linear(h2, cfg.classes),
            ]
        self.layers = nn.Sequential(*layers)

    def forward(self, z: Tensor) -> Tensor:
        out: Tensor = self.layers(z)
        return out


class TacNet(nn.Module):
    """TacNet-II: ``forward(x [B, 1, L, T]) -> (logits [B, K], embedding [B, D])``."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = TacNetEncoder(cfg)
        self.head = TacNetHead(cfg)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        z = torch.flatten(self.encoder(x), 1)
        return self.head(z), z


class LinearBaseline(nn.Module):
    """Multinomial logistic regression on the normalized window, flattened.

    The baseline the CNN is reported beside; same call signature as :class:`TacNet`,
    the embedding being the flattened input itself (``D = L × T``).
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.fc = nn.Linear(cfg.embedding_dim, cfg.classes)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        z = torch.flatten(x, 1)
        return self.fc(z), z


TactileModel = TacNet | LinearBaseline


def build_model(model_cfg: dict[str, Any] | ModelConfig) -> TactileModel:
    """The model a ``config.json["model"]`` dict describes, freshly initialised."""
    cfg = model_cfg if isinstance(model_cfg, ModelConfig) else ModelConfig.from_dict(model_cfg)
    if cfg.headless:
        raise ConfigError("a headless config (classes 0) builds an encoder: use build_encoder")
    if cfg.arch == "linear":
        return LinearBaseline(cfg)
    return TacNet(cfg)


def build_encoder(model_cfg: dict[str, Any] | ModelConfig) -> TacNetEncoder:
    """The TacNet-II encoder of a config (headless or not), freshly initialised.

    Its state_dict keys are those of ``TacNet(cfg).encoder``, so a pretrained
    encoder loads into a classifier with ``model.encoder.load_state_dict``.
    """
    cfg = model_cfg if isinstance(model_cfg, ModelConfig) else ModelConfig.from_dict(model_cfg)
    if cfg.arch != "tacnet":
        raise ConfigError(f"arch {cfg.arch!r} has no encoder to pretrain")
    return TacNetEncoder(cfg)
