"""The RUN_DIR: what a training run leaves behind, and how to load it back.

A RUN_DIR holds three files, each written atomically (temp file, fsync,
``os.replace``) so a crash never leaves a half-written run::

    config.json   format "tactedge-run/1", model, geometry, window, normalization,
                  class_names, data, split, method, profile, seed, code_version,
                  metrics (+ history, timing)
    model.pt      the model's state_dict only (tensors; loaded with weights_only=True)
    split.json    Splits.to_dict(): the fixed test set and the train/val indices

No pickled Python objects anywhere: the config is JSON and the weights load
under ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path
from typing import Any

import torch

from tactedge.data.splits import Splits
from tactedge.errors import ConfigError, DatasetError
from tactedge.train.files import atomic_write_bytes, write_json
from tactedge.train.model import TactileModel, build_model

__all__ = [
    "RUN_FORMAT",
    "atomic_write_bytes",
    "load_run",
    "load_state",
    "read_config",
    "save_checkpoint",
    "save_run",
    "write_json",
]

RUN_FORMAT = "tactedge-run/1"
CONFIG_FILE = "config.json"
MODEL_FILE = "model.pt"
SPLIT_FILE = "split.json"
REQUIRED_KEYS = ("format", "model", "geometry", "window", "normalization", "class_names")


def save_checkpoint(path: Path, model: torch.nn.Module) -> None:
    """The model's ``state_dict`` (tensors only, CPU), atomically."""
    state = {k: v.detach().to("cpu").clone() for k, v in model.state_dict().items()}
    buf = io.BytesIO()
    torch.save(state, buf)
    atomic_write_bytes(Path(path), buf.getvalue())


def save_run(
    run_dir: Path, model: torch.nn.Module, config: dict[str, Any], splits: Splits | None
) -> None:
    """Write model.pt, split.json, then config.json (last: its presence marks a complete run)."""
    run_dir = Path(run_dir)
    missing = [k for k in REQUIRED_KEYS if k not in config]
    if missing:
        raise ConfigError(f"run config lacks {missing}")
    run_dir.mkdir(parents=True, exist_ok=True)
    save_checkpoint(run_dir / MODEL_FILE, model)
    if splits is not None:
        write_json(run_dir / SPLIT_FILE, splits.to_dict())
    write_json(run_dir / CONFIG_FILE, config)


def load_config_json(directory: str | os.PathLike[str], absent: str, noun: str) -> Any:
    """The parsed ``config.json`` of a run or an ENC_DIR (``absent``: what the folder is
    not when the file is missing; ``noun``: whose config it is, for the messages)."""
    path = Path(directory) / CONFIG_FILE
    if not path.is_file():
        raise DatasetError(f"{directory} is not {absent}: no {CONFIG_FILE}")
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: unreadable {noun} config: {exc}") from exc


def read_config(run_dir: Path) -> dict[str, Any]:
    """``config.json`` of a run, checked for format and required keys."""
    path = Path(run_dir) / CONFIG_FILE
    config = load_config_json(run_dir, "a run directory", "run")
    if not isinstance(config, dict):
        raise DatasetError(f"{path}: run config must be a JSON object")
    if config.get("format") != RUN_FORMAT:
        found = config.get("format")
        raise DatasetError(f"{path}: unknown run format {found!r}, want {RUN_FORMAT}")
    missing = [k for k in REQUIRED_KEYS if k not in config]
    if missing:
        raise DatasetError(f"{path}: run config lacks {missing}")
    return config


def load_state(path: Path, model: torch.nn.Module) -> None:
    try:
        state = torch.load(Path(path), map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises a zoo of types for a broken or foreign file
        raise DatasetError(f"{path}: unreadable checkpoint: {exc}") from exc
    if not isinstance(state, dict):
        raise DatasetError(f"{path}: checkpoint is not a state_dict")
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise DatasetError(f"{path}: checkpoint does not fit its config: {exc}") from exc


def load_run(run_dir: str | os.PathLike[str]) -> tuple[TactileModel, dict[str, Any], Splits]:
    """``(model in eval mode on CPU, config, Splits)`` of a finished run."""
    run_dir = Path(run_dir)
    config = read_config(run_dir)
    model = build_model(config["model"])
    load_state(run_dir / MODEL_FILE, model)
    model.eval()
    split_path = run_dir / SPLIT_FILE
    try:
        splits = Splits.from_dict(json.loads(split_path.read_text()))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise DatasetError(f"{split_path}: unreadable split: {exc}") from exc
    return model, config, splits
