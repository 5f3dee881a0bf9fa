"""Self-supervised pretraining of the TacNet-II encoder into an ENC_DIR.

:func:`pretrain` walks named steps a reader can follow: choose the samples
(a split's ``pretrain`` part, or a whole unlabelled corpus), fit the
normalizer **once** on them, build the headless encoder and the method
(:mod:`tactedge.train.methods`), check every setting before the first step
(:func:`check_request`), run the shared :func:`~tactedge.train.loop.train_loop`
with masks drawn per step by the data pipeline, and write the ENC_DIR
(:mod:`tactedge.train.encoder_ckpt`).

Deterministic: the same request and seed give bit-identical weights on CPU
(initialisation from ``seed_everything(seed)``, batch order and masks from
numpy generators keyed by the seed).
"""

from __future__ import annotations

import hashlib
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from tactedge._version import __version__
from tactedge.data import Dataset, load_dataset
from tactedge.data.format import check_nonfinite
from tactedge.data.prepare import (
    CHUNK,
    fit_normalizer,
    normalize,
    normalizer_blocks,
    normalizer_from_blocks,
    supervised_labels,
)
from tactedge.data.shards import ShardedCorpus, is_corpus
from tactedge.data.splits import make_splits
from tactedge.errors import ConfigError, DatasetError
from tactedge.preprocess import Normalizer
from tactedge.train.corpus import ShardGroupReader, corpus_normalizer
from tactedge.train.device import resolve_device
from tactedge.train.distributed import (
    DistContext,
    ShardedReader,
    global_batchnorm,
    init_distributed,
    wrap,
)
from tactedge.train.encoder_ckpt import ENCODER_FORMAT, save_encoder
from tactedge.train.loop import (
    Evaluation,
    LoopConfig,
    LoopResult,
    StepContext,
    StepOut,
    seed_everything,
    train_loop,
)
from tactedge.train.masks import MaskSettings, TimeBlockMasker
from tactedge.train.methods import JEPA, METHODS, Method, build_method
from tactedge.train.methods.batch import MaskCollator, MethodBatch
from tactedge.train.methods.latent import LatentSpec, latent_spec
from tactedge.train.model import ModelConfig, build_encoder
from tactedge.train.profiles import Profile, get_pretrain_profile, lr_at
from tactedge.train.resume import Resume, data_identity
from tactedge.train.scaffold import RunScaffold

__all__ = [
    "CollapseWarning",
    "PretrainRequest",
    "check_request",
    "pretrain",
    "run_job",
    "select_samples",
]

I64 = npt.NDArray[np.int64]


class CollapseWarning(UserWarning):
    """The JEPA target embeddings stopped spreading (representation collapse)."""


@dataclass(frozen=True)
class PretrainRequest:
    data: Path
    out: Path
    method: str  # ae | mae | jepa
    profile: Profile
    split: str | None = None  # use this split's pretrain part (None: unlabelled=True)
    unlabelled: bool = False  # every usable sample of data (an unlabelled corpus)
    seed: int = 0
    latent: str = "prepool"  # prepool | reshape
    reshape_positions: int = 16
    masks: MaskSettings = field(default_factory=MaskSettings)
    jepa_loss: str = "l2"  # l2 (the study) | smooth_l1 (CNN-JEPA's code)
    jepa_keep: str = "target"  # target (EMA, as I-JEPA) | context
    model: dict[str, Any] = field(default_factory=dict)  # ModelConfig overrides
    device: str = "auto"
    precision: str = "fp32"
    threads: int | None = None
    force: bool = False
    progress: bool = True
    resume: Path | None = None  # keep an epoch checkpoint here; a rerun goes on from it
    shard_groups: int | None = None  # a sharded corpus: groups of shards (default: one a rank)


def select_samples(ds: Dataset | ShardedCorpus, req: PretrainRequest,
                   ) -> tuple[I64, int, dict[str, Any] | None]:
    """``(indices pretrained on, non-finite dropped, split summary or None)``."""
    if (req.split is None) == (not req.unlabelled):
        raise ConfigError("pretraining needs exactly one of --split NAME or --unlabelled")
    if isinstance(ds, ShardedCorpus):
        if not req.unlabelled:
            raise ConfigError("a sharded corpus is pretrained on whole: use --unlabelled")
        return (*ds.usable(), None)
    if req.unlabelled:
        bad = ds.nonfinite_mask()
        n_bad = check_nonfinite(bad, np.ones(len(ds), dtype=bool))
        return np.flatnonzero(~bad).astype(np.int64), n_bad, None
    assert req.split is not None
    labels, n_bad = supervised_labels(ds)
    splits = make_splits(labels, req.split, req.seed, n_classes=len(ds.class_names))
    bad = ds.nonfinite_mask()
    idx = splits.pretrain[~bad[splits.pretrain]]
    if idx.size == 0:
        raise ConfigError(
            f"split {req.split!r} leaves no pretraining samples; choose 50/50, 80/20 or 95/5, "
            "or pretrain on an unlabelled corpus with --unlabelled"
        )
    summary = {"name": splits.name, "seed": splits.seed,
               "sizes": {p: int(v.size) for p, v in splits.parts().items()}}
    return idx.astype(np.int64), n_bad, summary


