"""Supervised training of TacNet-II (or the linear baseline) into a RUN_DIR.

One call, :func:`train_supervised`, does the whole protocol: load the dataset,
refuse bad input (see :mod:`tactedge.data.prepare`), draw the study's split,
fit the robot's :class:`Normalizer` on the training part, train with Adam under
a :class:`~tactedge.train.profiles.Profile`, keep the checkpoint with the best
validation accuracy (ties: lower validation loss), score it on the fixed test
set, and write the run atomically (``model.pt``, ``split.json``, then
``config.json``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F

from tactedge._version import __version__
from tactedge.data import Dataset, load_dataset
from tactedge.data.prepare import fit_normalizer, normalize, supervised_labels
from tactedge.data.splits import Splits, make_group_splits, make_splits, split_kind
from tactedge.errors import ConfigError, DatasetError
from tactedge.preprocess import Normalizer
from tactedge.runtime.scoring import classification_report
from tactedge.train import finetune
from tactedge.train.augment import Augmentation, SensorAugment, augment_rng
from tactedge.train.device import memory_layout, resolve_device, resolve_precision
from tactedge.train.encoder_ckpt import ENCODER_FILE
from tactedge.train.evaluate import loss_and_accuracy, predict_logits
from tactedge.train.loop import (
    Evaluation,
    LoopConfig,
    LoopResult,
    StepContext,
    StepOut,
    seed_everything,
    train_loop,
)
from tactedge.train.model import ModelConfig, TacNet, TactileModel, build_model
from tactedge.train.profiles import Profile, lr_at
from tactedge.train.resume import Resume, data_identity
from tactedge.train.run import RUN_FORMAT, save_run
from tactedge.train.scaffold import RunScaffold

__all__ = [
    "FitResult",
    "TrainRequest",
    "fit",
    "resolve_device",
    "resolve_precision",
    "seed_everything",
    "train_supervised",
]


@dataclass(frozen=True)
class TrainRequest:
    data: Path
    out: Path
    profile: Profile
    split: str = "full"
    seed: int = 0
    device: str = "auto"
    arch: str = "tacnet"
    threads: int | None = None
    model: dict[str, Any] = field(default_factory=dict)  # ModelConfig overrides
    force: bool = False
    progress: bool = True
    precision: str = "auto"  # auto | fp32 | bf16 (mixed precision; weights stay fp32)
    init: Path | None = None  # an ENC_DIR to fine-tune from (tactedge.train.finetune)
    resume: Path | None = None  # keep an epoch checkpoint here; a rerun goes on from it
    augment: Augmentation = field(default_factory=Augmentation)  # off unless asked for
    hold_out: str | None = None  # a provenance key: test (and val) on whole held-out groups


FitResult = LoopResult  # the name fit() has always returned


def fit(
    model: TactileModel,
    x_train: npt.NDArray[np.float32],
    y_train: npt.NDArray[np.int64],
    x_val: npt.NDArray[np.float32],
    y_val: npt.NDArray[np.int64],
    profile: Profile,
    device: torch.device,
    seed: int,
    progress: bool = True,
    precision: str = "fp32",
    param_groups: list[dict[str, Any]] | None = None,
    resume: Resume | None = None,
    augment: SensorAugment | None = None,
) -> FitResult:
    """Train in place; return the best state_dict, the per-epoch history and how it ended.

    ``x_*: [N, L, T]`` normalized windows; the best epoch has the best validation
    accuracy (ties: lower loss), or is the last without validation samples; Ctrl-C
    after the first epoch keeps the best so far (``"interrupted"``). ``param_groups``
    replaces ``model.parameters()`` for Adam (fine-tuning's encoder ``lr_scale``);
    ``resume`` keeps an epoch checkpoint (:mod:`tactedge.train.resume`); ``augment``
    redraws each training batch through a random sensor seeded by (seed, epoch, step).
    """
    if x_train.shape[0] < 2:
        raise ConfigError(f"need at least 2 training samples, got {x_train.shape[0]}")
    layout = memory_layout(device)
    model.to(device)
    model.to(memory_format=layout)  # type: ignore[call-overload]
    xt, yt = torch.from_numpy(x_train).to(device), torch.from_numpy(y_train).to(device)
    xv, yv = torch.from_numpy(x_val).to(device), torch.from_numpy(y_val).to(device)
    # Adam with coupled L2 (weight_decay), as the original TF training's L2 loss.
    groups: Any = param_groups if param_groups is not None else model.parameters()
    opt = torch.optim.Adam(groups, lr=profile.lr, weight_decay=profile.weight_decay)

    def step(idx: npt.NDArray[np.int64], ctx: StepContext) -> StepOut:
        it = torch.from_numpy(idx).to(device)
        xb, yb = xt[it, None].contiguous(memory_format=layout), yt[it]
        if augment is not None:
            xb = augment(xb, augment_rng(seed, ctx.epoch, ctx.step))
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16"):
            logits, _ = model(xb)
        loss = F.cross_entropy(logits.float(), yb)
        correct = float((logits.detach().argmax(1) == yb).sum())
        return StepOut(loss, int(idx.size), {"accuracy": correct})

    def evaluate(epoch: int) -> Evaluation:
        if xv.shape[0] == 0:  # nothing to select on: the last epoch wins
            # (no val_* metrics: the run says it had no validation set, not "0.000")
            return Evaluation((float(epoch), 0.0), {})
        val_loss, val_acc = loss_and_accuracy(model, xv, yv, max(64, profile.batch_size))
        return Evaluation((val_acc, -val_loss), {"val_loss": val_loss, "val_accuracy": val_acc})

    cfg = LoopConfig(profile.epochs, profile.batch_size, seed, profile.patience)
    return train_loop(
        model, opt, xt.shape[0], step, lambda ctx: lr_at(profile, ctx.epoch - 1), cfg,
        evaluate=evaluate, progress=progress, resume=resume,
    )


def _model_config(req: TrainRequest, length: int, taxels: int, classes: int) -> ModelConfig:
    base = {"length": length, "taxels": taxels, "classes": classes, "arch": req.arch}
    overrides = {k: v for k, v in req.model.items() if k not in base}
    return ModelConfig.from_dict({**ModelConfig().to_dict(), "pools": [], **overrides, **base})


def _method(cfg: ModelConfig, enc: dict[str, Any] | None) -> str:
    if enc is not None:
        return str(enc["method"])
    return "linear" if cfg.arch == "linear" else "supervised"


def _init_summary(req: TrainRequest, enc: dict[str, Any] | None,
                  groups: list[dict[str, Any]] | None) -> dict[str, Any] | None:
    """What a fine-tuned run started from (None for a run from random weights)."""
    if enc is None or req.init is None:
        return None
    timing, metrics = enc.get("timing", {}), enc.get("metrics", {})
    return {
        "encoder": str(Path(req.init).resolve()),
        "method": enc["method"],
        "latent": enc.get("pretrain", {}).get("latent"),
        "profile": enc.get("profile", {}).get("name"),
        "seed": enc.get("seed"),
        "split": enc.get("split"),
        "data": enc.get("data", {}).get("path"),
        "pretrain_epochs": metrics.get("epochs_run"),
        "pretrain_seconds": timing.get("fit_seconds"),
        "encoder_lr_scale": groups[0]["lr_scale"] if groups else 1.0,
    }


def _draw_splits(req: TrainRequest, ds: Dataset, labels: npt.NDArray[np.int64],
                 k: int) -> Splits:
    """The study's split (``req.split``), or whole provenance groups held out
    (``req.hold_out``, e.g. ``"day"``): :mod:`tactedge.data.splits`."""
    if req.hold_out is None:
        return make_splits(labels, req.split, req.seed, n_classes=k)
    if req.split != "full":
        raise ConfigError(f"--hold-out {req.hold_out} draws its own test/val/train parts; it "
                          f"cannot be combined with --split {req.split}")
    col = ds.provenance.get(req.hold_out)
    if col is None:
        raise DatasetError(f"the dataset has no provenance {req.hold_out!r} to hold out by "
                           f"(it has: {', '.join(sorted(ds.provenance)) or 'none'})")
    return make_group_splits(labels, col, req.hold_out, req.seed, n_classes=k)


@dataclass(frozen=True)
class _Prepared:
    """The dataset cut and normalized for one run: ``x_*: [N, L, T]``, ``y_*: [N]``."""

    ds: Dataset
    labels: npt.NDArray[np.int64]
    n_nonfinite: int
    splits: Splits
    norm: Normalizer
    enc: dict[str, Any] | None  # the ENC_DIR's config when fine-tuning (--init)
    x: tuple[npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.float32]]
    y: tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.int64]]

    @property
    def length(self) -> int:
        return int(self.ds.samples.shape[1])


def _prepare(req: TrainRequest) -> _Prepared:
    """Load, label and split the data; normalize it with the run's normalizer (fitted on
    the training part, or the pretrained encoder's when fine-tuning)."""
    ds = load_dataset(Path(req.data))
    labels, n_nonfinite = supervised_labels(ds)
    splits = _draw_splits(req, ds, labels, len(ds.class_names))
    enc = None
    if req.init is not None:
        enc = finetune.read_init(req.init, req.arch, req.model, ds.geometry.to_dict(),
                                 ds.samples.shape[1])
        finetune.check_no_leak(enc, req.init, Path(req.data), splits.test)
        norm = Normalizer.from_dict(enc["normalization"])  # fitted once, on the pretraining data
    else:
        norm = fit_normalizer(ds, splits.train)
    parts = (splits.train, splits.val, splits.test)
    x_tr, x_va, x_te = (normalize(norm, ds, idx) for idx in parts)
    y_tr, y_va, y_te = (labels[idx] for idx in parts)
    return _Prepared(ds, labels, n_nonfinite, splits, norm, enc, (x_tr, x_va, x_te),
                     (y_tr, y_va, y_te))


def _augmenter(req: TrainRequest, prep: _Prepared) -> SensorAugment | None:
    if not req.augment.active:
        return None
    norm = prep.norm
    return SensorAugment(req.augment, norm.offset, norm.inv_scale,
                         SensorAugment.fit_base(prep.x[0]), norm.clip, norm.adc_max)


def _build(req: TrainRequest, prep: _Prepared
           ) -> tuple[ModelConfig, TactileModel, list[dict[str, Any]] | None]:
    """The model (from random weights, or the pretrained encoder's) and, when fine-tuning,
    its Adam parameter groups."""
    k = len(prep.ds.class_names)
    if prep.enc is not None and req.init is not None:
        cfg = finetune.init_config(prep.enc, req.model, k)
        model = build_model(cfg)
        assert isinstance(model, TacNet)
        finetune.load_init(model, req.init)
        return cfg, model, finetune.param_groups(model, str(prep.enc["method"]))
    cfg = _model_config(req, prep.length, prep.ds.geometry.taxels, k)
    return cfg, build_model(cfg), None


def _identity(req: TrainRequest, prep: _Prepared, cfg: ModelConfig) -> dict[str, Any]:
    """What a training run's epoch checkpoint must match to be resumed."""
    return {"kind": "train", "data": data_identity(Path(req.data)), "split": prep.splits.name,
            "augment": req.augment.to_dict(), "seed": req.seed,
            "profile": req.profile.to_dict(), "model": cfg.to_dict(),
            "init": data_identity(Path(req.init) / ENCODER_FILE) if req.init else None}


def _records(req: TrainRequest, prep: _Prepared) -> dict[str, Any]:
    """The run config's ``data`` and ``split`` records."""
    ds, splits = prep.ds, prep.splits
    return {
        "data": {
            "path": str(Path(req.data).resolve()),
            "sha256": data_identity(Path(req.data))["sha256"],  # what eval matches files by
            "samples": int(ds.samples.shape[0]),
            "labelled": int((prep.labels >= 0).sum()),
            "nonfinite_samples": prep.n_nonfinite,
            "meta": ds.meta,
        },
        "split": {
            "name": splits.name,
            "seed": splits.seed,
            "sizes": {p: int(v.size) for p, v in splits.parts().items()},
            "kind": split_kind(splits.name),
            "hold_out": req.hold_out,
        },
    }


def _config(req: TrainRequest, prep: _Prepared, cfg: ModelConfig,
            groups: list[dict[str, Any]] | None, result: LoopResult, test: dict[str, Any],
            run: RunScaffold) -> dict[str, Any]:
    """The run's ``config.json``."""
    best = result.history[result.best_epoch - 1]
    records = _records(req, prep)
    return {
        "format": RUN_FORMAT,
        "model": cfg.to_dict(),
        "geometry": prep.ds.geometry.to_dict(),
        "window": {"length": prep.length, "stride": max(1, prep.length // 4)},
        "normalization": prep.norm.to_dict(),
        "class_names": list(prep.ds.class_names),
        "data": records["data"],
        "split": records["split"],
        "augment": req.augment.to_dict(),
        "method": _method(cfg, prep.enc),
        "init": _init_summary(req, prep.enc, groups),
        "profile": req.profile.to_dict(),
        "seed": req.seed,
        "code_version": __version__,
        "metrics": {
            "test_accuracy": test["accuracy"],
            "val_accuracy": best.get("val_accuracy"),  # None: no validation set
            "best_epoch": result.best_epoch,
            "epochs_run": len(result.history),
            "stopped": result.stopped,
            "test": test,
        },
        "timing": run.timing(result),
        "history": result.history,
    }


def train_supervised(req: TrainRequest) -> dict[str, Any]:
    """Run the whole protocol of the module docstring; return the run's config."""
    run = RunScaffold.open(Path(req.out), "a run", req.force, req.resume, req.threads)
    if req.init is not None and req.arch != "tacnet":
        raise ConfigError(
            f"--init fine-tunes a pretrained TacNet-II encoder; --model {req.arch} has no encoder"
        )
    run.on(resolve_device(req.device), req.precision)
    prep = _prepare(req)
    augment = _augmenter(req, prep)
    seed_everything(req.seed)
    cfg, model, groups = _build(req, prep)
    resume = run.checkpoint(_identity(req, prep, cfg))
    (x_tr, x_va, x_te), (y_tr, y_va, y_te) = prep.x, prep.y
    result = run.fit(lambda: fit(
        model, x_tr, y_tr, x_va, y_va, req.profile, run.device, req.seed, req.progress,
        run.precision, param_groups=groups, resume=resume, augment=augment,
    ))
    model.load_state_dict(result.state)
    logits = predict_logits(model, x_te, str(run.device))
    test = classification_report(y_te, logits.argmax(1), prep.ds.class_names)
    model.to("cpu")
    model.to(memory_format=torch.contiguous_format)  # type: ignore[call-overload]
    config = _config(req, prep, cfg, groups, result, test, run)
    run.finish(result, lambda: save_run(run.out, model, config, prep.splits))
    return config
