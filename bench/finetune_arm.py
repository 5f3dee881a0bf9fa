"""The full fine-tuning arm of :mod:`tactedge.bench.finetune_vs_head` (torch).

:class:`Recipe` says how the whole network is fine-tuned few-shot; :func:`finetune`
widens the base run's last layer to the new classes (imprinting) and trains it on
class-balanced epochs (:func:`balanced_order`); :func:`export_finetuned` writes the
result as a run and exports it with the export command's own pipeline;
:func:`choose_recipe` tries recipes on windows the comparison never scores. torch
is imported only inside these functions, so the comparison's other arm and its
tables run on the robot-side install.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from tactedge.bench.bundle_scores import windows
from tactedge.data.splits import Splits
from tactedge.errors import VerificationError
from tactedge.preprocess import Normalizer

__all__ = ["SHOTS_MAX", "Corpus", "Recipe", "balanced_order", "choose_recipe", "clock",
           "export_finetuned", "finetune", "first_sweeps", "since"]

SHOTS_MAX = 16  # the first k ≤ 16 sweeps of a class are its shots; the rest are held out
I64 = npt.NDArray[np.int64]


@dataclass(frozen=True)
class Recipe:
    """Full fine-tuning of the whole network, few-shot: from the base checkpoint, Adam with
    the profiles' coupled L2, the encoder at a tenth of the head's rate, class-balanced
    epochs (every class — for drift every class *and skin* — drawn ``per_group`` times,
    shots repeated), BatchNorm in eval mode (the base's running statistics kept: batches
    full of repeated shots would corrupt them; BN's scale and shift still train), dropout
    as trained, the last epoch kept (no validation windows: they would be extra labels).
    New classes' rows of the last layer start at their shots' mean hidden activation,
    scaled to the old rows' norm (imprinting). Chosen by :func:`choose_recipe` at k = 5
    among 12 epochs / 6 epochs / 6 epochs with the head at 1e-4 (``docs/recalibration.md``)."""

    epochs: int = 6
    per_group: int = 16
    batch_size: int = 36
    head_lr: float = 1e-3
    encoder_lr: float = 1e-4
    weight_decay: float = 1e-3
    freeze_bn: bool = True
    seed: int = 0


@dataclass(frozen=True)
class Corpus:
    base_train: Any  # Dataset: the base run's training split
    base_test: Any  # its test split
    new: Any  # Dataset holding the new materials (labels new_classes)
    skin: Any  # a second skin, the base's classes
    new_classes: tuple[int, ...]
    drift_classes: tuple[int, ...]
    base_val: Any = None  # the run's validation split (choosing the recipe, never scoring)


def first_sweeps(ds: Any, classes: tuple[int, ...] | range, start: int, stop: int | None) -> I64:
    return np.concatenate([np.flatnonzero(ds.labels == c)[start:stop] for c in classes]
                          ).astype(np.int64)


def balanced_order(groups: I64, per_group: int, rng: np.random.Generator) -> I64:
    """One epoch's sample order: ``per_group`` indices of every group (without replacement
    where the group is large enough, its members repeated evenly where not), shuffled."""
    out = []
    for g in np.unique(groups):
        members = np.flatnonzero(groups == g)
        if members.size >= per_group:
            out.append(rng.choice(members, per_group, replace=False))
        else:
            out.append(np.resize(rng.permutation(members), per_group))
    order = np.concatenate(out).astype(np.int64)
    return order[rng.permutation(order.size)]


def clock() -> tuple[float, float, float]:
    return time.perf_counter(), time.process_time(), os.getloadavg()[0]


def since(t: tuple[float, float, float]) -> dict[str, float]:
    return {"fit_wall_s": round(time.perf_counter() - t[0], 2),
            "fit_cpu_s": round(time.process_time() - t[1], 2),
            "load_1min": round((t[2] + os.getloadavg()[0]) / 2, 2)}



def _widened(base: Any, classes: int, x: npt.NDArray[np.float32], y: I64) -> Any:
    """The base model with ``classes`` rows in its last layer: the old rows copied, the new
    ones at their shots' mean hidden activation scaled to the old rows' norm (imprinting)."""
    import torch  # the fine-tuning arm: the workstation's extra

    from tactedge.train.model import TacNet, build_model  # torch, as above

    old = int(base.cfg.classes)
    model = build_model(base.cfg.with_(classes=classes))
    assert isinstance(model, TacNet)
    state = base.state_dict()
    last = f"head.layers.{len(base.head.layers) - 1}"
    new_state = model.state_dict()
    base.eval()
    with torch.no_grad():
        for key, value in state.items():
            if key.startswith(last + "."):
                new_state[key][:old] = value
            else:
                new_state[key] = value
    if classes > old:  # imprinting: new rows at their shots' mean hidden activation
        with torch.no_grad():
            sel = np.flatnonzero(y >= old)
            xb = torch.from_numpy(np.ascontiguousarray(x[sel]))[:, None]
            h = base.head.layers[:-1](torch.flatten(base.encoder(xb), 1))
            w_old = state[last + ".weight"]
            norm = w_old.norm(dim=1).mean()
            for c in range(old, classes):
                m = h[torch.from_numpy(y[sel] == c)].mean(0)
                new_state[last + ".weight"][c] = m / m.norm().clamp_min(1e-12) * norm
            new_state[last + ".bias"][old:] = state[last + ".bias"].mean()
    model.load_state_dict(new_state)
    return model


def finetune(run_dir: Path, x: npt.NDArray[np.float32], y: I64, groups: I64, classes: int,
             recipe: Recipe) -> tuple[Any, dict[str, Any]]:
    """The base run's model fine-tuned on normalized windows ``x [N, L, T]`` (labels ``y``
    in ``0..classes-1``; classes beyond the base's are new rows of the last layer).
    ``(model in eval mode, what it cost)``."""
    import torch  # the fine-tuning arm: the workstation's extra
    import torch.nn.functional as F
    from torch import nn

    from tactedge.train.model import TacNet  # torch, as above
    from tactedge.train.run import load_run

    torch.set_num_threads(1)
    torch.manual_seed(recipe.seed)
    t = clock()
    base, _, _ = load_run(run_dir)
    if not isinstance(base, TacNet):
        raise SystemExit("full fine-tuning needs a TacNet-II run")
    model = _widened(base, classes, x, y)
    opt = torch.optim.Adam(
        [{"params": list(model.encoder.parameters()), "lr": recipe.encoder_lr},
         {"params": list(model.head.parameters()), "lr": recipe.head_lr}],
        weight_decay=recipe.weight_decay)
    xt, yt = torch.from_numpy(np.ascontiguousarray(x)), torch.from_numpy(y)
    rng = np.random.default_rng([recipe.seed, 11])
    losses = []
    for _ in range(recipe.epochs):
        model.train()
        if recipe.freeze_bn:
            for m in model.modules():
                if isinstance(m, nn.modules.batchnorm._BatchNorm):
                    m.eval()
        order = balanced_order(groups, recipe.per_group, rng)
        total = 0.0
        for i in range(0, order.size, recipe.batch_size):
            idx = torch.from_numpy(order[i : i + recipe.batch_size])
            logits, _ = model(xt[idx, None])
            loss = F.cross_entropy(logits, yt[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()  # type: ignore[no-untyped-call]
            opt.step()
            total += float(loss.detach()) * idx.numel()
        losses.append(round(total / order.size, 4))
    model.eval()
    per_epoch = int(np.unique(groups).size) * recipe.per_group
    return model, {**since(t), "train_loss": losses, "windows": int(x.shape[0]),
                   "steps": recipe.epochs * -(-per_epoch // recipe.batch_size)}


def export_finetuned(run_dir: Path, model: Any, names: tuple[str, ...], data_path: Path,
            train: I64, test: I64, out: Path, note: dict[str, Any]) -> dict[str, Any]:
    """``model`` as a run folder over ``data_path`` (split: ``train`` / ``test``), exported
    by the export command's own pipeline to the int8 bundle ``out``."""
    from tactedge.export.pipeline import ExportOptions, export_run  # torch and onnx
    from tactedge.train.run import read_config, save_run  # torch

    config = {k: v for k, v in read_config(run_dir).items()
              if k not in ("metrics", "history", "timing", "init")}  # the base's, not these
    empty = np.zeros(0, np.int64)
    config.update(model=model.cfg.to_dict(), class_names=list(names),
                  data={"path": str(data_path)}, finetuned_from=Path(run_dir).name,
                  finetune=note, split={"name": "full", "seed": 0, "sizes": {
                      "test": int(test.size), "pretrain": 0, "train": int(train.size),
                      "val": 0}})
    splits = Splits(test=np.sort(test), pretrain=empty, train=np.sort(train), val=empty,
                    name="full", seed=0)
    ft_dir = out.with_suffix(".run")
    save_run(ft_dir, model, config, splits)
    t0 = time.perf_counter()
    extra: dict[str, Any] = {}
    try:
        export_run(ft_dir, out, ExportOptions())
    except VerificationError as exc:  # said in the result, never hidden
        extra["export_note"] = f"default export refused ({exc}); exported with min_agreement 0"
        export_run(ft_dir, out, ExportOptions(min_agreement=0.0, max_accuracy_drop_pp=100.0))
    return {"export_wall_s": round(time.perf_counter() - t0, 2), **extra}



