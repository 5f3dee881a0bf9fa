"""One training loop for every method: epochs, batches, lr, best checkpoint, Ctrl-C.

A method hands :func:`train_loop` three things and nothing else:

* ``step(idx, ctx) -> StepOut``: forward one batch (``idx`` indexes the training
  samples) and return its loss; the loop does ``zero_grad``/``backward``/``step``.
  Masks are drawn here from ``ctx`` (seed, epoch, step), never inside a model.
* ``lr(ctx) -> float``: the learning rate of this step (a pure function of the
  step; :mod:`tactedge.train.schedules`). A param group with an ``lr_scale``
  gets ``lr × lr_scale`` (fine-tuning's encoder vs classifier rates).
* optionally ``evaluate(epoch) -> Evaluation``: a score (larger is better) that
  picks the checkpoint kept, and metrics for the history. Without it the last
  epoch is kept (pretraining).

``after_step(ctx)`` runs after each optimizer step (the JEPA target encoder's
EMA update). Determinism: the batch order comes from
``numpy.random.default_rng([seed, 7])``, one permutation per epoch, and the
loop itself draws nothing else, so a seeded run repeats bit for bit on CPU.

``resume`` (a :class:`~tactedge.train.resume.Resume`) keeps an epoch checkpoint:
a run killed at any point continues from its last finished epoch, bit for bit,
and its result says how much time the earlier processes spent. With
``resume.every_epoch`` False the checkpoint is written only when a stop (Ctrl-C,
SIGTERM) ends the run: the state of the last finished epoch, held (copied, in memory)
since it ended.
"""

from __future__ import annotations

import copy
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor, nn

from tactedge._heap import freed_memory, keep_freed_memory
from tactedge.errors import ConfigError
from tactedge.machine import cpu_label
from tactedge.train.progress import Progress
from tactedge.train.resume import Resume, rng_state, set_rng_state

__all__ = [
    "Evaluation",
    "LoopConfig",
    "LoopResult",
    "LoopState",
    "StepContext",
    "StepOut",
    "batches",
    "seed_everything",
    "snapshot",
    "train_loop",
]

I64 = npt.NDArray[np.int64]
ORDER_STREAM = 7  # default_rng([seed, 7]) draws the batch order (kept from the first release)


@dataclass(frozen=True)
class StepContext:
    epoch: int  # 1-based
    step: int  # 1-based within the epoch
    global_step: int  # 0-based over the whole run
    steps_per_epoch: int
    max_steps: int
    seed: int


@dataclass(frozen=True)
class StepOut:
    loss: Tensor  # scalar to minimise
    n: int  # samples in the batch (weights the running mean)
    sums: dict[str, float] = field(default_factory=dict)  # per-batch sums -> train_<key>


@dataclass(frozen=True)
class Evaluation:
    score: tuple[float, ...]  # larger is better; picks the checkpoint kept
    metrics: dict[str, float] = field(default_factory=dict)  # into the epoch's history


@dataclass(frozen=True)
class LoopConfig:
    epochs: int
    batch_size: int
    seed: int
    patience: int | None = None  # epochs without a better score before stopping

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1:
            raise ConfigError(f"need epochs, batch_size >= 1, got {self.epochs}, {self.batch_size}")


@dataclass(frozen=True)
class LoopResult:
    state: dict[str, Tensor]  # the kept epoch's state_dict, on CPU
    history: list[dict[str, float]]
    best_epoch: int  # 1-based
    stopped: str  # "completed" | "early" (patience) | "interrupted" (Ctrl-C)
    resumed_epochs: int = 0  # epochs restored from an epoch checkpoint (0: a fresh run)
    prior_seconds: float = 0.0  # wall time of the loop in earlier processes of this run
    prior_cpu_seconds: float = 0.0  # and their CPU time
    # per process: epochs, cpu, freed_memory (tactedge._heap), seconds, cpu_seconds
    segments: tuple[dict[str, Any], ...] = ()


def seed_everything(seed: int) -> None:
    import random

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    # Reproducible convolutions on CUDA; on CPU these are already deterministic.
    torch.backends.cudnn.deterministic = True
    torch.backends.cudnn.benchmark = False


def batches(order: I64, size: int) -> list[I64]:
    """``order`` cut into batches of ``size``; a trailing batch of one waits for the next epoch
    (BatchNorm cannot train on a single sample)."""
    out = [order[i : i + size] for i in range(0, order.size, size)]
    if len(out) > 1 and out[-1].size == 1:
        out.pop()
    return out


def snapshot(module: nn.Module) -> dict[str, Tensor]:
    """A detached CPU copy of ``module.state_dict()`` (contiguous, so it saves as written)."""
    return {k: v.detach().to("cpu").contiguous().clone() for k, v in module.state_dict().items()}


def _summary(values: dict[str, float]) -> str:
    return " ".join(f"{k.removeprefix('train_')} {v:.3f}" for k, v in values.items())


