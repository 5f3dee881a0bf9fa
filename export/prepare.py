"""A training run made ready to export: its model, its test split and calibration
windows, normalized as the robot normalizes them."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.data import load_dataset
from tactedge.data.prepare import check_matches, normalize, supervised_labels
from tactedge.errors import DatasetError, ExportError
from tactedge.preprocess import Normalizer
from tactedge.train.run import load_run

__all__ = ["PreparedRun", "prepare_run"]

F32 = npt.NDArray[np.float32]


@dataclass(frozen=True)
class PreparedRun:
    """A run with its test and calibration windows, normalized as the robot does."""

    model: Any  # TacNet in eval mode
    config: dict[str, Any]
    normalizer: Any
    test_x: F32  # [n, 1, L, T]
    test_y: npt.NDArray[np.int64]
    calib_x: F32  # [m, 1, L, T], training split only
    data_path: str  # where the dataset is on this machine (never written into a bundle)
    calib_source: str  # "NAME:train" | "NAME:labelled": file names, nothing machine-specific
    train_x: F32 | None = None  # [n, L, T], the whole labelled training split (class memory)
    train_y: npt.NDArray[np.int64] | None = None


def _dataset_path(config: dict[str, Any], override: str | os.PathLike[str] | None) -> Path:
    if override is not None:
        return Path(override)
    data = config.get("data") or {}
    path = data.get("path") if isinstance(data, dict) else None
    if not path:
        raise ExportError("the run does not name its dataset; pass --data PATH")
    return Path(path)


def prepare_run(
    run_dir: str | os.PathLike[str],
    data: str | os.PathLike[str] | None = None,
    calib: str | os.PathLike[str] | None = None,
    max_calib: int = 512,
) -> PreparedRun:
    """Load a run, its test split and calibration windows from its training split.

    ``data`` overrides the dataset path recorded in the run. ``calib`` names a
    different dataset to calibrate on (all of its labelled samples are used; it must
    not be the run's test data); by default calibration uses the run's training split.
    """
    model, config, splits = load_run(run_dir)
    path = _dataset_path(config, data)
    if not path.exists():
        raise DatasetError(f"the run's dataset {path} is not there; pass --data PATH")
    ds = load_dataset(path)
    check_matches(ds, config)
    labels, _ = supervised_labels(ds)
    splits.check_fits(len(ds))
    normalizer = Normalizer.from_dict(config["normalization"])
    test = np.asarray(splits.test, dtype=np.int64)
    test = test[labels[test] >= 0]
    if test.size == 0:
        raise DatasetError("the run's test split is empty")
    test_x = normalize(normalizer, ds, test)[:, None]
    calib_source = f"{path.name}:train"
    if calib is not None and Path(calib).resolve() != path.resolve():
        cds = load_dataset(calib)
        check_matches(cds, config)
        clabels, _ = supervised_labels(cds)
        cidx = np.flatnonzero(clabels >= 0).astype(np.int64)
        calib_source = f"{Path(calib).name}:labelled"
    else:
        cds, cidx = ds, np.asarray(splits.train, dtype=np.int64)
        cidx = cidx[labels[cidx] >= 0]
    if cidx.size == 0:
        raise DatasetError("no calibration windows: the training split is empty")
    if cidx.size > max_calib:  # evenly spaced so every class is seen
        cidx = cidx[np.linspace(0, cidx.size - 1, max_calib).round().astype(np.int64)]
    calib_x = normalize(normalizer, cds, cidx)[:, None]
    train = np.asarray(splits.train, dtype=np.int64)
    train = train[labels[train] >= 0]
    return PreparedRun(
        model=model, config=config, normalizer=normalizer, test_x=test_x,
        test_y=labels[test], calib_x=calib_x, data_path=str(path), calib_source=calib_source,
        train_x=normalize(normalizer, ds, train) if train.size else None, train_y=labels[train],
    )
