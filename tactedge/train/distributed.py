"""Pretraining across processes: torchrun, DistributedDataParallel, global BatchNorm, shards.

Under ``torchrun --nproc_per_node N [--nnodes M ...]`` every process trains on
its shard of the *same* global batch, and a step must compute what one process
with that global batch computes. What that takes, part by part:

* **Process group** — :func:`init_distributed` reads torchrun's environment
  (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR``/``PORT``): gloo on
  CPU, nccl on CUDA (one GPU per local rank). Without torchrun it returns
  :data:`SINGLE` and nothing changes.
* **Batches** — the loop draws the batch order from the seed, so every rank
  holds the same global batch; :meth:`DistContext.rows` is this rank's
  contiguous slice of it and :class:`ShardedReader` reads only those samples
  from the (memory-mapped) dataset: no rank ever holds the corpus.
* **Masks** — drawn for the *global* batch from ``(seed, epoch, step)``, then
  sliced with the same :meth:`~DistContext.rows`; every rank draws the same.
* **Gradients** — :func:`wrap` puts the trained module in
  DistributedDataParallel, which averages gradients over ranks. Shards may be
  unequal, and a masked loss is a mean over a number of values that differs
  from rank to rank, so :meth:`DistContext.step_out` scales the local mean loss
  by ``world × w_local / Σ w`` (``w``: the loss's denominator, reported by the
  method as the ``loss_weight`` metric; samples by default): the average of the
  scaled gradients is then exactly the gradient of the global loss. The value
  it hands the loop is the global loss (all-reduced), so every rank's history
  is the global one.
* **BatchNorm** — batch statistics must be those of the global batch.
  ``torch.nn.SyncBatchNorm`` refuses CPU tensors (torch 2.13 accepts only
  cuda/hpu/xpu/privateuse1), so :class:`GlobalBatchNorm` all-reduces the
  moments itself, two-pass (sum → mean, then squared deviations → variance),
  through an autograd-aware all-reduce so the backward pass is global too.
  :func:`global_moments` takes a mask: the sparse JEPA context encoder's
  "statistics over visible positions only" become global the same way.
* **EMA** — the JEPA target encoder is not wrapped: DDP broadcasts rank 0's
  initial weights and every rank then applies the same averaged update, so the
  context weights, and the EMA of them, stay identical on every rank without
  communication (its BatchNorm layers are global like the others').
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar, cast

import numpy as np
import numpy.typing as npt
import torch
import torch.distributed as dist
from torch import Tensor, nn

from tactedge.data.prepare import normalize
from tactedge.errors import ConfigError
from tactedge.train.loop import StepOut

if TYPE_CHECKING:
    from tactedge.data import Dataset
    from tactedge.preprocess import Normalizer

__all__ = [
    "SINGLE",
    "DistContext",
    "GlobalBatchNorm",
    "ShardedReader",
    "global_batchnorm",
    "global_moments",
    "init_distributed",
    "wrap",
]

I64 = npt.NDArray[np.int64]
M = TypeVar("M", bound=nn.Module)


@dataclass(frozen=True)
class DistContext:
    """Where this process stands: ``rank`` of ``world``, on ``device``."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    backend: str = "none"
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        """Rank 0: the one that writes files and prints progress."""
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world > 1

    def rows(self, n: int) -> slice:
        """This rank's contiguous part of a global batch of ``n`` (sizes differ by <= 1)."""
        return slice(n * self.rank // self.world, n * (self.rank + 1) // self.world)

    def all_sum(self, t: Tensor) -> Tensor:
        """The sum of ``t`` over ranks (no autograd); ``t`` itself is left alone."""
        out = t.detach().clone()
        if self.active:
            dist.all_reduce(out)
        return out

    def step_out(self, loss: Tensor, n_local: int, n_global: int,
                 sums: dict[str, float] | None = None, weight: float | None = None) -> StepOut:
        """A :class:`StepOut` for the loop from this rank's mean ``loss``.

        ``weight``: the loss's denominator on this rank (samples, masked values,
        target positions; default ``n_local``). Gradient: that of ``loss × world ×
        weight / Σ weight`` (DDP's average over ranks is then the gradient of the
        global loss, Σ numerators / Σ denominators). Value: that global loss, so the
        loop's history and ``sums`` (summed over ranks) are the global ones.
        """
        if not self.active:
            return StepOut(loss, n_local, dict(sums or {}))
        w = float(n_local if weight is None else weight)
        keys = sorted(sums or {})
        vals = torch.tensor([float(loss.detach()) * w, w] + [(sums or {})[k] for k in keys],
                            dtype=torch.float64, device=loss.device)
        tot = self.all_sum(vals).cpu().tolist()
        w_all = tot[1] if tot[1] > 0 else 1.0
        scaled = loss * (self.world * w / w_all)
        value = torch.tensor(tot[0] / w_all, dtype=loss.dtype, device=loss.device)
        shown = scaled + (value - scaled.detach())  # value of the global loss, grad of scaled
        return StepOut(shown, n_global, dict(zip(keys, tot[2:], strict=True)))


SINGLE = DistContext()


def init_distributed(device: str = "auto") -> DistContext:
    """The process group torchrun describes in the environment, or :data:`SINGLE`."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return SINGLE
    rank = int(os.environ["RANK"])
    local = int(os.environ.get("LOCAL_RANK", "0"))
    cuda = device.startswith("cuda") or (device == "auto" and torch.cuda.is_available())
    if cuda and not torch.cuda.is_available():
        raise ConfigError(f"device {device!r} requested but CUDA is not available")
    if cuda:
        torch.cuda.set_device(local)
    backend = "nccl" if cuda else "gloo"
    if not dist.is_initialized():
        dist.init_process_group(backend)
    dev = torch.device("cuda", local) if cuda else torch.device("cpu")
    return DistContext(rank, world, local, backend, dev)


def wrap(module: nn.Module, ctx: DistContext) -> nn.Module:
    """``module`` in DistributedDataParallel when ``ctx`` spans processes, else itself.

    Buffers are not broadcast: with :class:`GlobalBatchNorm` the running
    statistics are computed from all-reduced moments and are identical already.
    """
    if not ctx.active:
        return module
    from torch.nn.parallel import DistributedDataParallel

    ids = [ctx.local_rank] if ctx.device.type == "cuda" else None
    # buffers are synced once at construction (rank 0's), not before every forward
    return DistributedDataParallel(module, device_ids=ids, forward_sync_buffers=False)


class _AllReduceSum(torch.autograd.Function):
    """``y = Σ_ranks x``; the gradient of every rank's ``x`` is ``Σ_ranks dL/dy``."""

    @staticmethod
    def forward(ctx: Any, x: Tensor) -> Tensor:
        out = x.clone()
        dist.all_reduce(out)
        return out

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> Tensor:
        out = grad.contiguous().clone()
        dist.all_reduce(out)
        return out


def _world() -> int:
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def _sum(x: Tensor) -> Tensor:
    if _world() <= 1:
        return x
    out: Tensor = _AllReduceSum.apply(x)  # type: ignore[no-untyped-call]
    return out


def global_moments(x: Tensor, mask: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """``(mean [C], biased var [C], count)`` of ``x: [B, C, ...]`` over every axis but C,
    over all ranks, counting only where ``mask`` (broadcastable to ``x``, 1 = counted)."""
    dims = [0, *range(2, x.dim())]
    shape = [1, -1] + [1] * (x.dim() - 2)
    if mask is None:
        count = torch.tensor(float(x.numel() // x.shape[1]), dtype=x.dtype, device=x.device)
        count = _sum(count)
        mean = _sum(x.sum(dims)) / count
        var = _sum(((x - mean.view(shape)) ** 2).sum(dims)) / count
        return mean, var, count
    m = mask.to(x.dtype).expand_as(x)
    count = _sum(m[:, :1].sum())
    mean = _sum((x * m).sum(dims)) / count
    var = _sum((((x - mean.view(shape)) ** 2) * m).sum(dims)) / count
    return mean, var, count


class GlobalBatchNorm(nn.modules.batchnorm._BatchNorm):
    """BatchNorm whose training statistics are those of the global batch over all ranks.

    Same parameters, buffers and state_dict keys as ``nn.BatchNorm{1,2,3}d``; in a
    single process (or in eval mode) it *is* the ordinary batch norm.
    """

    def _check_input_dim(self, input: Tensor) -> None:
        if input.dim() < 2:
            raise ValueError(f"expected at least 2D input (got {input.dim()}D input)")

    def forward(self, input: Tensor) -> Tensor:
        if not (self.training and _world() > 1):
            return super().forward(input)
        mean, var, count = global_moments(input)
        if self.track_running_stats and self.running_mean is not None \
                and self.running_var is not None and self.num_batches_tracked is not None:
            with torch.no_grad():
                self.num_batches_tracked.add_(1)
                m = (1.0 / float(self.num_batches_tracked)) if self.momentum is None \
                    else self.momentum
                unbiased = var * (count / (count - 1).clamp(min=1))
                self.running_mean.mul_(1 - m).add_(mean.detach(), alpha=m)
                self.running_var.mul_(1 - m).add_(unbiased.detach(), alpha=m)
        shape = [1, -1] + [1] * (input.dim() - 2)
        out = (input - mean.view(shape)) * torch.rsqrt(var.view(shape) + self.eps)
        if self.affine:
            out = out * self.weight.view(shape) + self.bias.view(shape)
        return out


def global_batchnorm(module: M) -> M:
    """``module`` with every ``nn.BatchNorm*d`` replaced by a :class:`GlobalBatchNorm`
    holding the same tensors (in place where nested; returns the root)."""
    if isinstance(module, nn.modules.batchnorm._BatchNorm) and \
            not isinstance(module, GlobalBatchNorm):
        bn = GlobalBatchNorm(module.num_features, module.eps, module.momentum, module.affine,
                             module.track_running_stats)
        bn.load_state_dict(module.state_dict())
        bn.train(module.training)
        if module.affine:  # the very same Parameter objects: optimizers keep working
            bn.weight, bn.bias = module.weight, module.bias
        tensors = list(module.state_dict().values())
        return cast(M, bn.to(tensors[0].device) if tensors else bn)
    for name, child in module.named_children():
        new = global_batchnorm(child)
        if new is not child:
            setattr(module, name, new)
    return module


class ShardedReader:
    """This rank's shard of each global batch, read from the dataset on demand.

    ``indices``: the dataset samples pretrained on; a global batch is positions
    into ``indices``. :meth:`read` touches only this rank's rows, so a memory-mapped
    corpus larger than one machine's memory is never loaded whole.
    """

    def __init__(self, ds: Dataset, normalizer: Normalizer, indices: I64,
                 ctx: DistContext = SINGLE) -> None:
        self.ds, self.normalizer, self.ctx = ds, normalizer, ctx
        self.indices = np.asarray(indices, dtype=np.int64)

    def __len__(self) -> int:
        return int(self.indices.size)

    def read(self, batch: I64) -> tuple[slice, Tensor]:
        """``(rows, x [n_local, 1, L, T])`` for positions ``batch`` of the global batch."""
        rows = self.ctx.rows(len(batch))
        x = normalize(self.normalizer, self.ds, self.indices[np.asarray(batch)[rows]])
        return rows, torch.from_numpy(x)[:, None].to(self.ctx.device, torch.get_default_dtype())