def check_request(req: PretrainRequest, cfg: ModelConfig) -> tuple[LatentSpec, TimeBlockMasker]:
    """Every refusal that can be made before training starts (ConfigError naming the value)."""
    if req.method not in METHODS:
        raise ConfigError(f"unknown pretraining method {req.method!r}; choose one of {METHODS}")
    if req.jepa_loss not in ("l2", "smooth_l1"):
        raise ConfigError(f"unknown JEPA loss {req.jepa_loss!r} (l2 | smooth_l1)")
    if req.jepa_keep not in ("target", "context"):
        raise ConfigError(f"unknown JEPA encoder to keep {req.jepa_keep!r} (target | context)")
    spec = latent_spec(cfg, req.latent, req.reshape_positions)
    masker = TimeBlockMasker(spec.cells(), req.masks)  # refuses ratios and targets that cannot fit
    return spec, masker


def _model_config(req: PretrainRequest, length: int, taxels: int) -> ModelConfig:
    base = {"length": length, "taxels": taxels, "classes": 0, "arch": "tacnet"}
    overrides = {k: v for k, v in req.model.items() if k not in base}
    return ModelConfig.from_dict({**ModelConfig().to_dict(), "pools": [], **overrides, **base})


def _steps(method: Method, model: Any, collate: MaskCollator, feed: _Feed,
           dctx: DistContext, device: torch.device, precision: str,
           epoch_spread: list[tuple[float, int]]) -> Callable[[I64, StepContext], StepOut]:
    """One pretraining step over this process's batch (``feed``) with its masks."""

    def batch_of(idx: I64, ctx: StepContext) -> tuple[MethodBatch, int]:
        """The batch this process trains on, and the global batch's size."""
        if feed.reader is None:
            return collate(idx, ctx), int(idx.size)
        if isinstance(feed.reader, ShardGroupReader):  # a sharded corpus: its own shards' rows
            rows, xb, n_global = feed.reader.read(ctx)
        else:
            (rows, xb), n_global = feed.reader.read(idx), int(idx.size)  # its rows of the batch
        return collate.collate(xb, ctx, rows, n_global), n_global

    def step(idx: I64, ctx: StepContext) -> StepOut:
        batch, n_global = batch_of(idx, ctx)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16"):
            loss, metrics = model(batch)
        b = int(batch.x.shape[0])
        weight = metrics.pop("loss_weight", float(b))  # the loss's denominator (DDP weighting)
        if "target_std" in metrics:
            epoch_spread.append((metrics["target_std"], b))
        return dctx.step_out(loss.float(), b, n_global,
                             {k: v * b for k, v in metrics.items()}, weight=weight)

    return step


def _spread_check(method: Method, epoch_spread: list[tuple[float, int]],
                  spreads: list[float]) -> Callable[[int], Evaluation]:
    """Each epoch: the JEPA target embeddings' spread, with a warning when they collapse."""

    def evaluate(epoch: int) -> Evaluation:
        if epoch_spread:
            s = sum(v * n for v, n in epoch_spread) / sum(n for _, n in epoch_spread)
            spreads.append(s)
            epoch_spread.clear()
            limit = method.collapse_threshold() if isinstance(method, JEPA) else 0.0
            if s < limit:
                warnings.warn(
                    f"epoch {epoch}: target embeddings spread {s:.2e} per dimension, below "
                    f"{limit:.2e}: the JEPA representation is collapsing", CollapseWarning,
                    stacklevel=2)
        return Evaluation((float(epoch),))

    return evaluate


