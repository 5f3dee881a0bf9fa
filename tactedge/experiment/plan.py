"""The Table II grid's plan: its profiles, its cells and what each cell pretrains on.

One **cell** is ``(method, setting, seed)``. :func:`plan_cells` lists every cell
of a :class:`GridRequest` in run order; :func:`encoder_key` says what a cell's
encoder depends on (method, data, split and its pretraining indices, seed,
profile, code version), so cells whose pretraining data are identical share
one cached encoder. Pretraining methods plug in through :data:`PRETRAINERS`
(``"module:function"`` strings, imported when used): a function taking a
:class:`PretrainJob` and writing an encoder checkpoint directory. No torch here.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tactedge._version import __version__
from tactedge.data import load_dataset
from tactedge.data.prepare import supervised_labels
from tactedge.data.splits import make_splits
from tactedge.errors import ConfigError, DatasetError, GeometryMismatchError
from tactedge.experiment import table
from tactedge.train.profiles import Profile, get_profile

__all__ = [
    "GRID_PROFILES",
    "PRETRAINERS",
    "SETTING_ORDER",
    "Cell",
    "GridProfile",
    "GridRequest",
    "PretrainJob",
    "available_methods",
    "check_data",
    "encoder_digest",
    "encoder_key",
    "plan_cells",
    "resolve",
]

# Run order of the settings: the goals are about 95/5 and 80/20, and they fine-tune fastest.
SETTING_ORDER = ("95/5", "80/20", "50/50", "unlabelled/100")


# method -> "module:function" taking a PretrainJob; imported only when used.
PRETRAINERS: dict[str, str] = {m: "tactedge.train.pretrain:run_job" for m in ("jepa", "mae", "ae")}


@dataclass(frozen=True)
class GridProfile:
    """How long one cell trains: the fine-tuning profile and the pretraining profile's name."""

    name: str
    finetune: Profile
    pretrain: str  # the pretraining profile handed to the method


GRID_PROFILES: dict[str, GridProfile] = {
    # CI: 2 epochs of fine-tuning and of pretraining on whatever (tiny) data is given.
    "smoke": GridProfile("smoke", get_profile("smoke").with_(epochs=2), "smoke"),
    # This machine: the supervised `cpu` recipe (warm-up + cosine) for 50 epochs without
    # patience, the best validation epoch kept. The first grid used it as is (25 epochs,
    # patience 8): patience stopped cells on 36- and 108-window validation sets (noise),
    # and every JEPA 80/20 cell still had its best epoch at the last one (docs/training.md).
    "cpu": GridProfile("cpu", get_profile("cpu").with_(epochs=50, patience=None), "cpu"),
    # The study unchanged: 150 pretraining epochs, 400 fine-tuning epochs (Table I).
    "paper": GridProfile("paper", get_profile("paper"), "paper"),
}


@dataclass(frozen=True)
class PretrainJob:
    """What a pretraining method gets: pretrain on ``data`` (all of it if ``split`` is
    None, else the ``pretrain`` part of ``split`` drawn with ``seed``) into ``out``."""

    method: str
    data: Path
    split: str | None
    seed: int
    profile: str
    device: str
    threads: int | None
    out: Path
    progress: bool = False  # epoch lines on stderr (the grid points stderr at the cell's log)
    resume: Path | None = None  # an epoch checkpoint to keep (and go on from, if it exists)


@dataclass(frozen=True)
class GridRequest:
    data: Path
    out: Path
    profile: str = "cpu"
    seeds: int = 3
    unlabelled: Path | None = None
    jobs: int = 1
    device: str = "auto"
    threads: int | None = None  # per job; default cores // jobs
    methods: tuple[str, ...] = table.METHODS
    settings: tuple[str, ...] = table.SETTINGS
    progress: Callable[[str], None] | None = None
    status_seconds: float = 600.0  # how often to report the cells in progress


