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

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F

from tactedge._heap import freed_memory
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
from tactedge.train.resume import (
    Resume,
    data_identity,
    discard,
    refuse_to_replace,
    resumed_summary,
)
from tactedge.train.run import RUN_FORMAT, save_run

if TYPE_CHECKING:
    from tactedge.data import Dataset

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

    ``x_*: [N, L, T]`` normalized windows; the best epoch is chosen on validation
    accuracy (ties: lower loss); with no validation samples, the last epoch wins.
    Ctrl-C after the first epoch ends training and keeps the best epoch so far
    (``stopped == "interrupted"``), so a long run is never thrown away.
    ``param_groups`` (optional) replaces ``model.parameters()`` for Adam, e.g. an
    encoder group with ``lr_scale`` below the classifier's (fine-tuning). ``resume``
    keeps an epoch checkpoint (:mod:`tactedge.train.resume`). ``augment`` redraws each
    training batch through a random sensor (:mod:`tactedge.train.augment`), seeded by
    (seed, epoch, step); validation never is.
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


def _load(path: Path) -> Dataset:
    from tactedge.data import load_dataset

    return load_dataset(path)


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


def train_supervised(req: TrainRequest) -> dict[str, Any]:
    """Run the whole protocol of the module docstring; return the run's config."""
    from tactedge import __version__
    out = Path(req.out)
    refuse_to_replace(out, "a run", req.force, req.resume)
    if req.init is not None and req.arch != "tacnet":
        raise ConfigError(
            f"--init fine-tunes a pretrained TacNet-II encoder; --model {req.arch} has no encoder"
        )
    t_start = time.perf_counter()
    if req.threads:
        torch.set_num_threads(req.threads)
    device = resolve_device(req.device)
    precision = resolve_precision(req.precision, device)
    ds = _load(Path(req.data))
    labels, n_nonfinite = supervised_labels(ds)
    k = len(ds.class_names)
    splits = _draw_splits(req, ds, labels, k)
    length, taxels = ds.samples.shape[1], ds.geometry.taxels
    enc = None
    if req.init is not None:
        enc = finetune.read_init(req.init, req.arch, req.model, ds.geometry.to_dict(), length)
        finetune.check_no_leak(enc, req.init, Path(req.data), splits.test)
        norm = Normalizer.from_dict(enc["normalization"])  # fitted once, on the pretraining data
    else:
        norm = fit_normalizer(ds, splits.train)
    x_tr, x_va, x_te = (normalize(norm, ds, idx) for idx in (splits.train, splits.val, splits.test))
    y_tr, y_va, y_te = (labels[idx] for idx in (splits.train, splits.val, splits.test))

    augment = None
    if req.augment.active:
        augment = SensorAugment(req.augment, norm.offset, norm.inv_scale,
                                SensorAugment.fit_base(x_tr), norm.clip, norm.adc_max)

    seed_everything(req.seed)
    groups = None
    if enc is not None and req.init is not None:
        cfg = finetune.init_config(enc, req.model, k)
        model = build_model(cfg)
        assert isinstance(model, TacNet)
        finetune.load_init(model, req.init)
        groups = finetune.param_groups(model, str(enc["method"]))
    else:
        cfg = _model_config(req, length, taxels, k)
        model = build_model(cfg)
    resume = None
    if req.resume is not None:
        resume = Resume(Path(req.resume), {
            "kind": "train", "data": data_identity(Path(req.data)), "split": splits.name,
            "augment": req.augment.to_dict(),
            "seed": req.seed, "profile": req.profile.to_dict(), "model": cfg.to_dict(),
            "init": data_identity(Path(req.init) / ENCODER_FILE) if req.init else None,
            "device": device.type, "precision": precision, "code_version": __version__})
    t_fit = time.perf_counter()
    result = fit(
        model, x_tr, y_tr, x_va, y_va, req.profile, device, req.seed, req.progress, precision,
        param_groups=groups, resume=resume, augment=augment,
    )
    best_state, history, best_epoch = result.state, result.history, result.best_epoch
    fit_seconds = time.perf_counter() - t_fit + result.prior_seconds
    model.load_state_dict(best_state)
    logits = predict_logits(model, x_te, str(device))
    test = classification_report(y_te, logits.argmax(1), ds.class_names)
    model.to("cpu")
    model.to(memory_format=torch.contiguous_format)  # type: ignore[call-overload]

    best = history[best_epoch - 1]
    config: dict[str, Any] = {
        "format": RUN_FORMAT,
        "model": cfg.to_dict(),
        "geometry": ds.geometry.to_dict(),
        "window": {"length": length, "stride": max(1, length // 4)},
        "normalization": norm.to_dict(),
        "class_names": list(ds.class_names),
        "data": {
            "path": str(Path(req.data).resolve()),
            "sha256": data_identity(Path(req.data))["sha256"],  # what eval matches files by
            "samples": int(ds.samples.shape[0]),
            "labelled": int((labels >= 0).sum()),
            "nonfinite_samples": n_nonfinite,
            "meta": ds.meta,
        },
        "split": {
            "name": splits.name,
            "seed": splits.seed,
            "sizes": {p: int(v.size) for p, v in splits.parts().items()},
            "kind": split_kind(splits.name),
            "hold_out": req.hold_out,
        },
        "augment": req.augment.to_dict(),
        "method": _method(cfg, enc),
        "init": _init_summary(req, enc, groups),
        "profile": req.profile.to_dict(),
        "seed": req.seed,
        "code_version": __version__,
        "metrics": {
            "test_accuracy": test["accuracy"],
            "val_accuracy": best.get("val_accuracy"),  # None: no validation set
            "best_epoch": best_epoch,
            "epochs_run": len(history),
            "stopped": result.stopped,
            "test": test,
        },
        "timing": {
            "device": str(device),
            "precision": precision,
            "threads": torch.get_num_threads(),
            "freed_memory": freed_memory(),  # tactedge._heap: kept (reused) or returned
            "fit_seconds": round(fit_seconds, 3),
            "seconds_per_epoch": round(fit_seconds / max(1, len(history)), 3),
            "total_seconds": round(time.perf_counter() - t_start, 3),
            "cpu_count": os.cpu_count(),
            "resumed": resumed_summary(result),
        },
        "history": history,
    }
    save_run(out, model, config, splits)
    if result.stopped != "interrupted":
        discard(req.resume)  # done: a rerun must not go on from this run's epochs
    return config