def _run(method: Method, feed: _Feed, masker: TimeBlockMasker, req: PretrainRequest,
         run: RunScaffold, dctx: DistContext, resume: Resume | None,
         spreads: list[float]) -> LoopResult:
    """Pretrain ``method`` over ``feed`` (every window on the device in one process, or this
    rank's reader under torchrun, with the step's masks drawn for the global batch);
    ``spreads`` gets the JEPA target spread of each epoch."""
    params = [p for p in method.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=req.profile.lr, weight_decay=req.profile.weight_decay)
    model = wrap(method, dctx)  # DistributedDataParallel under torchrun, else method itself
    epoch_spread: list[tuple[float, int]] = []
    collate = MaskCollator(feed.x, masker, method.masks, req.seed)
    step = _steps(method, model, collate, feed, dctx, run.device, run.precision, epoch_spread)
    return train_loop(
        method, opt, feed.n, step, lambda ctx: lr_at(req.profile, ctx.epoch - 1),
        LoopConfig(req.profile.epochs, req.profile.batch_size, req.seed),
        evaluate=_spread_check(method, epoch_spread, spreads),
        after_step=getattr(method, "after_step", None), progress=req.progress and dctx.main,
        what=f"{method.name} epoch", resume=resume,
    )


def _fit_normalizer(ds: Dataset, idx: I64, dctx: DistContext, chunk: int = CHUNK) -> Normalizer:
    """One normalizer for all ranks: each summarises only its share of the chunks,
    an all-reduce assembles the blocks, and every rank folds the same blocks in
    the same order, so it is the single-process normalizer bit for bit (and no
    rank ever reads the whole corpus)."""
    if not dctx.active:
        return fit_normalizer(ds, idx)
    blocks = normalizer_blocks(ds, idx, dctx.rank, dctx.world, chunk)
    summed = [dctx.all_sum(torch.from_numpy(b).to(dctx.device)).cpu().numpy() for b in blocks]
    return normalizer_from_blocks(ds, (summed[0], summed[1], summed[2]))


def _identity(req: PretrainRequest, ds: Dataset | ShardedCorpus, idx: I64,
              cfg: ModelConfig) -> dict[str, Any]:
    """What a pretraining run's epoch checkpoint must match to be resumed."""
    data = ds.identity() if isinstance(ds, ShardedCorpus) else data_identity(Path(req.data))
    return {"kind": "pretrain", "method": req.method, "data": data,
            "samples": hashlib.sha256(idx.tobytes()).hexdigest(), "split": req.split,
            "seed": req.seed, "profile": req.profile.to_dict(), "model": cfg.to_dict(),
            "latent": req.latent, "reshape_positions": req.reshape_positions,
            "masks": req.masks.to_dict(), "jepa_loss": req.jepa_loss, "jepa_keep": req.jepa_keep,
            "shard_groups": req.shard_groups, "geometry": ds.geometry.to_dict()}


@dataclass(frozen=True)
class _Feed:
    """Where the pretraining windows come from: all of them on the device (``x``, one
    process) or a reader of this process's shards (``reader``); ``n`` samples in all."""

    norm: Normalizer
    n: int
    x: torch.Tensor | None = None
    reader: ShardedReader | ShardGroupReader | None = None


def _open_data(req: PretrainRequest) -> Dataset | ShardedCorpus:
    ds: Dataset | ShardedCorpus = (ShardedCorpus(req.data) if is_corpus(req.data)
                                   else load_dataset(Path(req.data)))
    if req.shard_groups is not None and not isinstance(ds, ShardedCorpus):
        raise ConfigError("--shard-groups applies to a sharded corpus (a folder with "
                          f"corpus.json); {req.data} is one dataset file")
    return ds


def _feed(req: PretrainRequest, ds: Dataset | ShardedCorpus, idx: I64, dctx: DistContext,
          device: torch.device) -> _Feed:
    """The normalizer, fitted once on the pretraining samples, and the windows' feed."""
    if isinstance(ds, ShardedCorpus):  # each process reads only its own shards
        groups = req.shard_groups or dctx.world
        norm = corpus_normalizer(ds, idx, groups, dctx)
        return _Feed(norm, int(idx.size),
                     reader=ShardGroupReader(ds, norm, idx, req.seed, groups, dctx))
    norm = _fit_normalizer(ds, idx, dctx)
    if dctx.active:  # each rank reads only its shard of every global batch
        return _Feed(norm, int(idx.size), reader=ShardedReader(ds, norm, idx, dctx))
    x = torch.from_numpy(normalize(norm, ds, idx)).to(device, torch.get_default_dtype())
    return _Feed(norm, int(idx.size), x=x)