@dataclass(frozen=True)
class Cell:
    method: str
    setting: str
    seed: int
    # filled in by the planner for the worker
    data: Path = field(default=Path())
    data_sha256: str = ""
    unlabelled: Path | None = None
    unlabelled_sha256: str = ""
    profile: str = "cpu"
    device: str = "auto"
    threads: int | None = None
    out: Path = field(default=Path())

    @property
    def id(self) -> str:
        slug = re.sub(r"[^0-9a-z]+", "-", self.setting.lower()).strip("-")
        return f"{self.method}__{slug}__s{self.seed}"

    @property
    def split(self) -> str:
        """The labelled split fine-tuning draws (``full`` for the unlabelled corpus)."""
        return "full" if self.setting == "unlabelled/100" else self.setting



def available_methods() -> list[str]:
    """``none`` plus every method whose pretraining function imports."""
    out = ["none"]
    for m, target in PRETRAINERS.items():
        try:
            resolve(target)
        except (ImportError, AttributeError):
            continue
        out.append(m)
    return out


def resolve(target: str) -> Callable[[PretrainJob], Any]:
    module, _, name = target.partition(":")
    fn: Callable[[PretrainJob], Any] = getattr(importlib.import_module(module), name)
    return fn



def check_data(req: GridRequest) -> None:
    ds = load_dataset(req.data)
    if len(ds.class_names) < 2:
        raise DatasetError(f"{req.data}: the grid needs a labelled dataset (>= 2 classes)")
    if req.unlabelled is not None:
        un = load_dataset(req.unlabelled)
        g, h = ds.geometry, un.geometry
        if (g.rows, g.cols) != (h.rows, h.cols) or ds.length != un.length:
            raise GeometryMismatchError(
                f"the unlabelled corpus is {h.rows}×{h.cols} taxels × {un.length} steps, "
                f"the labelled data {g.rows}×{g.cols} × {ds.length}"
            )


def plan_cells(req: GridRequest) -> list[Cell]:
    """Every cell of the grid, in run order: setting (95/5 and 80/20 first: the goals are
    about them and they fine-tune fastest), then seed, then method — so a grid stopped
    early has whole seeds of the first settings rather than one seed of everything."""
    if req.profile not in GRID_PROFILES:
        raise ConfigError(f"unknown profile {req.profile!r}; choose one of {sorted(GRID_PROFILES)}")
    if req.seeds < 1 or req.jobs < 1:
        raise ConfigError(f"need seeds >= 1 and jobs >= 1, got {req.seeds}, {req.jobs}")
    bad = [m for m in req.methods if m not in table.METHODS]
    bad += [s for s in req.settings if s not in table.SETTINGS]
    if bad:
        raise ConfigError(f"unknown methods/settings {bad}; methods {list(table.METHODS)}, "
                          f"settings {list(table.SETTINGS)}")
    cells = []
    for s in SETTING_ORDER:
        if s not in req.settings:
            continue
        for seed in range(req.seeds):
            for m in table.METHODS:
                if m not in req.methods:
                    continue
                if m != "none" and s == "unlabelled/100" and req.unlabelled is None:
                    continue  # no corpus to pretrain on; the baseline needs none
                cells.append(Cell(m, s, seed))
    return cells


def encoder_key(cell: Cell) -> dict[str, Any]:
    """What the encoder of ``cell`` depends on; its SHA-256 names the cache entry."""
    if cell.setting == "unlabelled/100":
        return {"method": cell.method, "data_sha256": cell.unlabelled_sha256, "part": "all",
                "seed": cell.seed, "profile": cell.profile, "code_version": __version__}
    ds = load_dataset(cell.data)
    labels, _ = supervised_labels(ds)
    splits = make_splits(labels, cell.split, cell.seed, n_classes=len(ds.class_names))
    idx = hashlib.sha256(splits.pretrain.tobytes()).hexdigest()
    return {"method": cell.method, "data_sha256": cell.data_sha256, "part": "pretrain",
            "split": cell.split, "pretrain_indices_sha256": idx, "seed": cell.seed,
            "profile": cell.profile, "code_version": __version__}


def encoder_digest(key: Mapping[str, Any]) -> str:
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]


