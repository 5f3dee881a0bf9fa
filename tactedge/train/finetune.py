"""Fine-tuning from a pretrained encoder (``tactedge train --init ENC_DIR``).

The pieces :func:`~tactedge.train.supervised.train_supervised` uses when a run
starts from an ENC_DIR instead of random weights:

* :func:`read_init` — refusals before anything trains: ``--model linear`` (it has
  no encoder), an encoder whose geometry, window or normalization does not match
  the data, model overrides that contradict the encoder's architecture;
* :func:`check_no_leak` — a test set that holds samples the encoder was
  pretrained on (same dataset file) is refused: the reported accuracy would be
  on data the encoder has seen;
* :func:`init_config` — the classifier config: the encoder's architecture, the
  data's classes, Table I's dropout for the method (0.3 AE, 0.5 MAE/JEPA) unless
  ``--dropout`` says otherwise;
* :func:`param_groups` — Table I's learning rates: encoder at ``lr_scale`` × the
  classifier's (1.0, MAE 0.5: 5e-5 against 1e-4 in ``paper``).

The normalizer is the encoder's (fitted once on the pretraining samples), never
re-fitted: the fine-tuned run carries it on to export and the robot.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from torch import nn

from tactedge.errors import ConfigError, DatasetError
from tactedge.train.encoder_ckpt import (
    ENCODER_FILE,
    check_encoder_fits,
    read_encoder_config,
    read_indices,
)
from tactedge.train.model import ModelConfig, TacNet
from tactedge.train.profiles import TABLE_I
from tactedge.train.run import load_state

__all__ = ["check_no_leak", "init_config", "load_init", "param_groups", "read_init"]

ARCH_KEYS = ("channels", "kernel", "pools", "length", "taxels")


def read_init(enc_dir: str | os.PathLike[str], arch: str, overrides: dict[str, Any],
              geometry: dict[str, Any], length: int) -> dict[str, Any]:
    """The ENC_DIR's config, after every refusal that needs no training."""
    if arch != "tacnet":
        raise ConfigError(
            f"--init fine-tunes a pretrained TacNet-II encoder; --model {arch} has no encoder"
        )
    enc = read_encoder_config(enc_dir)
    check_encoder_fits(enc, geometry, length)
    model = enc["model"]
    for key in ARCH_KEYS:
        if key in overrides and list(np.atleast_1d(overrides[key])) != \
                list(np.atleast_1d(model[key])):
            raise ConfigError(
                f"model override {key}={overrides[key]!r} contradicts the encoder's "
                f"{model[key]!r} ({enc_dir})"
            )
    return enc


def check_no_leak(enc: dict[str, Any], enc_dir: str | os.PathLike[str], data: Path,
                  test: npt.NDArray[np.int64]) -> None:
    same = Path(str(enc.get("data", {}).get("path", ""))).resolve() == Path(data).resolve()
    if not same:
        return
    seen = np.intersect1d(read_indices(enc_dir), test)
    if seen.size:
        raise DatasetError(
            f"the encoder in {enc_dir} was pretrained on {seen.size} samples of this run's test "
            f"set (e.g. sample {int(seen[0])}): pretrain and fine-tune with the same --split "
            "and --seed, or pretrain on another corpus"
        )


def init_config(enc: dict[str, Any], overrides: dict[str, Any], classes: int) -> ModelConfig:
    method = str(enc["method"])
    dropout = overrides.get("dropout", TABLE_I[method].dropout if method in TABLE_I else 0.3)
    head = {k: v for k, v in overrides.items() if k not in ARCH_KEYS}
    return ModelConfig.from_dict({**enc["model"], **head, "dropout": dropout, "classes": classes})


def load_init(model: TacNet, enc_dir: str | os.PathLike[str]) -> None:
    load_state(Path(enc_dir) / ENCODER_FILE, model.encoder)


def param_groups(model: TacNet, method: str) -> list[dict[str, Any]]:
    scale = TABLE_I[method].encoder_lr_scale if method in TABLE_I else 1.0
    enc: list[nn.Parameter] = list(model.encoder.parameters())
    head: list[nn.Parameter] = list(model.head.parameters())
    if not enc or not head:
        raise DatasetError("a fine-tuned model needs an encoder and a head")
    return [{"params": enc, "lr_scale": scale}, {"params": head, "lr_scale": 1.0}]