@dataclass
class LoopState:
    """Everything the next epoch depends on beyond the module and the optimizer: what an
    epoch checkpoint keeps (:mod:`tactedge.train.resume`) and a stop hands back."""

    order: np.random.Generator  # the batch order, one permutation per epoch
    history: list[dict[str, float]] = field(default_factory=list)
    best: tuple[float, ...] = ()
    best_state: dict[str, Tensor] = field(default_factory=dict)
    best_epoch: int = 0  # 1-based; 0 before the first epoch
    since_best: int = 0  # epochs without a better score (patience)
    global_step: int = 0
    done: int = 0  # the last finished epoch
    ended: str = ""  # how a restored run had ended ("early"), else ""
    prior: list[dict[str, Any]] = field(default_factory=list)  # earlier processes' segments

    @classmethod
    def fresh(cls, seed: int) -> LoopState:
        return cls(np.random.default_rng([seed, ORDER_STREAM]))

    def restore(self, saved: dict[str, Any], model: nn.Module,
                optimizer: torch.optim.Optimizer) -> None:
        """Take up a run from its epoch checkpoint (``saved``: :meth:`checkpoint`'s dict)."""
        model.load_state_dict(saved["model"])
        optimizer.load_state_dict(saved["optimizer"])
        self.order.bit_generator.state = saved["order_rng"]
        set_rng_state(saved["rng"])
        self.history, self.best = list(saved["history"]), tuple(saved["best"])
        self.best_state, self.best_epoch = saved["best_state"], int(saved["best_epoch"])
        self.since_best, self.global_step = int(saved["since_best"]), int(saved["global_step"])
        self.done, self.ended = int(saved["epoch"]), str(saved["ended"])
        self.prior = list(saved["segments"])

    def checkpoint(self, epoch: int, how: str, model: nn.Module,
                   optimizer: torch.optim.Optimizer, segment: dict[str, Any]) -> dict[str, Any]:
        """What :meth:`restore` takes up, after ``epoch`` (``how``: "early" or "")."""
        return {
            "epoch": epoch, "ended": how, "model": snapshot(model),
            "optimizer": optimizer.state_dict(), "order_rng": self.order.bit_generator.state,
            "rng": rng_state(), "history": self.history, "best": list(self.best),
            "best_state": self.best_state, "best_epoch": self.best_epoch,
            "since_best": self.since_best, "global_step": self.global_step,
            "segments": [*self.prior, segment],
        }

    def result(self, stopped: str, restored: int, this: list[dict[str, Any]]) -> LoopResult:
        return LoopResult(self.best_state, self.history, self.best_epoch, stopped,
                          resumed_epochs=restored,
                          prior_seconds=sum(float(g["seconds"]) for g in self.prior),
                          prior_cpu_seconds=sum(float(g["cpu_seconds"]) for g in self.prior),
                          segments=(*self.prior, *this))

    def score(self, epoch: int, ev: Evaluation, model: nn.Module) -> bool:
        """Keep ``model`` if ``ev`` beats the best so far; True if it did."""
        if ev.score > self.best:
            self.best, self.best_epoch, self.since_best = ev.score, epoch, 0
            self.best_state = snapshot(model)
            return True
        self.since_best += 1
        return False


class _Segment:
    """The time one process spends in the loop (a resumed run sums its segments)."""

    def __init__(self, first: int) -> None:
        self.first = first
        self.t0, self.c0 = time.perf_counter(), time.process_time()

    def __call__(self, last: int) -> dict[str, Any]:
        return {"epochs": [self.first, last], "cpu": cpu_label(), "freed_memory": freed_memory(),
                "seconds": time.perf_counter() - self.t0,
                "cpu_seconds": time.process_time() - self.c0}


def _loop_resume(resume: Resume, n_samples: int, cfg: LoopConfig) -> Resume:
    """The loop's own terms belong to the run's identity too."""
    return replace(resume, identity={**resume.identity, "loop": {
        "samples": n_samples, "epochs": cfg.epochs, "batch_size": cfg.batch_size,
        "seed": cfg.seed, "patience": cfg.patience}})


def _restore(state: LoopState, resume: Resume | None, model: nn.Module,
             optimizer: torch.optim.Optimizer, cfg: LoopConfig, progress: bool,
             what: str) -> None:
    if resume is None or not resume.every_epoch:
        return
    saved = resume.load(lambda m: print(m, file=sys.stderr))
    if saved is None:
        return
    state.restore(saved, model, optimizer)
    if progress:
        print(f"resuming after {what} {state.done}/{cfg.epochs} from {resume.path}"
              + (f" (it had ended: {state.ended})" if state.ended else ""), file=sys.stderr)


