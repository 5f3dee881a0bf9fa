"""Pretraining on a sharded corpus in one process or as one rank of a gloo group,
optionally under an address-space limit (RLIMIT_AS) smaller than the corpus."""

from __future__ import annotations

import json
import os
import resource
from pathlib import Path
from typing import Any

import numpy as np

from tactedge.data import Dataset
from tactedge.data.shards import write_corpus
from tactedge.geometry import SensorGeometry

GEOMETRY = SensorGeometry(rows=2, cols=2)


def make_corpus(folder: Path, shards: int, per_shard: int, length: int, seed: int = 0,
                dtype: str = "uint8") -> Path:
    """Sweeps with a per-taxel offset, a slow wave (something to learn) and noise,
    written shard by shard (never held whole)."""
    def parts() -> Any:
        for s in range(shards):
            rng = np.random.default_rng([seed, s])
            t = np.arange(length, dtype=np.float32)[None, :, None, None]
            phase = rng.uniform(0, 6.28, (per_shard, 1, 2, 2)).astype(np.float32)
            base = np.array([40, 80, 120, 160], np.float32).reshape(1, 1, 2, 2)
            x = base + 30 * np.sin(t / 17.0 + phase) + rng.normal(
                0, 4, (per_shard, length, 2, 2)).astype(np.float32)
            yield Dataset(samples=np.clip(x, 0, 255).astype(dtype),
                          labels=np.full(per_shard, -1, np.int64), class_names=(),
                          geometry=GEOMETRY)
    write_corpus(folder, parts())
    return folder


def limit_address_space(limit_bytes: int) -> None:
    resource.setrlimit(resource.RLIMIT_AS, (limit_bytes, limit_bytes))


def pretrain_losses(data: Path, out: Path, method: str, epochs: int, batch: int,
                    groups: int | None, model: dict[str, Any] | None = None,
                    double: bool = True) -> dict[str, Any]:
    import torch

    from tactedge.train.pretrain import PretrainRequest, pretrain
    from tactedge.train.profiles import Profile

    torch.set_num_threads(1)
    before = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64 if double else torch.float32)
    try:
        config = pretrain(PretrainRequest(
            data=data, out=out, method=method, unlabelled=True, seed=3, device="cpu",
            profile=Profile("corpus-test", epochs=epochs, batch_size=batch, lr=1e-3),
            force=True, progress=False, shard_groups=groups, model=model or {}))
    finally:
        torch.set_default_dtype(before)
    return {"losses": [float(h["train_loss"]) for h in config["history"]],
            "normalization": config["normalization"], "timing": config["timing"],
            "used": config["data"]["used"]}


def _status() -> dict[str, int]:
    out = {}
    for line in Path("/proc/self/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmPeak", "VmSize", "VmHWM"):
            out[key] = int(value.split()[0]) * 1024
    return out


def rank_main(rank: int, world: int, port: int, data: str, out_dir: str, method: str,
              epochs: int, batch: int, headroom: int, model: dict[str, Any]) -> None:
    """One rank. With ``headroom`` > 0 its address space is limited, before any of the
    corpus is read, to what it has mapped so far (torch, the interpreter) plus
    ``headroom`` bytes, and it checks that the limit bites (the corpus cannot be loaded
    whole under it). Trains in float32 (half the memory of the float64 runs of
    ``dist_pretrain``; the AE loss has no mask ties to amplify rounding). Writes its
    losses, the shards it opened and its peaks."""
    import torch.distributed as dist

    from tactedge.data.shards import ShardedCorpus

    os.environ.update({"RANK": str(rank), "WORLD_SIZE": str(world), "LOCAL_RANK": str(rank),
                       "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    opened: list[set[int]] = []
    real_init = ShardedCorpus.__init__

    def spy(self: ShardedCorpus, *a: Any, **k: Any) -> None:
        real_init(self, *a, **k)
        opened.append(self.opened)

    ShardedCorpus.__init__ = spy  # type: ignore[method-assign]
    # What pretraining imports lazily (torch's optimizers pull in dynamo) is code, and the
    # process group's threads are not data either: both are set up before the limit, so
    # that the headroom is what the rank's data may take.
    import torch._dynamo  # noqa: F401
    import torch.nn.parallel  # noqa: F401

    import tactedge.train.pretrain  # noqa: F401
    from tactedge.train.distributed import init_distributed

    init_distributed("cpu")

    res: dict[str, Any] = {"start": _status()}
    if headroom:
        limit = res["start"]["VmSize"] + headroom
        limit_address_space(limit)
        res["limit"] = limit
        corpus = ShardedCorpus(data)
        try:  # the control: holding the corpus whole is what the limit forbids
            whole = np.empty((len(corpus), corpus.length, corpus.geometry.taxels), np.float32)
            whole[:] = 0
            res["whole_loaded"] = True
            del whole
        except MemoryError:
            res["whole_loaded"] = False
        opened.clear()
    try:
        res.update(pretrain_losses(Path(data), Path(out_dir) / f"enc-rank{rank}", method,
                                   epochs, batch, None, model, double=False))
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    res["opened"] = sorted(set().union(*opened))
    res["status"] = _status()
    (Path(out_dir) / f"rank{rank}.json").write_text(json.dumps(res))