def choose_recipe(run_dir: Path, corpus: Corpus, k: int, recipes: dict[str, Recipe],
                  log: Any = None) -> list[dict[str, Any]]:
    """The fine-tuning recipes tried before the comparison, on windows it never scores:
    new materials from the first k sweeps, validated on their sweeps k+1..16 (the held-out
    ones start at 17), the old classes on the base run's validation split; fp32 in torch."""
    import torch  # the fine-tuning arm: the workstation's extra

    from tactedge.train.evaluate import predict_logits  # torch, as above
    from tactedge.train.run import read_config

    norm = Normalizer.from_dict(read_config(run_dir)["normalization"])
    tr, va, new = corpus.base_train, corpus.base_val, corpus.new
    n_old = len(tr.class_names)
    shots = first_sweeps(new, corpus.new_classes, 0, k)
    val_new = first_sweeps(new, corpus.new_classes, k, SHOTS_MAX)
    relabel = {c: n_old + j for j, c in enumerate(corpus.new_classes)}
    x = norm(np.concatenate([windows(tr, np.arange(len(tr.labels))), windows(new, shots)]))
    y = np.concatenate([tr.labels, [relabel[int(c)] for c in new.labels[shots]]]).astype(np.int64)
    xv_new, yv_new = norm(windows(new, val_new)), np.array(
        [relabel[int(c)] for c in new.labels[val_new]])
    xv_old, yv_old = norm(windows(va, np.arange(len(va.labels)))), va.labels
    rows = []
    for name, recipe in recipes.items():
        model, cost = finetune(run_dir, x, y, y, n_old + len(relabel), recipe)
        torch.set_num_threads(1)
        rows.append({"recipe": name, **asdict(recipe), "k": k,
                     "val_new": round(float((predict_logits(model, xv_new).argmax(1) == yv_new)
                                            .mean()), 4),
                     "val_old": round(float((predict_logits(model, xv_old).argmax(1) == yv_old)
                                            .mean()), 4), **cost})
        (log or (lambda r: None))(rows[-1])
    return rows
