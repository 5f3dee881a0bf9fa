"""The ENC_DIR: a pretrained TacNet-II encoder, what fine-tuning starts from.

An encoder checkpoint is a run with no head and no classes. It carries what
fine-tuning and export must inherit unchanged: the normalizer fitted once on
the pretraining data, the sensor geometry and the window. Three files, each
written atomically, ``config.json`` last (its presence marks a complete one)::

    config.json   format "tactedge-encoder/1"; model (ModelConfig.to_dict(), classes 0),
                  geometry, window {length, stride}, normalization (Normalizer.to_dict()),
                  method ("ae" | "mae" | "jepa"), pretrain (the method's settings: mask,
                  latent, loss, ...), data {path, samples, used, nonfinite_samples, meta},
                  split ({name, seed, sizes} or null for a whole unlabelled corpus),
                  profile, seed, code_version, metrics, timing, history (per epoch)
    encoder.pt    TacNetEncoder.state_dict() (keys "blocks.N.conv.weight", ...;
                  loaded with weights_only=True)
    indices.json  {"format": "tactedge-pretrain-indices/1", "indices": [...]}: the samples
                  of data.path it was pretrained on, so fine-tuning can prove that none of
                  them is in its test set

No pickled objects: JSON and a tensors-only state_dict.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.errors import DatasetError, GeometryMismatchError
from tactedge.geometry import SensorGeometry
from tactedge.train.files import write_json
from tactedge.train.model import ModelConfig, TacNetEncoder, build_encoder
from tactedge.train.run import load_config_json, load_state, save_checkpoint

__all__ = [
    "ENCODER_FORMAT",
    "check_encoder_fits",
    "load_encoder",
    "read_encoder_config",
    "read_indices",
    "save_encoder",
]

ENCODER_FORMAT = "tactedge-encoder/1"
INDICES_FORMAT = "tactedge-pretrain-indices/1"
CONFIG_FILE = "config.json"
ENCODER_FILE = "encoder.pt"
INDICES_FILE = "indices.json"
REQUIRED_KEYS = ("format", "model", "geometry", "window", "normalization", "method")


def save_encoder(
    enc_dir: Path, encoder: TacNetEncoder, config: dict[str, Any], indices: npt.ArrayLike
) -> None:
    """Write encoder.pt, indices.json, then config.json."""
    missing = [k for k in REQUIRED_KEYS if k not in config]
    if missing:
        raise DatasetError(f"encoder config lacks {missing}")
    enc_dir = Path(enc_dir)
    enc_dir.mkdir(parents=True, exist_ok=True)
    save_checkpoint(enc_dir / ENCODER_FILE, encoder)
    idx = [int(i) for i in np.asarray(indices, dtype=np.int64).reshape(-1)]
    write_json(enc_dir / INDICES_FILE, {"format": INDICES_FORMAT, "indices": idx})
    write_json(enc_dir / CONFIG_FILE, config)


def read_encoder_config(enc_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """``config.json`` of an ENC_DIR, checked for format and required keys."""
    path = Path(enc_dir) / CONFIG_FILE
    config = load_config_json(enc_dir, "an encoder checkpoint", "encoder")
    if not isinstance(config, dict) or config.get("format") != ENCODER_FORMAT:
        found = config.get("format") if isinstance(config, dict) else None
        hint = " (a fine-tuned run, not a pretrained encoder?)" if found == "tactedge-run/1" else ""
        raise DatasetError(f"{path}: format {found!r} is not {ENCODER_FORMAT}{hint}")
    missing = [k for k in REQUIRED_KEYS if k not in config]
    if missing:
        raise DatasetError(f"{path}: encoder config lacks {missing}")
    return config


def read_indices(enc_dir: str | os.PathLike[str]) -> npt.NDArray[np.int64]:
    path = Path(enc_dir) / INDICES_FILE
    try:
        doc = json.loads(path.read_text())
        if doc.get("format") != INDICES_FORMAT:
            raise ValueError(f"format {doc.get('format')!r}")
        return np.asarray(doc["indices"], dtype=np.int64).reshape(-1)
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise DatasetError(f"{path}: unreadable pretraining indices: {exc}") from exc


def load_encoder(enc_dir: str | os.PathLike[str]) -> tuple[TacNetEncoder, dict[str, Any]]:
    """``(encoder in eval mode on CPU, config)`` of an ENC_DIR."""
    config = read_encoder_config(enc_dir)
    cfg = ModelConfig.from_dict(config["model"])
    encoder = build_encoder(cfg)
    load_state(Path(enc_dir) / ENCODER_FILE, encoder)
    encoder.eval()
    return encoder, config


def check_encoder_fits(config: dict[str, Any], geometry: dict[str, Any], length: int,
                       normalization: dict[str, Any] | None = None) -> None:
    """Refuse an encoder whose geometry, window or normalization does not match the data.

    ``normalization`` (optional) is what the data would be normalized with; it
    must agree with the encoder's in mode, taxel count and ADC range.
    """
    want, got = SensorGeometry.from_dict(config["geometry"]), SensorGeometry.from_dict(geometry)
    if (want.rows, want.cols) != (got.rows, got.cols):
        raise GeometryMismatchError(
            f"the encoder was pretrained on {want.rows}×{want.cols} taxels, the data is "
            f"{got.rows}×{got.cols}"
        )
    if want.adc_max != got.adc_max:
        raise GeometryMismatchError(
            f"the encoder's normalization expects ADC values up to {want.adc_max}, the data's "
            f"geometry says {got.adc_max}: normalization does not match"
        )
    enc_len = int(config["window"]["length"])
    if enc_len != length:
        raise GeometryMismatchError(
            f"the encoder takes {enc_len}-step windows, the data has {length}-step samples"
        )
    norm = config["normalization"]
    if len(norm.get("offset", [])) != got.taxels:
        raise GeometryMismatchError(
            f"the encoder's normalization covers {len(norm.get('offset', []))} taxels, "
            f"the data has {got.taxels}"
        )
    if normalization is not None and normalization.get("mode") != norm.get("mode"):
        raise GeometryMismatchError(
            f"normalization mode {normalization.get('mode')!r} does not match the encoder's "
            f"{norm.get('mode')!r}"
        )

