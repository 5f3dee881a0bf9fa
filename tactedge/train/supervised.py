"""Supervised training of TacNet-II (or the linear baseline) into a RUN_DIR.

One call, :func:`train_supervised`, does the whole protocol: load the dataset,
refuse bad input (see :mod:`tactedge.train.prepare`), draw the study's split,
fit the robot's :class:`Normalizer` on the training part, train with Adam under
a :class:`~tactedge.train.profiles.Profile`, keep the checkpoint with the best
validation accuracy (ties: lower validation loss), score it on the fixed test
set, and write the run atomically (``model.pt``, ``split.json``, then
``config.json``).
"""

from __future__ import annotations

import os
import random
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F

from tactedge.errors import ConfigError
from tactedge.train.evaluate import classification_report, predict_logits
from tactedge.train.model import ModelConfig, TactileModel, build_model
from tactedge.train.prepare import fit_normalizer, normalize, supervised_labels
from tactedge.train.profiles import Profile, lr_at
from tactedge.train.progress import Progress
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


@dataclass(frozen=True)
class FitResult:
    state: dict[str, torch.Tensor]  # the best epoch's state_dict, on CPU
    history: list[dict[str, float]]
    best_epoch: int  # 1-based
    stopped: str  # "completed" | "early" (patience) | "interrupted" (Ctrl-C)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    # Reproducible convolutions on CUDA; on CPU these are already deterministic.
    torch.backends.cudnn.deterministic = True
    torch.backends.cudnn.benchmark = False


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device {name!r} requested but CUDA is not available")
    try:
        return torch.device(name)
    except RuntimeError as exc:
        raise ConfigError(f"unknown device {name!r}") from exc


def resolve_precision(name: str, device: torch.device) -> str:
    """``"bf16"`` (autocast, fp32 master weights) or ``"fp32"``.

    ``auto`` picks bf16 only where the hardware does bf16 natively (CPU with
    AVX512-BF16/AMX, CUDA with bf16); there it trains ~1.6× faster per epoch on
    the 2-core reference machine (measured side by side), elsewhere it would be slower.
    """
    if name not in ("auto", "fp32", "bf16"):
        raise ConfigError(f"unknown precision {name!r} (auto | fp32 | bf16)")
    if name != "auto":
        return name
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    cpu = getattr(torch, "cpu", None)
    native = bool(cpu is not None and getattr(cpu, "_is_avx512_bf16_supported", lambda: False)())
    return "bf16" if native else "fp32"


def _batches(order: npt.NDArray[np.int64], size: int) -> list[npt.NDArray[np.int64]]:
    out = [order[i : i + size] for i in range(0, order.size, size)]
    # BatchNorm cannot train on a batch of one; that sample waits for the next epoch.
    if len(out) > 1 and out[-1].size == 1:
        out.pop()
    return out


def _evaluate(
    model: TactileModel, x: torch.Tensor, y: torch.Tensor, batch: int
) -> tuple[float, float]:
    model.eval()
    loss, correct = 0.0, 0
    with torch.inference_mode():
        for i in range(0, x.shape[0], batch):
            logits, _ = model(x[i : i + batch, None])
            loss += float(F.cross_entropy(logits, y[i : i + batch], reduction="sum"))
            correct += int((logits.argmax(1) == y[i : i + batch]).sum())
    n = max(1, x.shape[0])
    return loss / n, correct / n


