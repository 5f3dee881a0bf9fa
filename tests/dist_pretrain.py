"""The real pretraining runner (AE, MAE, JEPA) in one process or as one rank of a gloo group.

One step per epoch (the batch is the whole corpus of 61 windows, split 30 / 31 over
two ranks), so the per-epoch history is the per-step loss.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from tactedge.data import Dataset, save_dataset
from tactedge.data.synth import synthesize
from tactedge.geometry import SensorGeometry

STEPS, N, LENGTH = 20, 61, 200
METHODS = ("ae", "mae", "jepa")


def make_corpus(path: Path) -> Path:
    ds = synthesize(per_class=1, length=LENGTH, corpus="unlabelled",
                    geometry=SensorGeometry(rows=2, cols=2))
    save_dataset(Dataset(samples=np.ascontiguousarray(ds.samples[:N]),
                         labels=ds.labels[:N].copy(), class_names=(), geometry=ds.geometry),
                 path)
    return path


def losses(data: Path, out: Path, method: str, double: bool = True) -> list[float]:
    import torch

    from tactedge.train.pretrain import PretrainRequest, pretrain
    from tactedge.train.profiles import Profile

    torch.set_num_threads(1)
    profile = Profile("ddp-test", epochs=STEPS, batch_size=N, lr=1e-4)  # the study's lr
    # float64 weights and windows: two correct runs that sum in another order part in
    # float32 within a few steps (masked windows tie exactly in max pooling and ReLU, where
    # the rounding picks the winner); in float64 what is compared is the arithmetic.
    before = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64 if double else torch.float32)
    try:
        config = pretrain(PretrainRequest(data=data, out=out, method=method, profile=profile,
                                          unlabelled=True, seed=5, device="cpu", force=True,
                                          progress=False))
    finally:
        torch.set_default_dtype(before)
    return [float(h["train_loss"]) for h in config["history"]]


def rank_main(rank: int, world: int, port: int, data: str, out_dir: str) -> None:
    import torch.distributed as dist

    os.environ.update({"RANK": str(rank), "WORLD_SIZE": str(world), "LOCAL_RANK": str(rank),
                       "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    res: dict[str, Any] = {}
    try:
        for m in METHODS:
            res[m] = losses(Path(data), Path(out_dir) / f"enc-{m}-rank{rank}", m)
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    (Path(out_dir) / f"rank{rank}.json").write_text(json.dumps(res))


def rank_normalizer(rank: int, world: int, port: int, data: str, out_dir: str) -> None:
    """This rank's normalizer from its shards of 8-sample chunks (8 chunks over 61)."""
    import torch.distributed as dist

    from tactedge.data import load_dataset
    from tactedge.train.distributed import init_distributed
    from tactedge.train.pretrain import _fit_normalizer

    os.environ.update({"RANK": str(rank), "WORLD_SIZE": str(world), "LOCAL_RANK": str(rank),
                       "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    try:
        ctx = init_distributed("cpu")
        ds = load_dataset(Path(data))
        norm = _fit_normalizer(ds, np.arange(N, dtype=np.int64), ctx, chunk=8)
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    (Path(out_dir) / f"norm{rank}.json").write_text(json.dumps(norm.to_dict()))
