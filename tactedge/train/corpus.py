"""Pretraining on a sharded corpus (:mod:`tactedge.data.shards`): every process reads
only its own shards, and one process can train exactly what N ranks train.

* **Batches** — the shards are split into ``groups`` contiguous groups
  (:meth:`~tactedge.data.shards.ShardedCorpus.groups`; default: one per rank). Each
  epoch every group's samples are permuted by ``default_rng([seed, 7, epoch, g])``
  and cut into as many parts as the loop has steps; the global batch of step ``k``
  is the concatenation of every group's part ``k``, group 0 first. Under torchrun
  with ``world`` ranks, rank ``r`` reads groups ``r·G/world … (r+1)·G/world − 1``: its
  rows of every global batch are all in its own shards. One process with
  ``shard_groups=G`` builds the very same global batches and reads all of them, so
  its losses are those of the ranks (:class:`~tactedge.train.distributed.DistContext`
  weighs the uneven parts).
* **Normalizer** — one block of moments per shard, each rank summarising its own
  shards; an all-reduce assembles the blocks and every rank merges the same blocks in
  the same order (:func:`~tactedge.data.shards.shard_blocks`): bit for bit the
  normalizer one process fits.
* **Memory** — a rank maps at most ``max_open`` shards at a time and holds one
  global batch's rows of its own: a corpus no machine can hold is read through.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor

from tactedge.data.shards import ShardedCorpus, normalizer_from_shard_blocks, shard_blocks
from tactedge.errors import ConfigError
from tactedge.preprocess import Normalizer
from tactedge.train.distributed import SINGLE, DistContext
from tactedge.train.loop import ORDER_STREAM, StepContext

__all__ = ["ShardGroupReader", "corpus_normalizer"]

I64 = npt.NDArray[np.int64]


def _rank_groups(groups: int, ctx: DistContext) -> range:
    if groups % ctx.world:
        raise ConfigError(f"{groups} shard groups cannot be shared by {ctx.world} ranks; "
                          "choose a multiple of the world size")
    per = groups // ctx.world
    return range(ctx.rank * per, (ctx.rank + 1) * per)


def corpus_normalizer(corpus: ShardedCorpus, idx: I64, groups: int,
                      ctx: DistContext = SINGLE) -> Normalizer:
    """The normalizer of samples ``idx``: this rank summarises its groups' shards only."""
    parts = corpus.groups(groups)
    mine = [int(s) for g in _rank_groups(groups, ctx) for s in parts[g]]
    blocks = shard_blocks(corpus, idx, mine)
    if ctx.active:
        summed = [ctx.all_sum(torch.from_numpy(b).to(ctx.device)).cpu().numpy() for b in blocks]
        blocks = (summed[0], summed[1], summed[2])
    return normalizer_from_shard_blocks(blocks, corpus.geometry.adc_max)


class ShardGroupReader:
    """This rank's rows of each global batch, drawn from its own shard groups."""

    def __init__(self, corpus: ShardedCorpus, normalizer: Normalizer, indices: I64,
                 seed: int, groups: int, ctx: DistContext = SINGLE) -> None:
        self.corpus, self.normalizer, self.ctx = corpus, normalizer, ctx
        self.seed, self.groups = seed, groups
        self.mine = _rank_groups(groups, ctx)
        idx = np.sort(np.asarray(indices, dtype=np.int64))
        shard_of, _ = corpus.locate(idx)
        self.members = [idx[np.isin(shard_of, g)] for g in corpus.groups(groups)]
        self._epoch, self._parts = 0, [[np.empty(0, np.int64)]]

    def __len__(self) -> int:
        return int(sum(m.size for m in self.members))

    def parts(self, epoch: int, steps: int) -> list[list[I64]]:
        """``parts[g][k]``: the corpus samples group ``g`` gives step ``k + 1`` of ``epoch``."""
        if epoch != self._epoch:
            if min(m.size for m in self.members) < steps:
                raise ConfigError(
                    f"a shard group holds {min(m.size for m in self.members)} samples, fewer "
                    f"than the {steps} steps of an epoch: every group gives every step a "
                    "part; use a larger batch or fewer shard groups")
            self._parts = [
                np.array_split(np.random.default_rng([self.seed, ORDER_STREAM, epoch, g])
                               .permutation(m).astype(np.int64), steps)
                for g, m in enumerate(self.members)]
            self._epoch = epoch
        return self._parts

    def read(self, ctx: StepContext) -> tuple[slice, Tensor, int]:
        """``(rows, x [n_local, 1, L, T], n_global)`` for step ``ctx``: the global batch's
        ``rows`` this rank holds, normalized."""
        parts = self.parts(ctx.epoch, ctx.steps_per_epoch)
        sizes = [int(p[ctx.step - 1].size) for p in parts]
        lo = sum(sizes[: self.mine.start])
        ids = np.concatenate([parts[g][ctx.step - 1] for g in self.mine])
        x = self.normalizer(np.ascontiguousarray(self.corpus.read(ids), dtype=np.float32))
        xt = torch.from_numpy(x)[:, None].to(self.ctx.device, torch.get_default_dtype())
        return slice(lo, lo + ids.size), xt, sum(sizes)