def _train_epoch(
    model: TactileModel,
    opt: torch.optim.Optimizer,
    xt: torch.Tensor,
    yt: torch.Tensor,
    batches: list[npt.NDArray[np.int64]],
    layout: torch.memory_format,
    precision: str,
    bar: Progress,
    epoch: int,
) -> tuple[float, float]:
    """One pass over ``batches``; returns (mean loss, accuracy) on what it trained."""
    device = xt.device
    model.train()
    run_loss, run_correct, seen = 0.0, 0, 0
    for b, idx in enumerate(batches, 1):
        it = torch.from_numpy(idx).to(device)
        xb, yb = xt[it, None].contiguous(memory_format=layout), yt[it]
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16"):
            logits, _ = model(xb)
        loss = F.cross_entropy(logits.float(), yb)
        opt.zero_grad(set_to_none=True)
        loss.backward()  # type: ignore[no-untyped-call]
        opt.step()
        run_loss += float(loss.detach()) * idx.size
        run_correct += int((logits.detach().argmax(1) == yb).sum())
        seen += idx.size
        bar.step(epoch, b, len(batches), f"loss {run_loss / seen:.3f}")
    return run_loss / max(1, seen), run_correct / max(1, seen)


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
) -> FitResult:
    """Train in place; return the best state_dict, the per-epoch history and how it ended.

    ``x_*: [N, L, T]`` normalized windows; the best epoch is chosen on validation
    accuracy (ties: lower loss); with no validation samples, the last epoch wins.
    Ctrl-C after the first epoch ends training and keeps the best epoch so far
    (``stopped == "interrupted"``), so a long run is never thrown away.
    """
    if x_train.shape[0] < 2:
        raise ConfigError(f"need at least 2 training samples, got {x_train.shape[0]}")
    # channels-last lets oneDNN pick its fastest convolutions on CPU (measured).
    layout = torch.channels_last if device.type == "cpu" else torch.contiguous_format
    model.to(device)
    model.to(memory_format=layout)  # type: ignore[call-overload]
    xt, yt = torch.from_numpy(x_train).to(device), torch.from_numpy(y_train).to(device)
    xv, yv = torch.from_numpy(x_val).to(device), torch.from_numpy(y_val).to(device)
    # Adam with coupled L2 (weight_decay), as the original TF training's L2 loss.
    opt = torch.optim.Adam(model.parameters(), lr=profile.lr, weight_decay=profile.weight_decay)
    rng = np.random.default_rng([seed, 7])
    bar = Progress(profile.epochs, enabled=progress)
    history: list[dict[str, float]] = []
    best: tuple[float, float] = (-1.0, 0.0)  # (val accuracy, -val loss), larger is better
    best_state: dict[str, torch.Tensor] = {}
    best_epoch, since_best, stopped = 0, 0, "completed"
    try:
        for epoch in range(1, profile.epochs + 1):
            t0 = time.perf_counter()
            lr = lr_at(profile, epoch - 1)
            for group in opt.param_groups:
                group["lr"] = lr
            batches = _batches(rng.permutation(xt.shape[0]), profile.batch_size)
            loss, acc = _train_epoch(model, opt, xt, yt, batches, layout, precision, bar, epoch)
            has_val = xv.shape[0] > 0
            val_loss, val_acc = _evaluate(model, xv, yv, max(64, profile.batch_size)) \
                if has_val else (0.0, 0.0)
            history.append({
                "epoch": epoch, "lr": lr, "train_loss": loss, "train_accuracy": acc,
                "val_loss": val_loss, "val_accuracy": val_acc,
                "seconds": time.perf_counter() - t0,
            })
            score = (val_acc, -val_loss) if has_val else (float(epoch), 0.0)
            improved = score > best
            if improved:
                best, best_epoch, since_best = score, epoch, 0
                best_state = {
                    k: v.detach().to("cpu").contiguous().clone()
                    for k, v in model.state_dict().items()
                }
            else:
                since_best += 1
            bar.end_epoch(
                epoch,
                f"loss {loss:.3f} acc {acc:.3f} val_loss {val_loss:.3f} "
                f"val_acc {val_acc:.3f}{' *' if improved else ''}",
            )
            if profile.patience is not None and since_best >= profile.patience:
                stopped = "early"
                break
    except KeyboardInterrupt:
        if not best_state:
            raise
        stopped = "interrupted"
        if progress:
            print(f"\ninterrupted: keeping the best epoch so far ({best_epoch})", file=sys.stderr)
    return FitResult(best_state, history, best_epoch, stopped)


def _model_config(req: TrainRequest, length: int, taxels: int, classes: int) -> ModelConfig:
    base = {"length": length, "taxels": taxels, "classes": classes, "arch": req.arch}
    overrides = {k: v for k, v in req.model.items() if k not in base}
    return ModelConfig.from_dict({**ModelConfig().to_dict(), "pools": [], **overrides, **base})


def _load(path: Path) -> Dataset:
    from tactedge.data import load_dataset

    return load_dataset(path)


def train_supervised(req: TrainRequest) -> dict[str, Any]:
    """Run the whole protocol of the module docstring; return the run's config."""
    from tactedge import __version__
    from tactedge.data.splits import make_splits

    out = Path(req.out)
    if (out / "config.json").exists() and not req.force:
        raise ConfigError(f"{out} already holds a run; choose another --out (or --force)")
    t_start = time.perf_counter()
    if req.threads:
        torch.set_num_threads(req.threads)
    device = resolve_device(req.device)
    precision = resolve_precision(req.precision, device)
    ds = _load(Path(req.data))
    labels, n_nonfinite = supervised_labels(ds)
    k = len(ds.class_names)
    splits = make_splits(labels, req.split, req.seed, n_classes=k)
    norm = fit_normalizer(ds, splits.train)
    x_tr, x_va, x_te = (normalize(norm, ds, idx) for idx in (splits.train, splits.val, splits.test))
    y_tr, y_va, y_te = (labels[idx] for idx in (splits.train, splits.val, splits.test))

    length, taxels = ds.samples.shape[1], ds.geometry.taxels
    seed_everything(req.seed)
    cfg = _model_config(req, length, taxels, k)
    model = build_model(cfg)
    t_fit = time.perf_counter()
    result = fit(
        model, x_tr, y_tr, x_va, y_va, req.profile, device, req.seed, req.progress, precision
    )
    best_state, history, best_epoch = result.state, result.history, result.best_epoch
    fit_seconds = time.perf_counter() - t_fit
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
            "samples": int(ds.samples.shape[0]),
            "labelled": int((labels >= 0).sum()),
            "nonfinite_samples": n_nonfinite,
            "meta": ds.meta,
        },
        "split": {
            "name": splits.name,
            "seed": splits.seed,
            "sizes": {p: int(v.size) for p, v in splits.parts().items()},
        },
        "method": "linear" if cfg.arch == "linear" else "supervised",
        "profile": req.profile.to_dict(),
        "seed": req.seed,
        "code_version": __version__,
        "metrics": {
            "test_accuracy": test["accuracy"],
            "val_accuracy": best["val_accuracy"],
            "best_epoch": best_epoch,
            "epochs_run": len(history),
            "stopped": result.stopped,
            "test": test,
        },
        "timing": {
            "device": str(device),
            "precision": precision,
            "threads": torch.get_num_threads(),
            "fit_seconds": round(fit_seconds, 3),
            "seconds_per_epoch": round(fit_seconds / max(1, len(history)), 3),
            "total_seconds": round(time.perf_counter() - t_start, 3),
            "cpu_count": os.cpu_count(),
        },
        "history": history,
    }
    save_run(out, model, config, splits)
    return config
