"""Training profiles: how long and how hard one supervised run trains.

* ``paper``: the study's fine-tuning protocol (Table I; original TacNet-II
  schedule): Adam, lr 1e-4 dropping to 1e-5 after 170 epochs, L2 weight decay
  1e-3, batch 36, 400 epochs; the checkpoint kept is the one with the best
  validation accuracy (early stopping as model selection, no patience cut).
* ``cpu``: the honest reduced protocol for a 2-core workstation. One TacNet-II
  epoch on the full 80 %-of-TactMat training set costs about 14 ms per sample
  (≈ 40 s) on 2 cores, so 400 epochs would take ~4.5 h. It reduces the epoch
  count to 25, and compensates with a 10× higher peak lr (1e-3) under a short
  linear warm-up and a cosine decay, a larger batch (72), and patience 8 on
  validation accuracy. Same model, same data, same weight decay.
* ``smoke``: a few epochs on whatever data is given, for CI and quick checks;
  its accuracy means nothing.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any, Literal

from tactedge.errors import ConfigError
from tactedge.train.schedules import lr_at  # re-exported: a profile's lr per epoch

__all__ = [
    "PRETRAIN_PROFILES",
    "PROFILES",
    "TABLE_I",
    "FineTuning",
    "Profile",
    "get_pretrain_profile",
    "get_profile",
    "lr_at",
]

Schedule = Literal["constant", "step", "cosine"]


@dataclass(frozen=True)
class Profile:
    name: str
    epochs: int
    batch_size: int
    lr: float
    weight_decay: float = 1e-3
    schedule: Schedule = "constant"
    warmup_epochs: int = 0
    step_epoch: int = 0  # "step": lr × step_factor from this epoch on
    step_factor: float = 0.1
    patience: int | None = None  # epochs without a better val accuracy before stopping

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1:
            raise ConfigError(f"profile needs epochs, batch_size >= 1, got {self}")
        if not (self.lr > 0 and self.weight_decay >= 0):
            raise ConfigError(f"profile needs lr > 0 and weight_decay >= 0, got {self}")
        if self.schedule not in ("constant", "step", "cosine"):
            raise ConfigError(f"unknown lr schedule {self.schedule!r}")
        if self.patience is not None and self.patience < 1:
            raise ConfigError(f"patience must be >= 1 or None, got {self.patience}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def with_(self, **changes: Any) -> Profile:
        return replace(self, **changes)


PROFILES: dict[str, Profile] = {
    "smoke": Profile("smoke", epochs=3, batch_size=16, lr=1e-3, patience=None),
    "cpu": Profile(
        "cpu", epochs=25, batch_size=72, lr=1e-3, schedule="cosine", warmup_epochs=2, patience=8
    ),
    "paper": Profile(
        "paper", epochs=400, batch_size=36, lr=1e-4, schedule="step", step_epoch=170
    ),
}


def get_profile(name: str) -> Profile:
    try:
        return PROFILES[name]
    except KeyError:
        raise ConfigError(f"unknown profile {name!r}; choose one of {sorted(PROFILES)}") from None


# Pretraining (AE, MAE, JEPA). The study gives 150 epochs (Table I) but no pretraining
# batch size or learning rate; ``paper`` takes TacNet-II's (batch 36, Adam 1e-4) and
# Table I's weight decay (an inference, recorded in every ENC_DIR's profile).
PRETRAIN_PROFILES: dict[str, Profile] = {
    "smoke": Profile("smoke", epochs=2, batch_size=16, lr=1e-3),
    # 2-core workstation: ~12 epochs at batch 64 with a 10x peak lr under warm-up + cosine.
    "cpu": Profile("cpu", epochs=12, batch_size=64, lr=1e-3, schedule="cosine", warmup_epochs=1),
    "paper": Profile("paper", epochs=150, batch_size=36, lr=1e-4),
}


@dataclass(frozen=True)
class FineTuning:
    """Table I's per-method fine-tuning settings (``encoder_lr``/``classifier_lr`` at the
    ``paper`` profile's lr of 1e-4; other profiles keep the ratio)."""

    dropout: float
    encoder_lr: float
    classifier_lr: float = 1e-4

    @property
    def encoder_lr_scale(self) -> float:
        return self.encoder_lr / self.classifier_lr


TABLE_I: dict[str, FineTuning] = {
    "supervised": FineTuning(dropout=0.3, encoder_lr=1e-4),
    "ae": FineTuning(dropout=0.3, encoder_lr=1e-4),
    "jepa": FineTuning(dropout=0.5, encoder_lr=1e-4),
    "mae": FineTuning(dropout=0.5, encoder_lr=5e-5),
}


def get_pretrain_profile(name: str) -> Profile:
    try:
        return PRETRAIN_PROFILES[name]
    except KeyError:
        raise ConfigError(
            f"unknown pretraining profile {name!r}; choose one of {sorted(PRETRAIN_PROFILES)}"
        ) from None