def _config(req: PretrainRequest, ds: Dataset | ShardedCorpus, idx: I64, n_bad: int,
            split: dict[str, Any] | None, cfg: ModelConfig, spec: LatentSpec, norm: Normalizer,
            result: LoopResult, spreads: list[float], run: RunScaffold) -> dict[str, Any]:
    """The ENC_DIR's ``config.json``."""
    history = result.history
    jepa = req.method == "jepa"
    return {
        "format": ENCODER_FORMAT,
        "model": cfg.to_dict(),
        "geometry": ds.geometry.to_dict(),
        "window": {"length": ds.length, "stride": max(1, ds.length // 4)},
        "normalization": norm.to_dict(),
        "method": req.method,
        "pretrain": {
            "latent": req.latent, "latent_shape": [spec.channels, spec.positions, spec.taxels],
            "reshape_positions": req.reshape_positions if req.latent == "reshape" else None,
            "masks": req.masks.to_dict() if req.method != "ae" else None,
            "jepa_loss": req.jepa_loss if jepa else None,
            "jepa_keep": req.jepa_keep if jepa else None,
            "momentum": [0.996, 1.0] if jepa else None,
        },
        "data": {"path": str(Path(req.data).resolve()), "samples": int(len(ds)),
                 "used": int(idx.size), "nonfinite_samples": n_bad, "meta": ds.meta},
        "split": split,
        "profile": req.profile.to_dict(),
        "seed": req.seed,
        "code_version": __version__,
        "metrics": {
            "final_loss": history[-1]["train_loss"],
            "epochs_run": len(history),
            "stopped": result.stopped,
            # a resumed run that had already finished its last epoch reads it from the history
            "target_std": spreads[-1] if spreads else history[-1].get("train_target_std"),
        },
        "timing": run.timing(result),
        "history": history,
    }


def pretrain(req: PretrainRequest) -> dict[str, Any]:
    """Pretrain per the module docstring; write the ENC_DIR and return its config."""
    run = RunScaffold.open(Path(req.out), "an encoder", req.force, req.resume, req.threads)
    dctx = init_distributed(req.device)  # SINGLE unless started by torchrun
    if req.resume is not None and dctx.active:
        raise ConfigError("epoch checkpoints (--resume) are not kept under torchrun; "
                          "run without --resume there")
    run.on(dctx.device if dctx.active else resolve_device(req.device), req.precision)
    ds = _open_data(req)
    cfg = _model_config(req, ds.length, ds.geometry.taxels)
    spec, masker = check_request(req, cfg)
    idx, n_bad, split = select_samples(ds, req)
    if idx.size < 2:
        raise DatasetError(f"need at least 2 pretraining samples, got {idx.size}")
    feed = _feed(req, ds, idx, dctx, run.device)
    seed_everything(req.seed)
    method = build_method(req.method, build_encoder(cfg), spec, cfg, jepa_loss=req.jepa_loss,
                          jepa_keep=req.jepa_keep).to(run.device)
    if dctx.active:
        global_batchnorm(method)  # batch statistics of the global batch on every rank
    # under torchrun no checkpoint is kept, not even at a stop (--resume is refused there)
    resume = run.checkpoint(_identity(req, ds, idx, cfg), at_stop=not dctx.active)
    spreads: list[float] = []
    result = run.fit(lambda: _run(method, feed, masker, req, run, dctx, resume, spreads))
    method.load_state_dict(result.state)
    kept = method.kept_encoder().to("cpu")
    config = _config(req, ds, idx, n_bad, split, cfg, spec, feed.norm, result, spreads, run)
    if dctx.main:
        run.finish(result, lambda: save_encoder(run.out, kept, config, idx))
    return config


def run_job(job: Any) -> dict[str, Any]:
    """Pretrain for the experiment grid: ``job`` has ``method, data, split (None: the whole
    file is an unlabelled corpus), seed, profile (a pretraining profile name), device,
    threads, out`` and optionally ``resume`` (an epoch checkpoint path). Returns
    ``{epochs, final_loss, samples, seconds, resumed}`` (``resumed``: what earlier
    processes of this run spent, or None); an unfinished ENC_DIR from a killed run is
    overwritten."""
    config = pretrain(PretrainRequest(
        data=Path(job.data), out=Path(job.out), method=job.method,
        profile=get_pretrain_profile(job.profile), split=job.split,
        unlabelled=job.split is None, seed=int(job.seed), device=job.device,
        threads=job.threads, force=True, progress=bool(getattr(job, "progress", False)),
        resume=getattr(job, "resume", None),
    ))
    m, resumed = config["metrics"], config["timing"]["resumed"] or {}
    return {"epochs": m["epochs_run"], "final_loss": m["final_loss"],
            "samples": config["data"]["used"], "seconds": config["timing"]["fit_seconds"],
            "resumed": resumed or None}