def _keep(resume: Resume, checkpoint: dict[str, Any]) -> dict[str, Any] | None:
    """Write the epoch's checkpoint (``--resume``), or return it for a stop to write: a
    copy that later steps do not change (the optimizer's moments are updated in place;
    the model's state is already a snapshot, the best state is replaced, never changed)."""
    if resume.every_epoch:
        resume.save(checkpoint)
        return None
    return {**checkpoint, "optimizer": copy.deepcopy(checkpoint["optimizer"]),
            "history": list(checkpoint["history"])}


def _epoch(model: nn.Module, optimizer: torch.optim.Optimizer, state: LoopState, epoch: int,
           n_samples: int, step: Callable[[I64, StepContext], StepOut],
           lr: Callable[[StepContext], float], cfg: LoopConfig, steps_per_epoch: int,
           after_step: Callable[[StepContext], None] | None,
           bar: Progress) -> tuple[dict[str, float], float]:
    """Train one epoch; return the per-sample means of its sums and its first lr."""
    model.train()
    plan = batches(state.order.permutation(n_samples).astype(np.int64), cfg.batch_size)
    sums: dict[str, float] = {"loss": 0.0}
    seen, first_lr = 0, 0.0
    for b, idx in enumerate(plan, 1):
        ctx = StepContext(epoch, b, state.global_step, steps_per_epoch,
                          steps_per_epoch * cfg.epochs, cfg.seed)
        rate = lr(ctx)
        first_lr = rate if b == 1 else first_lr
        for group in optimizer.param_groups:
            group["lr"] = rate * group.get("lr_scale", 1.0)
        out = step(idx, ctx)
        optimizer.zero_grad(set_to_none=True)
        out.loss.backward()  # type: ignore[no-untyped-call]
        optimizer.step()
        if after_step is not None:
            after_step(ctx)
        state.global_step += 1
        sums["loss"] += float(out.loss.detach()) * out.n
        for k, v in out.sums.items():
            sums[k] = sums.get(k, 0.0) + v
        seen += out.n
        bar.step(epoch, b, len(plan), f"loss {sums['loss'] / seen:.3f}")
    return {f"train_{k}": v / max(1, seen) for k, v in sums.items()}, first_lr


def train_loop(
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    n_samples: int,
    step: Callable[[I64, StepContext], StepOut],
    lr: Callable[[StepContext], float],
    cfg: LoopConfig,
    evaluate: Callable[[int], Evaluation] | None = None,
    after_step: Callable[[StepContext], None] | None = None,
    progress: bool = True,
    what: str = "epoch",
    resume: Resume | None = None,
) -> LoopResult:
    """Train ``model`` in place over ``n_samples`` training samples (the module docstring).
    Ctrl-C after the first epoch keeps the best epoch so far (``"interrupted"``)."""
    if n_samples < 2:
        raise ConfigError(f"need at least 2 training samples, got {n_samples}")
    keep_freed_memory()  # every step frees and reallocates the same large blocks: reuse them
    steps_per_epoch = len(batches(np.arange(n_samples, dtype=np.int64), cfg.batch_size))
    state = LoopState.fresh(cfg.seed)
    resume = _loop_resume(resume, n_samples, cfg) if resume is not None else None
    _restore(state, resume, model, optimizer, cfg, progress, what)
    restored = state.done
    segment = _Segment(state.done + 1)
    bar = Progress(cfg.epochs, what=what, enabled=progress, first=segment.first)
    stopped = "completed"
    held: dict[str, Any] | None = None  # the checkpoint a stop writes (every_epoch off)
    try:
        for epoch in range(state.done + 1, cfg.epochs + 1 if not state.ended else state.done + 1):
            t0 = time.perf_counter()
            train, first_lr = _epoch(model, optimizer, state, epoch, n_samples, step, lr, cfg,
                                     steps_per_epoch, after_step, bar)
            ev = evaluate(epoch) if evaluate is not None else Evaluation((float(epoch),))
            state.history.append({"epoch": epoch, "lr": first_lr, **train, **ev.metrics,
                                  "seconds": time.perf_counter() - t0})
            improved = state.score(epoch, ev, model)
            early = cfg.patience is not None and state.since_best >= cfg.patience
            if resume is not None:
                held = _keep(resume, state.checkpoint(epoch, "early" if early else "", model,
                                                      optimizer, segment(epoch)))
            state.done = epoch
            bar.end_epoch(epoch, _summary({**train, **ev.metrics}) + (" *" if improved else ""))
            if early:
                stopped = "early"
                break
    except KeyboardInterrupt:
        if not state.best_state:
            raise
        stopped = "interrupted"
        if resume is not None and held is not None:
            resume.save(held)  # what --resume goes on from, though this run had none
        if progress:
            print(f"\ninterrupted: keeping the best epoch so far ({state.best_epoch})",
                  file=sys.stderr)
    if state.ended:
        stopped = state.ended
    this = [segment(state.done)] if state.done >= segment.first else []
    return state.result(stopped, restored, this)
